"""The paper's experiment in one process: identify, run the plant, push its samples through the impaired
uplink into each twin, and score y' against the plant.

The per-sample order here is the contract the distributed services follow in lockstep: at tick k the
plant emits sample k, the link takes it, delivers what is due at tick k, the twin receives those packets
and then steps to k.
"""

from __future__ import annotations

import platform
from dataclasses import dataclass, field

import numpy as np

from common.bound import kalman_bound
from common.controller import PIDConfig
from common.impairment import LockstepLink, Packet, delay_ticks, make_impairment
from common.local_loop import LocalLoop, PlantTrace, simulate
from common.metrics import error_metrics
from common.plant import PlantConfig
from common.scenario import PAPER, Scenario, identification_scenario
from common.seeds import rng_for
from common.sysid import IdentifiedModel, fit_armax
from common.twins import PAPER_ARCHS, TwinContext, make_twin, resolve

#: The paper's published figures: mean |y - y'| (m) and settling time (s); I was unstable.
PAPER_RESULTS: dict[str, dict] = {
    "controller-copy": {"mean_abs_error": None, "settling_time_s": None, "note": "unstable"},
    "kalman": {"mean_abs_error": 0.0193, "settling_time_s": 11.22, "note": ""},
    "pid-tracking": {"mean_abs_error": 0.0054, "settling_time_s": 1.77, "note": ""},
}


@dataclass(frozen=True)
class ExperimentConfig:
    seed: int = 0
    scenario: Scenario = PAPER
    plant: PlantConfig = field(default_factory=PlantConfig)
    pid: PIDConfig = field(default_factory=PIDConfig)
    impairment: str = "bernoulli"
    delay_s: float = 0.040
    loss: float = 0.025

    def __post_init__(self) -> None:
        make_impairment(self.impairment, np.random.default_rng(0), delay_s=self.delay_s, loss=self.loss)

    @property
    def n_samples(self) -> int:
        return self.scenario.n_samples(self.plant.Ts)

    def link(self) -> LockstepLink:
        imp = make_impairment(self.impairment, rng_for(self.seed, "link"), delay_s=self.delay_s, loss=self.loss)
        return LockstepLink(imp, self.plant.Ts)

    def local_loop(self) -> LocalLoop:
        return LocalLoop(self.scenario, self.plant, self.pid, rng_for(self.seed, "plant"), rng_for(self.seed, "dither"))

    def twin_context(self, model: IdentifiedModel) -> TwinContext:
        return TwinContext(model=model, scenario=self.scenario, pid=self.pid,
                           process_var=self.plant.process_var, measurement_var=self.plant.measurement_var)


def identify(seed: int, plant: PlantConfig | None = None, pid: PIDConfig | None = None,
             duration_s: float = 300.0) -> tuple[IdentifiedModel, PlantTrace]:
    """Run the closed-loop identification experiment (steps + PRBS dither) and fit the model."""
    plant = plant or PlantConfig()
    scenario = identification_scenario(duration_s)
    loop = LocalLoop(scenario, plant, pid or PIDConfig(), rng_for(seed, "identify-plant"),
                     rng_for(seed, "identify-dither"))
    trace = simulate(loop, scenario.n_samples(plant.Ts))
    return fit_armax(trace.u, trace.y, plant.Ts), trace


@dataclass
class TwinRun:
    arch: str
    y_twin: np.ndarray  # y'_k, m
    lost: np.ndarray  # bool per sample k


def run_twin(cfg: ExperimentConfig, model: IdentifiedModel, trace: PlantTrace, arch: str) -> TwinRun:
    """Feed a recorded plant trace through a fresh link (seeded) into one twin, tick by tick."""
    twin = make_twin(arch, cfg.twin_context(model))
    link = cfg.link()
    n = len(trace.t)
    y_twin = np.empty(n)
    lost = np.zeros(n, bool)
    for k in range(n):
        fate, _ = link.send(Packet(k, float(trace.t[k]), float(trace.u[k]), float(trace.y[k])))
        lost[k] = fate.lost
        for pkt in link.deliver(k):
            twin.receive(pkt)
        y_twin[k] = twin.step(k)
    return TwinRun(resolve(arch), y_twin, lost)


