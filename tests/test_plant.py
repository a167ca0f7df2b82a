import math
from dataclasses import replace

import numpy as np
import pytest

from twinsync.config import NoiseConfig, PlantConfig
from twinsync.plant.ball_beam import BallBeamPlant, rk4_step

QUIET = NoiseConfig(process_var=0.0, measurement_var=0.0)
P = PlantConfig()


def test_linearised_gain_matches_the_issue():
    assert PlantConfig().acceleration_gain == pytest.approx(-0.21, abs=0.001)


@pytest.mark.parametrize("theta", [0.01, -0.05, 0.1])
def test_small_angles_follow_the_linearisation(theta):
    plant = BallBeamPlant(P, QUIET, np.random.default_rng(0), r0=0.5)
    K = P.acceleration_gain
    for k in range(1, 101):  # 1 s of a constant gear angle
        plant.step(theta)
        t = k * P.Ts
        assert plant.position == pytest.approx(0.5 + 0.5 * K * theta * t * t, rel=1e-4, abs=1e-12)
        assert plant.velocity == pytest.approx(K * theta * t, rel=1e-4)


def test_large_angles_depart_from_the_linearisation_as_sin_does():
    p = replace(PlantConfig(), d=0.5, theta_max=2.0)  # alpha = 0.75 rad: sin matters
    plant = BallBeamPlant(p, QUIET, np.random.default_rng(0), r0=0.5)
    plant.step(1.5)
    accel = 2 * (plant.position - 0.5) / P.Ts**2
    expected = -p.m * p.g * math.sin(0.75) / (p.J / p.R**2 + p.m)
    assert accel == pytest.approx(expected, rel=1e-6)
    assert abs(accel) < abs(p.acceleration_gain * 1.5) * 0.95


def test_saturation_limits_the_gear_angle():
    plant = BallBeamPlant(P, QUIET, np.random.default_rng(0), r0=0.5)
    plant.step(5.0)
    assert plant.x[2] == pytest.approx(P.theta_max)


def _integrate(h: float, T: float = 1.0) -> np.ndarray:
    p = replace(PlantConfig(), servo_tau=0.05, d=0.3)  # lag + centripetal term: a genuinely nonlinear ODE
    x = (0.2, 0.1, 0.0)
    for _ in range(round(T / h)):
        x = rk4_step(x, 0.4, h, p)
    return np.array(x)


def test_rk4_is_fourth_order():
    ref = _integrate(1e-4)
    errs = [np.max(np.abs(_integrate(h) - ref)) for h in (0.02, 0.01, 0.005)]
    orders = [math.log2(errs[i] / errs[i + 1]) for i in range(2)]
    assert all(3.6 < o < 4.4 for o in orders), orders


def test_noise_is_seeded_and_has_the_configured_variance():
    def run(seed):
        plant = BallBeamPlant(P, NoiseConfig(), np.random.default_rng(seed), r0=0.5)
        ys = [plant.step(0.0) for _ in range(2000)]
        return np.array(ys), plant

    y1, p1 = run(7)
    y2, _ = run(7)
    y3, _ = run(8)
    assert np.array_equal(y1, y2) and not np.array_equal(y1, y3)
    # measurement noise: y - true position has variance 1e-3 (check on the last sample's draw set)
    plant = BallBeamPlant(P, NoiseConfig(process_var=0.0), np.random.default_rng(1), r0=0.5)
    noise = np.array([plant.step(0.0) - plant.position for _ in range(4000)])
    assert np.var(noise) == pytest.approx(1e-3, rel=0.1)


def test_ball_off_the_beam_is_reported():
    plant = BallBeamPlant(P, QUIET, np.random.default_rng(0), r0=0.99)
    for _ in range(300):
        plant.step(-0.5)  # negative angle rolls the ball towards +r, past L = 1 m
    assert plant.beam.samples_off > 0
    assert plant.beam.first_time_s is not None and plant.beam.first_time_s > 0


def test_the_loops_off_beam_count_is_that_of_the_samples_it_sent():
    # the default run leaves the beam near 10 s: with the ball off at the last sample, the plant's own count holds
    # the state after that sample's period too (never sent)
    from twinsync.config import RunConfig
    from twinsync.plant.loop import LocalLoop

    loop = LocalLoop.of_run(RunConfig().with_overrides({"scenario.duration_s": 10.0}))
    samples = [loop.step() for _ in range(1000)]
    off = [s for s in samples if s.off_beam]
    assert samples[-1].off_beam and loop.plant.beam.samples_off == len(off) + 1
    assert loop.beam() == {"samples_off_beam": len(off), "first_off_beam_s": off[0].t}


def test_config_rejects_a_step_that_does_not_divide_ts():
    with pytest.raises(ValueError, match="multiple"):
        PlantConfig(Ts=0.01, dt=0.003)


def test_a_ball_starting_at_the_pivot_end_is_on_the_beam():
    # newcomer defect: "first off the beam at t = 0.02 s" when r0 = 0 and noise nudged it by micrometres
    plant = BallBeamPlant(P, NoiseConfig(), np.random.default_rng(3), r0=0.0)
    for _ in range(50):
        plant.step(-0.5)  # rolls towards +r
    assert plant.beam.samples_off == 0 and plant.beam.first_time_s is None
