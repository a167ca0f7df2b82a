"""The paper's experiment in one process: with the identified model (:mod:`twinsync.studies.identification`), run
the plant, push its samples through the impaired uplink into each twin, and score y' against the plant.

The per-sample order here is the contract the distributed services follow in lockstep: at tick k the
plant emits sample k, the link takes it, delivers what is due at tick k, the twin receives those packets
and then steps to k.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from twinsync.config import RunConfig
from twinsync.limits import Limits
from twinsync.link.impairment import Packet
from twinsync.link.netem import uplink_link
from twinsync.monitor.fault import FaultDetector
from twinsync.monitor.health import SyncMonitor
from twinsync.nodes import LockstepClock, ProxyNode, Rejected, TwinNode
from twinsync.plant.faults import first_fault_s
from twinsync.plant.loop import LocalLoop, PlantTrace, simulate
from twinsync.scoring.bound import Bounds, best_twin, bounds_for_run
from twinsync.scoring.headline import headline
from twinsync.scoring.metrics import score
from twinsync.scoring.result import (
    COUNTED,
    BoundRatio,
    MeanOfSeeds,
    MeanTwinMetrics,
    RunResult,
    SeedsResult,
    TwinMetrics,
    to_json,
)
from twinsync.sysid.model import IdentifiedModel
from twinsync.twins import PAPER_ARCHS, TwinContext, make_twin, prior_velocity_var, resolve
from twinsync.twins.noise_model import noise_from_model


@dataclass
class TwinRun:
    arch: str
    y_twin: np.ndarray  # y'_k, m
    lost: np.ndarray  # bool per sample k
    health: np.ndarray  # the sync test's statistic per tick (>= 1 raises the alarm; NaN: cannot tell yet)
    sync_est: np.ndarray  # the twin's estimate of its sync error per tick, m (NaN likewise)
    alarm: np.ndarray  # bool per tick: the twin's sync alarm (twinsync.monitor.health)
    fault: np.ndarray  # bool per tick: the twin's fault detector (twinsync.monitor.fault)


def run_twin(cfg: RunConfig, model: IdentifiedModel, trace: PlantTrace, arch: str) -> TwinRun:
    """Feed a recorded plant trace through a fresh link (seeded) into one twin, tick by tick, on the same node
    cores as the services in lockstep: at tick k the proxy node takes sample k and releases what is due at k,
    the twin node receives those packets and steps to k (and tests its health)."""
    clock = LockstepClock(cfg.plant.Ts)
    limits = Limits.of(cfg)
    proxy = ProxyNode(uplink_link(cfg), clock, cfg.twin.window, limits)
    ctx = TwinContext.of_run(cfg, model)
    if ctx.noise_fits is None:  # the twin and its monitor both want the model's (q, r): one fit for the two
        ctx = replace(ctx, noise_fits=_once(noise_from_model))
    node = TwinNode(make_twin(arch, ctx), clock, cfg.twin.window, SyncMonitor.of_context(ctx), limits=limits,
                    detector=FaultDetector.of_context(ctx, cfg.twin.fault_threshold))
    n = len(trace.t)
    node.start(n)
    nan = math.nan
    y_twin, lost, alarm, fault = [0.0] * n, [False] * n, [False] * n, [False] * n
    health, sync_est = [nan] * n, [nan] * n
    on_uplink, release, on_frame, new = proxy.on_uplink, proxy.release, node.on_frame, tuple.__new__
    for k, t, u, y in zip(range(n), trace.t.tolist(), trace.u.tolist(), trace.y.tolist(), strict=True):
        sent = on_uplink(new(Packet, (k, t, u, y)), k)  # (tuple.__new__: Packet's fields, without its __new__)
        lost[k] = type(sent) is Rejected or sent.fate.lost  # refused: beyond the run's limits, never sent on
        (tick,) = on_frame(k, release(k))
        y_twin[k] = tick.y
        alarm[k], fault[k] = tick.alarm, tick.fault
        if tick.health is not None:
            health[k], sync_est[k] = tick.health, tick.sync_est
    y_twin, lost, alarm = np.array(y_twin, float), np.array(lost, bool), np.array(alarm, bool)
    health, sync_est = np.array(health, float), np.array(sync_est, float)
    return TwinRun(resolve(arch), y_twin, lost, health, sync_est, alarm, np.array(fault, bool))


def _once(fn: Callable):
    """``fn`` of one argument, remembering its result (or its ValueError) for the last argument it was called with."""
    memo: list = []

    def once(arg):
        if not memo or memo[0] is not arg:
            try:
                memo[:] = [arg, fn(arg), None]
            except ValueError as exc:
                memo[:] = [arg, None, exc]
        if memo[2] is not None:
            raise memo[2]
        return memo[1]

    return once


@dataclass
class ExperimentResult:
    config: RunConfig
    model: IdentifiedModel
    trace: PlantTrace
    runs: dict[str, TwinRun]
    metrics: dict[str, TwinMetrics]

    def to_json(self, archs: tuple[str, ...] | None = None) -> dict:
        """:meth:`result` as JSON (builtins: ``twinsync experiment --json``)."""
        return to_json(self.result(archs))

    def result(self, archs: tuple[str, ...] | None = None) -> RunResult:
        """The scored run, of every architecture run or only ``archs``."""
        metrics = self.metrics if archs is None else {a: self.metrics[resolve(a)] for a in archs}
        return result_json(
            config=self.config, model=self.model, samples=len(self.trace.t),
            saturation_fraction=self.trace.saturation_fraction,
            beam=self.trace.beam, packets_lost=int(next(iter(self.runs.values())).lost.sum()) if self.runs else 0,
            metrics=metrics,
        )


def result_json(*, config: RunConfig, model: IdentifiedModel, samples: int, saturation_fraction: float,
                beam: dict, packets_lost: int, metrics: dict[str, TwinMetrics], complete: bool = True,
                samples_expected: int | None = None, bounds_for: Callable[..., Bounds] | None = None) -> RunResult:
    """The result object of ``twinsync experiment --json``; ``twinsync report`` builds the same from a log.
    ``bounds_for``: what gives the bound, called as :func:`~twinsync.scoring.bound.bounds_for_run` (default; the
    evaluator's is :func:`twinsync.studies.model_cache.cached_bounds`: the same numbers without scipy). A run scored
    on the measured y (``config.reference``: a plant without truth) says so (``reference``) and has no bound, no
    bound ratio and no headline: the bound is the configured plant's, against its truth, not this plant's."""
    net = config.network
    measured = config.reference == "measured"
    bound = None if measured else (bounds_for or bounds_for_run)(config, model, n_samples=samples,
                                                                  prior_P0=twin_prior(config))
    out = RunResult(
        seed=config.seed, scenario=config.scenario.name, delay_s=net.mean_delay_s, loss=net.loss_rate,
        network=net.label(), samples=samples,
        samples_expected=samples if samples_expected is None else samples_expected, complete=complete,
        acceleration_gain=model.acceleration_gain, true_acceleration_gain=config.plant.acceleration_gain,
        bound={} if bound is None else bound.as_dict() | (
            {} if net.model == "bernoulli" else {"link_approximation": LINK_APPROXIMATION}),
        plant={"saturation_fraction": saturation_fraction, **beam}, packets_lost=packets_lost, architectures=metrics,
    )
    if measured:
        out.reference = "measured"
    elif metrics:  # the headline: the best twin against the loss-aware bound (c), including the start-up transient
        name, best = best_twin(metrics)
        out.bound_ratio = BoundRatio(best=name, mean_abs=best, ratio=bound.ratio(best), ratio_sd=bound.ratio_sd)
        if (head := headline([out])) is not None:  # the steady figures of the run alone
            out.headline = head
    return out


#: How the bound sees a netem link: a fixed delay; loss independent at its stationary rate, or (where it is not
#: independent) the link's own loss process in (c)'s Monte Carlo (``link_mc_*``).
LINK_APPROXIMATION = ("the profile's base delay without jitter; loss independent at its stationary rate, or the "
                      "link's own loss process where it is not independent")


def twin_prior(cfg: RunConfig) -> np.ndarray:
    """The Kalman twin's initial error covariance in [r, r'] (m^2, (m/s)^2) for the bound's start-up transient:
    honest, the first measurement's variance and a diffuse velocity; oracle, the old tight prior; with a drawn initial
    state, honest, the distribution's (position and velocity variances), oracle, the drawn position's."""
    oracle, ini = cfg.twin.knowledge == "oracle", cfg.scenario.initial_state
    drawn = ini.distribution != "fixed" and not oracle  # the twin knows the distribution: the prior at sample 0
    return np.diag([ini.r_sd ** 2 if drawn else cfg.noise.measurement_var, prior_velocity_var(oracle, ini)])


def run_experiment(cfg: RunConfig, model: IdentifiedModel, archs: tuple[str, ...] = PAPER_ARCHS,
                   trace: PlantTrace | None = None) -> ExperimentResult:
    """Run the scenario once on the plant and score every architecture on the same samples and link."""
    trace = trace if trace is not None else simulate(LocalLoop.of_run(cfg), cfg.n_samples)
    runs = {resolve(a): run_twin(cfg, model, trace, a) for a in archs}
    metrics = {a: score(trace.t, trace.r, trace.y, run.y_twin, first_fault_s(cfg), run.alarm, run.fault)
               for a, run in runs.items()}
    return ExperimentResult(cfg, model, trace, runs, metrics)


def run(cfg: RunConfig | None = None, archs: tuple[str, ...] | None = None,
        model: IdentifiedModel | None = None) -> ExperimentResult:
    """The experiment of ``cfg`` (default: the paper's) for ``archs`` (default: every architecture), with the
    model identified for ``cfg`` (from the model cache) unless one is given."""
    from twinsync.studies.model_cache import cached_model
    from twinsync.twins import ARCHITECTURES

    cfg = cfg or RunConfig()
    if model is None:
        model, _, _ = cached_model(cfg)
    return run_experiment(cfg, model, tuple(ARCHITECTURES) if archs is None else archs)


def mean_over_seeds(results: list[RunResult] | list[dict]) -> dict[str, MeanTwinMetrics]:
    """Per architecture, the mean of each metric over seeds; a settling time is the mean over the seeds that
    settled (None if none did), beside ``settled_runs*``, how many did (likewise re-sync, alarm latency and loss
    of sync, :data:`twinsync.scoring.result.COUNTED`); false alarms per hour are pooled (all false alarms over all
    hours in sync)."""
    out: dict[str, MeanTwinMetrics] = {}
    for arch in results[0]["architectures"]:
        rows = [r["architectures"][arch] for r in results]
        agg = {}
        for key in rows[0].keys():
            vals = [getattr(row, key) for row in rows]
            present = [v for v in vals if v is not None]
            agg[key] = float(np.mean(present)) if present else None  # settling: the mean over the runs that settled
            if key in COUNTED:
                agg[COUNTED[key]] = len(present)
        for rate, count, hours_key in (("false_alarms_per_hour", "false_alarms", "in_sync_hours"),
                                       ("false_detections_per_hour", "false_detections", "fault_free_hours")):
            if rate in agg:
                hours = sum(row[hours_key] for row in rows)
                agg[rate] = sum(row[count] for row in rows) / hours if hours > 0 else None
        out[arch] = MeanTwinMetrics(**agg)
    return out


def mean_bound(results: list[RunResult]) -> dict:
    """The bound over seeds: each number the mean over the seeds that have one (None if none has), each text (how
    the bound sees a netem link) as the first seed's."""
    out = {}
    for key, first in results[0].bound.items():
        if isinstance(first, str):
            out[key] = first
            continue
        present = [r.bound[key] for r in results if r.bound[key] is not None]
        out[key] = sum(present) / len(present) if present else None
    return out


def seeds_result(results: list[RunResult]) -> SeedsResult:
    """The runs of several seeds and their means; ``bound_ratio``: the mean ratio, and the architecture best in most
    seeds; ``headline``: the best fixed architecture's steady ratio with its interval
    (:func:`twinsync.scoring.headline.headline`)."""
    n = len(results)
    best = [r.bound_ratio.best for r in results]
    ratio = BoundRatio(best=max(best, key=best.count),  # (ties: the first seed's, in seed order)
                       mean_abs=sum(r.bound_ratio.mean_abs for r in results) / n,
                       ratio=sum(r.bound_ratio.ratio for r in results) / n)
    mean = MeanOfSeeds(architectures=mean_over_seeds(results),
                       acceleration_gain=sum(r.acceleration_gain for r in results) / n,
                       true_acceleration_gain=results[0].true_acceleration_gain, bound=mean_bound(results),
                       bound_ratio=ratio)
    out = SeedsResult(seeds=[r.seed for r in results], mean=mean, runs=results)
    if (head := headline(results)) is not None:
        out.headline = head
    return out


__all__ = ["ExperimentResult", "LINK_APPROXIMATION", "TwinRun", "mean_bound", "mean_over_seeds",
           "result_json", "run", "run_experiment", "run_twin", "seeds_result", "twin_prior"]