def score(t: np.ndarray, r_true: np.ndarray, y_meas: np.ndarray, y_twin: np.ndarray) -> dict:
    """The metrics of one twin against the true and the measured position (JSON-ready)."""
    vs_true = error_metrics(t, r_true, y_twin)
    vs_meas = error_metrics(t, y_meas, y_twin)
    return {
        "mean_abs_error_true": vs_true.mean_abs,
        "mean_abs_error_measured": vs_meas.mean_abs,
        "rms_error_true": vs_true.rms,
        "rms_error_measured": vs_meas.rms,
        "max_abs_error_after_25s_true": vs_true.max_abs_after,
        "settling_time_s": vs_true.settling_time_s,
        "settling_time_robust_s": vs_true.settling_time_robust_s,
        "settling_time_measured_s": vs_meas.settling_time_s,
        "settling_time_robust_measured_s": vs_meas.settling_time_robust_s,
    }


@dataclass
class ExperimentResult:
    config: ExperimentConfig
    model: IdentifiedModel
    trace: PlantTrace
    runs: dict[str, TwinRun]
    metrics: dict[str, dict]

    def to_json(self) -> dict:
        cfg = self.config
        return result_json(
            model=self.model, plant=cfg.plant, scenario=cfg.scenario.name, seed=cfg.seed, delay_s=cfg.delay_s,
            loss=cfg.loss, samples=len(self.trace.t), saturation_fraction=self.trace.saturation_fraction,
            beam=self.trace.beam, packets_lost=int(next(iter(self.runs.values())).lost.sum()) if self.runs else 0,
            metrics=self.metrics,
        )


def result_json(*, model: IdentifiedModel, plant: PlantConfig, scenario: str, seed: int, delay_s: float,
                loss: float, samples: int, saturation_fraction: float, beam: dict, packets_lost: int,
                metrics: dict[str, dict]) -> dict:
    """The result object of ``twinsync experiment --json``; ``twinsync report`` builds the same from a log."""
    bound = kalman_bound(model, plant.process_var, plant.measurement_var, delay_ticks(delay_s, plant.Ts))
    return {
        "seed": seed,
        "scenario": scenario,
        "delay_s": delay_s,
        "loss": loss,
        "samples": samples,
        "acceleration_gain": model.acceleration_gain,
        "true_acceleration_gain": plant.params.acceleration_gain,
        "bound": bound.as_dict(),
        "plant": {"saturation_fraction": saturation_fraction, **beam},
        "packets_lost": packets_lost,
        "architectures": metrics,
    }


def run_experiment(cfg: ExperimentConfig, model: IdentifiedModel, archs: tuple[str, ...] = PAPER_ARCHS,
                   trace: PlantTrace | None = None) -> ExperimentResult:
    """Run the scenario once on the plant and score every architecture on the same samples and link."""
    trace = trace if trace is not None else simulate(cfg.local_loop(), cfg.n_samples)
    runs = {resolve(a): run_twin(cfg, model, trace, a) for a in archs}
    metrics = {a: score(trace.t, trace.r, trace.y, run.y_twin) for a, run in runs.items()}
    return ExperimentResult(cfg, model, trace, runs, metrics)


def mean_over_seeds(results: list[dict]) -> dict[str, dict]:
    """Per architecture, the mean of each metric over seeds (None where any seed never settled)."""
    out: dict[str, dict] = {}
    for arch in results[0]["architectures"]:
        rows = [r["architectures"][arch] for r in results]
        agg = {}
        for key in rows[0]:
            vals = [row[key] for row in rows]
            agg[key] = None if any(v is None for v in vals) else float(np.mean(vals))
            if key.startswith("settling"):
                agg[key.replace("settling_time", "settled_runs").removesuffix("_s")] = sum(v is not None for v in vals)
        out[arch] = agg
    return out


def versions() -> dict[str, str]:
    import importlib.metadata as md

    out = {"python": platform.python_version()}
    for pkg in ("twinsync", "numpy", "scipy", "filterpy", "control", "eclipse-zenoh", "mcap"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = "unknown"
    return out
