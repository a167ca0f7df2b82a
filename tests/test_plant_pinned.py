"""The plant's numbers pinned bit for bit: the optimised plant, controller and local loop against a frozen copy of
the code before the optimisation (kept below, in its original operation order), over configurations that cover
every branch of the hot path: ideal and lagged servo, noise on and off, each fault kind, both controller
structures, dither, a zero command, saturation, a ball that leaves the beam and a ball that diverges to inf/NaN.
Every field of every sample, the beam report and the generators' states after the run are compared exactly
(floats by their bits)."""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from twinsync.config import NoiseConfig, PlantConfig, RunConfig, Step
from twinsync.plant.ball_beam import BallBeamPlant
from twinsync.plant.loop import LocalLoop, simulate

# --- the frozen reference (the code as it was before the optimisation; do not "fix" or speed it up) -------------


def _rhs(x, theta_cmd, p):
    r, rdot, theta = x
    if p.servo_tau > 0:
        theta_dot = (theta_cmd - theta) / p.servo_tau
    else:
        theta, theta_dot = theta_cmd, 0.0
    alpha = p.d / p.L * theta
    alpha_dot = p.d / p.L * theta_dot
    rddot = (p.m * r * alpha_dot * alpha_dot - p.m * p.g * math.sin(alpha)) / (p.J / p.R**2 + p.m)
    return (rdot, rddot, theta_dot)


def _rk4(x, theta_cmd, h, p):
    f = _rhs
    a1, b1, c1 = f(x, theta_cmd, p)
    a2, b2, c2 = f((x[0] + 0.5 * h * a1, x[1] + 0.5 * h * b1, x[2] + 0.5 * h * c1), theta_cmd, p)
    a3, b3, c3 = f((x[0] + 0.5 * h * a2, x[1] + 0.5 * h * b2, x[2] + 0.5 * h * c2), theta_cmd, p)
    a4, b4, c4 = f((x[0] + h * a3, x[1] + h * b3, x[2] + h * c3), theta_cmd, p)
    h6 = h / 6.0
    return (x[0] + h6 * (a1 + 2.0 * a2 + 2.0 * a3 + a4), x[1] + h6 * (b1 + 2.0 * b2 + 2.0 * b3 + b4),
            x[2] + h6 * (c1 + 2.0 * c2 + 2.0 * c3 + c4))


@dataclass
class _Fault:
    kind: str
    value: float
    stuck_at: float | None = None

    def params(self, p):
        return replace(p, m=p.m * self.value) if self.kind == "mass" else p

    def actuator(self, theta_cmd, theta_now):
        if self.kind == "actuator-gain":
            return self.value * theta_cmd
        if self.kind == "actuator-stuck":
            if self.stuck_at is None:
                self.stuck_at = theta_now
            return self.stuck_at
        return theta_cmd

    def measurement(self, y):
        return y + self.value if self.kind == "sensor-bias" else y


class _Schedule:
    def __init__(self, faults):
        self.pending = sorted(faults, key=lambda f: f.t_s)
        self.active = []

    def advance(self, t):
        changed = False
        while self.pending and self.pending[0].t_s <= t + 1e-12:
            f = self.pending.pop(0)
            self.active.append(_Fault(f.kind, f.value))
            changed = True
        return changed

    def params(self, p):
        for f in self.active:
            p = f.params(p)
        return p

    def actuator(self, theta_cmd, theta_now):
        for f in self.active:
            theta_cmd = f.actuator(theta_cmd, theta_now)
        return theta_cmd

    def measurement(self, y):
        for f in self.active:
            y = f.measurement(y)
        return y


