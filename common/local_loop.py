"""The plant side of a run: ball and beam under its local controller, one sample at a time.

At sample k the loop reads the measurement y_k, computes the gear command u_k = PID(setpoint_k, y_k)
(+ an optional PRBS dither for identification), records the sample and then holds u_k over
[k Ts, (k+1) Ts). The plant never depends on the cloud.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from twinsync.config import ControllerConfig, FaultConfig, NoiseConfig, PlantConfig, RunConfig, ScenarioConfig
from twinsync.controller import make_controller
from twinsync.plant import BallBeamPlant
from twinsync.seeds import rng_for


@dataclass(frozen=True)
class PlantSample:
    """What the plant knows at sample k (SI units)."""

    k: int
    t: float  # s since run start
    u: float  # gear command applied over the coming period, rad (saturated)
    y: float  # measured position, m
    r: float  # true position, m
    rdot: float  # true velocity, m/s
    setpoint: float  # m
    off_beam: bool
    saturated: bool  # the applied command is at the gear-angle limit


class LocalLoop:
    """Plant + local controller for one plant instance; ``step()`` yields the next :class:`PlantSample`."""

    def __init__(
        self,
        scenario: ScenarioConfig,
        plant: PlantConfig,
        noise: NoiseConfig,
        controller: ControllerConfig,
        rng: np.random.Generator,
        dither_rng: np.random.Generator | None = None,
        faults: tuple[FaultConfig, ...] = (),
    ):
        self.scenario = scenario
        self.plant = BallBeamPlant(plant, noise, rng, r0=scenario.r0, faults=faults)
        self.pid = make_controller(controller, plant)
        self.Ts = plant.Ts
        self.dither_rng = dither_rng
        self._hold = max(1, round(scenario.dither_period_s / plant.Ts))
        self._dither = 0.0
        if scenario.dither > 0 and dither_rng is None:
            raise ValueError("a scenario with dither needs a dither generator")

    def step(self) -> PlantSample:
        p = self.plant
        k = p.k
        t = k * self.Ts
        sp = self.scenario.setpoint(t)
        y = p.measure()
        u = self.pid.step(sp, y)
        if self.scenario.dither > 0 and k % self._hold == 0:
            self._dither = self.scenario.dither * (1.0 if self.dither_rng.random() < 0.5 else -1.0)
        u_applied = p.saturate(u + self._dither)
        sample = PlantSample(
            k=k,
            t=t,
            u=u_applied,
            y=y,
            r=p.position,
            rdot=p.velocity,
            setpoint=sp,
            off_beam=not p.on_beam,
            saturated=abs(u_applied) >= p.config.theta_max,
        )
        p.step(u_applied)
        return sample

    @classmethod
    def of_run(cls, cfg: RunConfig, scenario: ScenarioConfig | None = None, streams: str = "") -> LocalLoop:
        """The local loop of a run (its scenario and faults), or of another scenario such as the identification
        experiment (on the healthy plant), with the run seed's generators ``{streams}plant`` and
        ``{streams}dither``."""
        return cls(scenario or cfg.scenario, cfg.plant, cfg.noise, cfg.controller, rng_for(cfg.seed, f"{streams}plant"),
                   rng_for(cfg.seed, f"{streams}dither"), faults=cfg.faults if scenario is None else ())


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
        def col(name: str, dtype=float) -> np.ndarray:
            return np.array([getattr(s, name) for s in samples], dtype=dtype)

        return cls(
            t=col("t"), u=col("u"), y=col("y"), r=col("r"), rdot=col("rdot"),
            setpoint=col("setpoint"), saturated=col("saturated", bool), off_beam=col("off_beam", bool), beam=beam,
        )


def beam_report(t: np.ndarray, off_beam: np.ndarray) -> dict:
    """Samples with the ball beyond the beam's ends and the first such time (s), from per-sample flags."""
    off = np.flatnonzero(off_beam)
    return {"samples_off_beam": int(len(off)), "first_off_beam_s": float(t[off[0]]) if len(off) else None}


def simulate(loop: LocalLoop, n: int, progress: Callable[[int, int], None] | None = None,
             every: int = 2000) -> PlantTrace:
    """Run ``n`` samples of a local loop; ``progress(done, n)`` every ``every`` samples if given."""
    samples = []
    for i in range(n):
        samples.append(loop.step())
        if progress is not None and (i + 1) % every == 0:
            progress(i + 1, n)
    t = np.array([s.t for s in samples])
    return PlantTrace.from_samples(samples, beam_report(t, np.array([s.off_beam for s in samples], bool)))
