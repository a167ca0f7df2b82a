"""The plant side of a run: ball and beam under its local controller, one sample at a time.

At sample k the loop reads the measurement y_k, computes the gear command u_k = PID(setpoint_k, y_k)
(+ an optional PRBS dither for identification), records the sample and then holds u_k over
[k Ts, (k+1) Ts). The plant never depends on the cloud.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from twinsync.config import (
    ControllerConfig,
    FaultConfig,
    NoiseConfig,
    PlantConfig,
    RunConfig,
    ScenarioConfig,
    setpoint_at,
)
from twinsync.plant.ball_beam import NOISE_BLOCK, BallBeamPlant
from twinsync.plant.controller import make_controller
from twinsync.seeds import rng_for


class PlantSample(NamedTuple):
    """What the plant knows at sample k (SI units). A named tuple: made once per sample, it must be cheap."""

    k: int
    t: float  # s since run start
    u: float  # gear command applied over the coming period, rad (saturated)
    y: float  # measured position, m
    r: float  # true position, m
    rdot: float  # true velocity, m/s
    setpoint: float  # m
    off_beam: bool
    saturated: bool  # the applied command is at the gear-angle limit


_new_tuple = tuple.__new__


class LocalLoop:
    """Plant + local controller for one plant instance; ``step()`` yields the next :class:`PlantSample`.

    ``noise_block`` > 1: the plant draws its noise in blocks (the same numbers; its generator is then reached through
    ``plant.rng``: :class:`~twinsync.plant.ball_beam.NormalStream`), as :meth:`of_run`, which owns its generators,
    does."""

    def __init__(
        self,
        scenario: ScenarioConfig,
        plant: PlantConfig,
        noise: NoiseConfig,
        controller: ControllerConfig,
        rng: np.random.Generator,
        dither_rng: np.random.Generator | None = None,
        faults: tuple[FaultConfig, ...] = (),
        noise_block: int = 1,
    ):
        self.scenario = scenario
        self.plant = BallBeamPlant(plant, noise, rng, r0=scenario.r0, faults=faults, noise_block=noise_block)
        self.pid = make_controller(controller, plant)
        self.Ts = plant.Ts
        self.dither_rng = dither_rng
        self._hold = max(1, round(scenario.dither_period_s / plant.Ts))
        self._dither = 0.0
        if scenario.dither > 0 and dither_rng is None:
            raise ValueError("a scenario with dither needs a dither generator")
        self._steps, self._ramps = scenario.steps, scenario.ramps  # scenario.setpoint(t), one call fewer
        self._lim = plant.theta_max
        self._lo, self._hi = -plant.R, plant.L + plant.R  # the plant's on_beam bounds

    def step(self) -> PlantSample:
        p = self.plant
        k = p.k
        t = k * self.Ts
        sp = setpoint_at(self._steps, self._ramps, t)
        y = p._y  # p.measure()
        u = self.pid.step(sp, y)
        if self.scenario.dither > 0 and k % self._hold == 0:
            self._dither = self.scenario.dither * (1.0 if self.dither_rng.random() < 0.5 else -1.0)
        lim = self._lim
        u_applied = float(min(max(u + self._dither, -lim), lim))  # p.saturate
        r, rdot, _ = p.x
        sample = _new_tuple(PlantSample, (k, t, u_applied, y, r, rdot, sp, not self._lo <= r <= self._hi,
                                          abs(u_applied) >= lim))  # PlantSample(...) without its Python __new__
        p.step(u_applied)
        return sample

    def beam(self) -> dict:
        """``samples_off_beam`` and ``first_off_beam_s`` (s) of the samples :meth:`step` returned (their
        ``off_beam`` flags): the plant's count, less its current state (the one after the last sample's period,
        never a sample of the run)."""
        report = self.plant.beam.as_dict()
        if not self.plant.on_beam:
            n = report["samples_off_beam"] - 1
            report = {"samples_off_beam": n, "first_off_beam_s": report["first_off_beam_s"] if n else None}
        return report

    @classmethod
    def of_run(cls, cfg: RunConfig, scenario: ScenarioConfig | None = None, streams: str = "") -> LocalLoop:
        """The local loop of a run (its scenario and faults), or of another scenario such as the identification
        experiment (on the healthy plant), with the run seed's generators ``{streams}plant`` and
        ``{streams}dither``."""
        return cls(scenario or cfg.scenario, cfg.plant, cfg.noise, cfg.controller, rng_for(cfg.seed, f"{streams}plant"),
                   rng_for(cfg.seed, f"{streams}dither"), faults=cfg.faults if scenario is None else (),
                   noise_block=NOISE_BLOCK)


@dataclass
class PlantTrace:
    """A whole plant run as arrays (index = sample k)."""

    t: np.ndarray
    u: np.ndarray
    y: np.ndarray
    r: np.ndarray
    rdot: np.ndarray
    setpoint: np.ndarray
    saturated: np.ndarray
    off_beam: np.ndarray
    beam: dict = field(default_factory=dict)

    @property
    def saturation_fraction(self) -> float:
        return float(np.mean(self.saturated))

    @classmethod
    def from_samples(cls, samples: list[PlantSample], beam: dict) -> PlantTrace:
        _, t, u, y, r, rdot, sp, off, sat = zip(*samples, strict=True) if samples else ((),) * 9

        def col(values: tuple, dtype=float) -> np.ndarray:
            return np.array(values, dtype=dtype)

        return cls(t=col(t), u=col(u), y=col(y), r=col(r), rdot=col(rdot), setpoint=col(sp), saturated=col(sat, bool),
                   off_beam=col(off, bool), beam=beam)


def beam_report(t: np.ndarray, off_beam: np.ndarray) -> dict:
    """Samples with the ball beyond the beam's ends and the first such time (s), from per-sample flags."""
    off = np.flatnonzero(off_beam)
    return {"samples_off_beam": int(len(off)), "first_off_beam_s": float(t[off[0]]) if len(off) else None}


def simulate(loop: LocalLoop, n: int, progress: Callable[[int, int], None] | None = None,
             every: int = 2000) -> PlantTrace:
    """Run ``n`` samples of a local loop; ``progress(done, n)`` every ``every`` samples if given."""
    step = loop.step
    if progress is None:
        samples = [step() for _ in range(n)]
    else:
        samples = []
        for i in range(n):
            samples.append(step())
            if (i + 1) % every == 0:
                progress(i + 1, n)
    trace = PlantTrace.from_samples(samples, {})
    trace.beam = beam_report(trace.t, trace.off_beam)
    return trace


__all__ = ["LocalLoop", "PlantSample", "PlantTrace", "beam_report", "simulate"]