class _Plant:
    def __init__(self, config, noise, rng, r0=0.0, faults=()):
        self.config, self.noise, self.rng = config, noise, rng
        self.faults = _Schedule(faults)
        self._physics = config
        self.x = (float(r0), 0.0, 0.0)
        self.k = 0
        self.samples_off, self.first_time_s = 0, None
        self._y = self._draw_measurement()
        self._check_beam()

    def saturate(self, u):
        lim = self.config.theta_max
        return float(min(max(u, -lim), lim))

    def step(self, u):
        cfg = self.config
        if self.faults.advance(self.k * cfg.Ts):
            self._physics = self.faults.params(cfg)
        u = self.faults.actuator(self.saturate(u), self.x[2]) if self.faults.active else self.saturate(u)
        x = self.x
        for _ in range(cfg.substeps):
            x = _rk4(x, u, cfg.dt, self._physics)
        if cfg.servo_tau <= 0:
            x = (x[0], x[1], u)
        if self.noise.process_var > 0:
            x = (x[0], x[1] + float(self.rng.normal(0.0, math.sqrt(self.noise.process_var))), x[2])
        self.x = x
        self.k += 1
        self._y = self._draw_measurement()
        self._check_beam()
        return self._y

    def _draw_measurement(self):
        var = self.noise.measurement_var
        y = float(self.x[0] + (self.rng.normal(0.0, math.sqrt(var)) if var > 0 else 0.0))
        return self.faults.measurement(y) if self.faults.active else y

    def on_beam(self):
        c = self.config
        return -c.R <= self.x[0] <= c.L + c.R

    def _check_beam(self):
        if not self.on_beam():
            self.samples_off += 1
            if self.first_time_s is None:
                self.first_time_s = self.k * self.config.Ts


class _PID:
    def __init__(self, c, Ts, u_max, sign):
        self.c, self.Ts, self.u_max, self.sign = c, Ts, u_max, sign
        self.integral, self.d_state, self.y_prev = 0.0, 0.0, None

    def step(self, setpoint, y):
        c, Ts = self.c, self.Ts
        e = setpoint - y
        if self.y_prev is None:
            self.y_prev = y
        a = c.tf / (c.tf + Ts)
        self.d_state = a * self.d_state - (1.0 - a) * (y - self.y_prev) / Ts
        self.y_prev = y
        v = c.kp * e + c.ki * self.integral + c.kd * self.d_state
        u = self.sign * v
        u_sat = min(max(u, -self.u_max), self.u_max)
        if not (u_sat != u) or (e * v < 0):
            self.integral += e * Ts
        return u_sat


class _FilteredPD:
    def __init__(self, c, Ts, u_max, sign):
        self.c, self.Ts, self.u_max, self.sign = c, Ts, u_max, sign
        self.y_f = None

    def step(self, setpoint, y):
        c, Ts = self.c, self.Ts
        if self.y_f is None:
            self.y_f = y
        a = c.filter_tau / (c.filter_tau + Ts)
        y_f = a * self.y_f + (1.0 - a) * y
        v = c.kp * (setpoint - y_f) - c.kd * (y_f - self.y_f) / Ts
        self.y_f = y_f
        u = self.sign * v
        return min(max(u, -self.u_max), self.u_max)


def _reference(cfg: RunConfig, n: int, scenario=None, streams: str = ""):
    """The frozen local loop: (rows of (k, t, u, y, r, rdot, setpoint, off_beam, saturated), beam, plant rng, dither
    rng)."""
    from twinsync.seeds import rng_for

    sc = scenario or cfg.scenario
    rng, drng = rng_for(cfg.seed, f"{streams}plant"), rng_for(cfg.seed, f"{streams}dither")
    p = cfg.plant
    plant = _Plant(p, cfg.noise, rng, r0=sc.r0, faults=cfg.faults if scenario is None else ())
    ctl = (_PID if cfg.controller.structure == "pid" else _FilteredPD)(
        cfg.controller, p.Ts, p.theta_max, math.copysign(1.0, p.acceleration_gain))
    hold, dither = max(1, round(sc.dither_period_s / p.Ts)), 0.0
    rows = []
    for _ in range(n):
        k = plant.k
        t = k * p.Ts
        sp = sc.setpoint(t)
        y = plant._y
        u = ctl.step(sp, y)
        if sc.dither > 0 and k % hold == 0:
            dither = sc.dither * (1.0 if drng.random() < 0.5 else -1.0)
        ua = plant.saturate(u + dither)
        rows.append((k, t, ua, y, float(plant.x[0]), float(plant.x[1]), sp, not plant.on_beam(),
                     abs(ua) >= p.theta_max))
        plant.step(ua)
    beam = {"samples_off_beam": plant.samples_off, "first_off_beam_s": plant.first_time_s}
    return rows, beam, rng, drng


