"""Plant faults as scenario data: each changes the plant at its configured time, and bad ones are refused."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from tests.system import one_line_error, twinsync
from twinsync.config import ConfigError, NoiseConfig, PlantConfig, RunConfig
from twinsync.plant.ball_beam import BallBeamPlant
from twinsync.plant.loop import LocalLoop, simulate

BASE = RunConfig().with_overrides({"scenario.duration_s": 40.0})


def _with(kind: str, value: float, t_s: float = 30.0) -> RunConfig:
    return BASE.with_overrides({"faults": [{"kind": kind, "t_s": t_s, "value": value}]})


@pytest.mark.parametrize("kind,value", [("mass", 2.0), ("sensor-bias", 0.05), ("actuator-gain", 0.7),
                                        ("actuator-stuck", 0.0)])
def test_a_fault_changes_the_plant_at_its_time_and_not_before(kind, value):
    healthy = simulate(LocalLoop.of_run(BASE), BASE.n_samples)
    faulty = simulate(LocalLoop.of_run(_with(kind, value)), BASE.n_samples)
    k0 = round(30.0 / BASE.plant.Ts)
    assert np.array_equal(healthy.r[: k0 + 1], faulty.r[: k0 + 1])  # identical up to the fault's sample
    assert np.array_equal(healthy.y[: k0 + 1], faulty.y[: k0 + 1])
    assert not np.array_equal(healthy.r[k0:], faulty.r[k0:])  # and changed after it


def test_each_kind_does_what_it_says():
    quiet = NoiseConfig(0.0, 0.0)
    P = PlantConfig()

    def accel(plant: BallBeamPlant, theta: float) -> float:  # r'' over one sample from rest
        r0, v0 = plant.position, plant.velocity
        plant.step(theta)
        return 2 * (plant.position - r0 - v0 * P.Ts) / P.Ts**2

    fault = _with("mass", 2.0, t_s=0.0).faults
    heavy = BallBeamPlant(P, quiet, np.random.default_rng(0), r0=0.5, faults=fault)
    k_heavy = replace(P, m=2 * P.m).acceleration_gain
    assert accel(heavy, 0.01) == pytest.approx(k_heavy * 0.01, rel=1e-3)
    assert abs(k_heavy) > abs(P.acceleration_gain) * 1.1  # J kept: a heavier ball of the same inertia

    gain = BallBeamPlant(P, quiet, np.random.default_rng(0), r0=0.5, faults=_with("actuator-gain", 0.7, 0.0).faults)
    assert accel(gain, 0.01) == pytest.approx(P.acceleration_gain * 0.007, rel=1e-3)

    bias = BallBeamPlant(P, quiet, np.random.default_rng(0), r0=0.5, faults=_with("sensor-bias", 0.05, 0.0).faults)
    bias.step(0.0)
    assert bias.measure() == pytest.approx(bias.position + 0.05)

    stuck = BallBeamPlant(P, quiet, np.random.default_rng(0), r0=0.5, faults=_with("actuator-stuck", 0.0, 0.02).faults)
    stuck.step(0.1)
    stuck.step(0.1)  # t = 0.01: not yet
    stuck.step(-0.3)  # t = 0.02: stuck at the angle it had (0.1)
    assert stuck.x[2] == pytest.approx(0.1)


@pytest.mark.parametrize("table,key", [
    ("kind = 'meteor'\nt_s = 10.0", "faults[0].kind"),
    ("kind = 'mass'\nt_s = 99.0\nvalue = 2.0", "faults[0].t_s"),
    ("kind = 'mass'\nt_s = 10.0\nvalue = -2.0", "faults[0].value"),
    ("kind = 'actuator-gain'\nt_s = 10.0\nvalue = -0.3", "faults[0].value"),
    ("kind = 'mass'\nt_s = -1.0\nvalue = 2.0", "faults[0].t_s"),
])
def test_bad_faults_are_refused_with_the_key_named(tmp_path, table, key):
    text = f"[scenario]\nduration_s = 50.0\n[[faults]]\n{table}\n"
    with pytest.raises(ConfigError) as exc:
        RunConfig.from_toml(text)
    assert exc.value.key == key
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    one_line_error(twinsync("experiment", "--no-plots", "--config", str(bad)), key)
