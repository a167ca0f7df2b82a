"""Scenarios as data: the setpoint profile, duration and initial condition of a run.

A scenario is a frozen dataclass and can be loaded from TOML::

    name = "paper"
    duration_s = 50.0
    r0 = 0.0
    [[steps]]          # setpoint steps: value (m) from time (s)
    t = 0.0
    value = 1.0
    [[ramps]]          # ramps added to the setpoint: slope (m/s) from time (s)
    t = 25.0
    slope = 0.01
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class Step:
    t: float  # s
    value: float  # m, the setpoint from t on (replaces earlier steps)


@dataclass(frozen=True)
class Ramp:
    t: float  # s
    slope: float  # m/s, added to the setpoint from t on


@dataclass(frozen=True)
class Scenario:
    name: str
    duration_s: float
    steps: tuple[Step, ...] = (Step(0.0, 0.0),)
    ramps: tuple[Ramp, ...] = ()
    r0: float = 0.0  # initial ball position, m (at rest)
    dither: float = 0.0  # amplitude of a PRBS added to the gear command, rad (identification)
    dither_period_s: float = 0.1  # PRBS minimum hold time, s

    def __post_init__(self) -> None:
        if not self.duration_s > 0:
            raise ValueError(f"scenario {self.name!r}: duration_s must be > 0 (got {self.duration_s})")
        if self.dither < 0 or self.dither_period_s <= 0:
            raise ValueError(f"scenario {self.name!r}: dither must be >= 0 and dither_period_s > 0")

    def n_samples(self, Ts: float) -> int:
        return int(round(self.duration_s / Ts))

    def setpoint(self, t: float) -> float:
        """Setpoint (m) at time t (s)."""
        value = 0.0
        for s in self.steps:
            if t >= s.t:
                value = s.value
        for r in self.ramps:
            if t >= r.t:
                value += r.slope * (t - r.t)
        return value

    def setpoints(self, Ts: float) -> np.ndarray:
        """Setpoint at every sample k*Ts, k = 0..n-1 (m)."""
        return np.array([self.setpoint(k * Ts) for k in range(self.n_samples(Ts))])

    def with_duration(self, duration_s: float) -> Scenario:
        return replace(self, duration_s=duration_s)


PAPER = Scenario(name="paper", duration_s=50.0, steps=(Step(0.0, 1.0),), ramps=(Ramp(25.0, 0.01),))


def identification_scenario(duration_s: float = 300.0) -> Scenario:
    """Closed-loop identification experiment: setpoint steps over the beam plus a PRBS dither (rad)."""
    levels = (0.3, 0.7, 0.5, 0.2, 0.8, 0.4, 0.6, 0.3, 0.75, 0.5)
    period = duration_s / len(levels)
    steps = tuple(Step(i * period, v) for i, v in enumerate(levels))
    return Scenario(name="identify", duration_s=duration_s, steps=steps, r0=0.5, dither=0.3, dither_period_s=0.1)


BUILTIN: dict[str, Scenario] = {"paper": PAPER, "identify": identification_scenario()}


def load_scenario(name_or_path: str) -> Scenario:
    """A built-in scenario by name, or one read from a TOML file; ValueError names the problem."""
    if name_or_path in BUILTIN:
        return BUILTIN[name_or_path]
    path = Path(name_or_path)
    if not path.exists():
        raise ValueError(f"unknown scenario {name_or_path!r} (built-in: {', '.join(BUILTIN)}; or a .toml file)")
    try:
        data = tomllib.loads(path.read_text())
        return Scenario(
            name=str(data.get("name", path.stem)),
            duration_s=float(data["duration_s"]),
            steps=tuple(Step(float(s["t"]), float(s["value"])) for s in data.get("steps", [])) or (Step(0, 0),),
            ramps=tuple(Ramp(float(r["t"]), float(r["slope"])) for r in data.get("ramps", [])),
            r0=float(data.get("r0", 0.0)),
            dither=float(data.get("dither", 0.0)),
            dither_period_s=float(data.get("dither_period_s", 0.1)),
        )
    except (tomllib.TOMLDecodeError, KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"scenario file {path}: {exc}") from None