# --- the configurations -------------------------------------------------------------------------------------------

N = 600  # 6 s at the default 100 Hz: every fault below is on for half of it


def _cfg(seed: int = 0, faults: tuple = (), **over) -> RunConfig:
    cfg = RunConfig(seed=seed).with_overrides({"scenario.duration_s": N * 0.01, **over})
    return replace(cfg, faults=faults) if faults else cfg


def _faults(*spec):
    from twinsync.config import FaultConfig

    return tuple(FaultConfig(kind, t, value) for kind, t, value in spec)


QUIET = {"noise.process_var": 0.0, "noise.measurement_var": 0.0}
LAG = {"plant.servo_tau": 0.05}
CASES = {
    "paper-seed0": _cfg(0),
    "paper-seed1": _cfg(1),
    "lag-seed2": _cfg(2, **LAG),
    "quiet": _cfg(0, **QUIET),
    "quiet-lag": _cfg(0, **QUIET, **LAG),
    "process-only": _cfg(3, **{"noise.measurement_var": 0.0}),
    "measurement-only-lag": _cfg(4, **{"noise.process_var": 0.0}, **LAG),
    "mass": _cfg(5, _faults(("mass", 3.0, 2.5))),
    "mass-lag": _cfg(5, _faults(("mass", 3.0, 0.4)), **LAG),
    "sensor-bias": _cfg(6, _faults(("sensor-bias", 3.0, 0.05))),
    "actuator-gain": _cfg(7, _faults(("actuator-gain", 3.0, 0.7))),
    "actuator-stuck-lag": _cfg(8, _faults(("actuator-stuck", 2.0, 0.0)), **LAG),
    "actuator-stuck": _cfg(8, _faults(("actuator-stuck", 2.0, 0.0))),
    "all-faults": _cfg(9, _faults(("sensor-bias", 1.0, -0.02), ("mass", 2.0, 1.5), ("actuator-gain", 2.5, 0.0),
                                  ("actuator-stuck", 4.0, 0.0))),
    "pd-filtered": _cfg(10, **{"controller.structure": "pd-filtered", "controller.kp": 10.0, "controller.kd": 10.0,
                               "controller.ki": 0.0, "controller.filter_tau": 0.05}),
    "zero-command": _cfg(11, **QUIET, **{"controller.kp": 0.0, "controller.ki": 0.0, "controller.kd": 0.0,
                                         "scenario.r0": 0.5}),
    "off-beam": (lambda c: replace(c, scenario=replace(c.scenario, r0=0.9, steps=(Step(0.0, 1.3),))))(_cfg(12)),
    "huge": _cfg(13, **LAG, **{"plant.g": 1e308, "plant.theta_max": 3.0, "scenario.r0": 0.5}),
    "huge-ideal": _cfg(13, **{"plant.g": 1e308, "plant.theta_max": 3.0, "scenario.r0": 0.5}),
}


def _bits(rows) -> bytes:
    return b"".join(struct.pack("<qdddddd??", *row) for row in rows)


def _fields(s) -> tuple:
    return (s.k, s.t, s.u, s.y, s.r, s.rdot, s.setpoint, s.off_beam, s.saturated)


