"""Many in-process experiments at once: :func:`run_experiments` is :func:`twinsync.studies.experiment.run_experiment`
over a list of (configuration, model) points, every architecture of each, bit-identical to running each alone.

A run is one (point, architecture). The plant traces are simulated once per distinct local loop and seed
(:mod:`twinsync.plant.batch`); each point's uplink is drawn by the scalar link on its own generator
(:mod:`twinsync.link.schedule`); the runs whose schedule is in order and that the batch twins cover (the
``batch_twin`` path of :func:`twinsync.fastpath.fast_paths`) are grouped (same architecture, length, sample time,
twin settings, setpoints and controller) and run as one numpy computation per group of up to :data:`CHUNK` runs (a
group of fewer than :data:`MIN_GROUP` runs the scalar core: faster for so few); every other run goes through the
scalar :func:`~twinsync.studies.experiment.run_twin`. Metrics per run with
:func:`twinsync.scoring.metrics.score`, as the scalar experiment scores.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from twinsync.config import RunConfig
from twinsync.fastpath import fast_paths
from twinsync.link.schedule import Schedule, schedule
from twinsync.monitor.batch import monitor_batch
from twinsync.monitor.fault import FaultDetector, fault_batch
from twinsync.monitor.health import SyncMonitor
from twinsync.plant.batch import plant_key, simulate_batch
from twinsync.plant.faults import first_fault_s
from twinsync.plant.loop import PlantTrace
from twinsync.scoring.metrics import score
from twinsync.studies.experiment import ExperimentResult, TwinRun, run_twin
from twinsync.sysid.model import IdentifiedModel
from twinsync.twins import PAPER_ARCHS, TwinContext, make_twin, resolve
from twinsync.twins.batch import batch_outputs
from twinsync.twins.gate import MAX_ABS

CHUNK = 256  # runs per numpy computation: (CHUNK, n) arrays of a 50 s run are ~10 MB each
#: Fewer runs of an architecture than this run the scalar core: a numpy tick costs about as much for 1 run as for
#: 50 (the batch of one 50 s run takes seconds, the scalar run ~0.4 s)
MIN_GROUP = 8


@dataclass
class BatchStats:
    """How the runs of a :func:`run_experiments` call were executed."""

    vectorised: int = 0  # runs in a batch computation
    scalar: int = 0  # runs through the scalar core (not in order, or an architecture the batch does not cover)


def _fits(models: Sequence[IdentifiedModel]) -> dict[int, object]:
    """noise_from_model per distinct model (by identity): the fit, or the ValueError it raises."""
    from twinsync.twins.noise_model import noise_from_model

    out: dict[int, object] = {}
    for m in models:
        if id(m) not in out:
            try:
                out[id(m)] = noise_from_model(m)
            except ValueError as exc:
                out[id(m)] = exc
    return out


def _context(cfg: RunConfig, model: IdentifiedModel, fit) -> TwinContext:
    """The run's twin context, whose noise fits are the model's ``fit`` already computed (or the ValueError it
    raised), so that a twin and its monitor that need one do not fit it again."""
    def noise_fits(_: IdentifiedModel):
        if isinstance(fit, Exception):
            raise fit
        return fit

    return replace(TwinContext.of_run(cfg, model), noise_fits=noise_fits)


def _in_range(trace: PlantTrace) -> bool:
    """Every sample passes the twins' value checks (finite, |y|, |u| <= MAX_ABS), as a plant's always do."""
    return bool(np.all(np.isfinite(trace.y)) and np.all(np.isfinite(trace.u)) and np.all(np.abs(trace.y) <= MAX_ABS)
                and np.all(np.abs(trace.u) <= MAX_ABS))


def run_experiments(cfgs: Sequence[RunConfig], models: Sequence[IdentifiedModel],
                    archs: tuple[str, ...] = PAPER_ARCHS, stats: BatchStats | None = None,
                    min_group: int = MIN_GROUP, min_plants: int | None = None) -> list[ExperimentResult]:
    """``[run_experiment(cfg, model, archs) for cfg, model in zip(cfgs, models)]``, vectorised (module
    docstring); ``stats`` (if given) counts the runs vectorised and the scalar ones. A group of fewer than
    ``min_group`` runs (or plants: ``min_plants``, default :data:`twinsync.plant.batch.MIN_BATCH`) runs the scalar
    core, which is faster for so few (the same numbers)."""
    if len(cfgs) != len(models):
        raise ValueError("one model per configuration")
    stats = stats if stats is not None else BatchStats()
    cfgs, models = list(cfgs), list(models)
    # the plant: once per distinct local loop and seed
    loop_of = [f"{plant_key(c)}/{c.seed}" for c in cfgs]
    first_of: dict[str, int] = {}
    for i, key in enumerate(loop_of):
        first_of.setdefault(key, i)
    uniq = sorted(set(first_of.values()))
    traces_u = dict(zip(uniq, simulate_batch([cfgs[i] for i in uniq], min_plants), strict=True))
    traces = [traces_u[first_of[key]] for key in loop_of]
    scheds = [schedule(c, tr.t) for c, tr in zip(cfgs, traces, strict=True)]
    fits = _fits(models)
    names = [resolve(a) for a in archs]
    runs: list[dict[str, TwinRun]] = [{} for _ in cfgs]
    faults: dict[int, np.ndarray] = {}  # per run, its fault flags: one detector for every architecture (_run_group)
    for arch in names:
        groups: dict[tuple, list[int]] = {}
        for i, (cfg, model, sch, tr) in enumerate(zip(cfgs, models, scheds, traces, strict=True)):
            if fast_paths(cfg, arch).batch_twin is None and sch.in_order and _in_range(tr):
                key = (len(tr.t), model.Ts, cfg.twin, cfg.scenario.steps, cfg.scenario.ramps, cfg.controller,
                       cfg.plant)
                groups.setdefault(key, []).append(i)
            else:
                runs[i][arch] = run_twin(cfg, model, tr, arch)
                stats.scalar += 1
        for idx in groups.values():
            if len(idx) < min_group:
                for i in idx:
                    runs[i][arch] = run_twin(cfgs[i], models[i], traces[i], arch)
                stats.scalar += len(idx)
                continue
            for lo in range(0, len(idx), CHUNK):
                part = idx[lo: lo + CHUNK]
                for i, run in zip(part, _run_group(arch, part, cfgs, models, traces, scheds, fits, faults),
                                  strict=True):
                    runs[i][arch] = run
                stats.vectorised += len(part)
    out = []
    for cfg, model, tr, per in zip(cfgs, models, traces, runs, strict=True):
        ordered = {a: per[a] for a in names}
        metrics = {a: score(tr.t, tr.r, tr.y, run.y_twin, first_fault_s(cfg), run.alarm, run.fault)
                   for a, run in ordered.items()}
        out.append(ExperimentResult(cfg, model, tr, ordered, metrics))
    return out


def _run_group(arch: str, part: list[int], cfgs: list[RunConfig], models: list[IdentifiedModel],
               traces: list[PlantTrace], scheds: list[Schedule], fits: dict[int, object],
               faults: dict[int, np.ndarray]) -> list[TwinRun]:
    """The runs ``part`` (indices into the lists) of one architecture at once. Their fault flags come from
    ``faults`` when another architecture's group computed them (the detector is the same for every twin of a run:
    the identified model's filter on the same packets, :mod:`twinsync.monitor.fault`), else are computed and kept
    there -- once a run instead of once an architecture (bench/bench_montecarlo.py: the vectorised runs/s)."""
    n = len(traces[part[0]].t)
    ctxs = [_context(cfgs[i], models[i], fits[id(models[i])]) for i in part]
    y = np.stack([traces[i].y for i in part])
    u = np.stack([traces[i].u for i in part])
    arrival = np.stack([scheds[i].arrival(n) for i in part])
    y_twin = batch_outputs([make_twin(arch, ctx) for ctx in ctxs], y, u, arrival)
    mon = monitor_batch([SyncMonitor.of_context(ctx) for ctx in ctxs], y, y_twin, arrival)
    if not all(i in faults for i in part):
        flags = fault_batch([FaultDetector.of_context(ctx, cfgs[i].twin.fault_threshold) for ctx, i
                             in zip(ctxs, part, strict=True)], y, u, arrival)
        faults.update(zip(part, flags, strict=True))
    return [TwinRun(arch, y_twin[j].copy(), scheds[i].lost.copy(), mon.health[j].copy(), mon.sync_est[j].copy(),
                    mon.alarm[j].copy(), faults[i].copy()) for j, i in enumerate(part)]


__all__ = ["BatchStats", "CHUNK", "MIN_GROUP", "run_experiments"]