def _first_difference(got, want) -> str:
    for i, (a, b) in enumerate(zip(got, want, strict=True)):
        if _bits([a]) != _bits([b]):
            return f"sample {i}: got {a}, want {b}"
    return "none"


#: what a case must reach (on the reference's rows), so that it covers the branch it is there for
COVERS = {
    "paper-seed0": lambda rows: any(row[8] for row in rows),  # saturation
    "off-beam": lambda rows: any(row[7] for row in rows),
    "zero-command": lambda rows: all(row[2] == 0.0 for row in rows),  # a signed zero: rk4_step itself runs
    "huge": lambda rows: any(abs(row[4]) > 1e300 for row in rows),  # beyond the shortcut's bounds
    "huge-ideal": lambda rows: any(abs(row[4]) > 1e300 for row in rows),
}


@pytest.mark.parametrize("name", list(CASES))
def test_the_local_loop_is_the_frozen_one_bit_for_bit(name):
    cfg = CASES[name]
    want, beam, rng, drng = _reference(cfg, N)
    assert COVERS.get(name, lambda _rows: True)(want)
    loop = LocalLoop.of_run(cfg)
    got = [_fields(loop.step()) for _ in range(N)]
    assert _bits(got) == _bits(want), _first_difference(got, want)
    assert loop.plant.beam.as_dict() == beam
    assert loop.plant.rng.bit_generator.state == rng.bit_generator.state
    assert loop.dither_rng.bit_generator.state == drng.bit_generator.state


@pytest.mark.parametrize("name", ["paper-seed0", "lag-seed2", "all-faults", "quiet"])
def test_simulate_is_the_frozen_loop(name):
    cfg = CASES[name]
    want, beam, rng, _ = _reference(cfg, N)
    loop = LocalLoop.of_run(cfg)
    tr = simulate(loop, N)
    cols = list(zip(*want, strict=True))
    for i, f in enumerate(("t", "u", "y", "r", "rdot", "setpoint", "off_beam", "saturated"), start=1):
        assert np.asarray(cols[i]).tobytes() == getattr(tr, f).tobytes(), f
    off = [row[1] for row in want if row[7]]  # the trace's report counts its samples (not the state after the last)
    assert tr.beam == {"samples_off_beam": len(off), "first_off_beam_s": off[0] if off else None}
    assert loop.plant.beam.as_dict() == beam
    assert loop.plant.rng.bit_generator.state == rng.bit_generator.state


@pytest.mark.parametrize("seed", [0, 3])
def test_the_identification_run_with_dither_is_the_frozen_one(seed):
    cfg = RunConfig(seed=seed)
    sc = cfg.identify.scenario().with_duration(N * 0.01)
    want, beam, rng, drng = _reference(cfg, N, sc, streams="identify-")
    loop = LocalLoop.of_run(cfg, sc, streams="identify-")
    got = [_fields(loop.step()) for _ in range(N)]
    assert _bits(got) == _bits(want), _first_difference(got, want)
    assert loop.plant.beam.as_dict() == beam
    assert loop.plant.rng.bit_generator.state == rng.bit_generator.state
    assert loop.dither_rng.bit_generator.state == drng.bit_generator.state


@pytest.mark.parametrize("servo_tau", [0.0, 0.05])
@pytest.mark.parametrize("noise", [NoiseConfig(), NoiseConfig(process_var=0.0, measurement_var=0.0)])
@pytest.mark.parametrize("g", [9.8, 1e308])
def test_the_plant_alone_is_the_frozen_one_for_any_command(servo_tau, noise, g):
    """Commands the loop never sends: beyond the limits, signed zeros, NaN; a ball far off; one that overflows to
    inf and NaN (g = 1e308 under a held command)."""
    p = replace(PlantConfig(), servo_tau=servo_tau, g=g, d=1.0, theta_max=3.0)
    cmds = [0.0, -0.0, 0.3, -5.0, 5.0, 1e-300, -1e-300, 0.5, -0.5, 0.1, 0.0] * 3 + [1.5] * 300
    overflowed = False
    for r0 in (0.5, -0.0, 3.0):
        old = _Plant(p, noise, np.random.default_rng(42), r0=r0)
        new = BallBeamPlant(p, noise, np.random.default_rng(42), r0=r0)
        for u in cmds:
            a, b = old.step(u), new.step(u)
            assert struct.pack("<4d", a, *old.x) == struct.pack("<4d", b, *new.x), (u, r0)
            assert old.k == new.k and old.on_beam() == new.on_beam
        assert old.rng.bit_generator.state == new.rng.bit_generator.state
        assert (old.samples_off, old.first_time_s) == (new.beam.samples_off, new.beam.first_time_s)
        overflowed |= not math.isfinite(old.x[0])
        for u in (float("nan"), 0.1):  # a NaN command: the state is NaN from then on
            a, b = old.step(u), new.step(u)
            assert struct.pack("<4d", a, *old.x) == struct.pack("<4d", b, *new.x), (u, r0)
    assert overflowed == (g > 1e300)


@pytest.mark.parametrize("block", [1, 2, 7, 512])
def test_normals_in_blocks_are_the_single_draws_and_leave_the_generator_where_they_would(block):
    from twinsync.plant.ball_beam import NormalStream

    one, many = np.random.default_rng(5), NormalStream(np.random.default_rng(5), block)
    for n in (0, 1, 6, 7, 20, 1):  # a block's end, the middle of one, none drawn since the last look
        want = [float(one.standard_normal()) for _ in range(n)]
        got = [many.next() for _ in range(n)]
        assert struct.pack(f"<{n}d", *got) == struct.pack(f"<{n}d", *want)
        assert many.rng.bit_generator.state == one.bit_generator.state
        assert many.rng.random() == one.random()  # the generator itself goes on from there


_pos = st.floats(min_value=1e-6, max_value=1e6, allow_nan=False, allow_infinity=False)


@settings(max_examples=60, deadline=None)
@given(m=_pos, g=_pos, d_over_l=st.floats(min_value=1e-3, max_value=1.0), servo_tau=st.sampled_from([0.0, 0.01, 0.3]),
       theta_max=st.floats(min_value=0.01, max_value=3.0), r0=st.floats(min_value=-5.0, max_value=5.0),
       noisy=st.booleans(), seed=st.integers(0, 2**32 - 1),
       cmds=st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64) | st.sampled_from([0.0, -0.0]),
                     min_size=1, max_size=25))
def test_the_plant_is_the_frozen_one_for_any_parameters(m, g, d_over_l, servo_tau, theta_max, r0, noisy, seed, cmds):
    p = replace(PlantConfig(), m=m, g=g, d=d_over_l, L=1.0, servo_tau=servo_tau, theta_max=theta_max)
    noise = NoiseConfig() if noisy else NoiseConfig(process_var=0.0, measurement_var=0.0)
    old = _Plant(p, noise, np.random.default_rng(seed), r0=r0)
    new = BallBeamPlant(p, noise, np.random.default_rng(seed), r0=r0, noise_block=7)
    for u in cmds:
        a, b = old.step(u), new.step(u)
        assert struct.pack("<4d", a, *old.x) == struct.pack("<4d", b, *new.x), u
    assert old.rng.bit_generator.state == new.rng.bit_generator.state
    assert (old.samples_off, old.first_time_s) == (new.beam.samples_off, new.beam.first_time_s)


def test_a_radius_whose_square_underflows_fails_at_the_first_step_as_before():
    p = replace(PlantConfig(), R=1e-170)
    old, new = _Plant(p, NoiseConfig(), np.random.default_rng(0)), BallBeamPlant(p, NoiseConfig(),
                                                                               np.random.default_rng(0))
    for plant in (old, new):
        with pytest.raises(ZeroDivisionError):
            plant.step(0.1)
