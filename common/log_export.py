"""Write an in-process run as a run log in the layout of :mod:`common.run_log` (what the live evaluator writes).

:func:`export_experiment` turns one architecture of an :class:`~common.experiment.ExperimentResult` into a
complete log (plant uplink and truth, link fates, lockstep cloud frames, twin output, errors, control start and
end, ``run``/``model``/``versions``/``summary`` metadata); :func:`export_trace` writes just a plant trace
(``/plant/uplink`` and ``/plant/truth``), e.g. the identification experiment, for ``twinsync identify --from``.

Timestamps are Unix ns on the sample grid, ``t0_ns + k * Ts``, with a few microseconds between the stages of one
tick (plant -> link -> cloud -> twin -> evaluator) so that log-time order is the lockstep order. The link is
re-run from the experiment's seed (``cfg.link()``), which reproduces the packet fates the twin saw; a mismatch
with the recorded losses raises ``ValueError``. Chunks are closed every ``chunk_period_s`` of *sample* time
(not wall time), so the files are multi-chunk like live logs and their layout does not depend on the machine.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

from common.experiment import ExperimentResult, versions
from common.impairment import Packet
from common.local_loop import PlantTrace
from common.mcap_log import RunLogWriter
from common.plant import PlantConfig
from common.run_log import ERROR_SCHEMA, ERROR_TOPIC, TOPICS, RunMeta, open_run_log, schema_for
from common.sysid import IdentifiedModel
from common.twins import resolve
from common.wire import (
    CloudFrame,
    Control,
    Delivered,
    LinkEvent,
    Message,
    TruthSample,
    TwinSample,
    UplinkSample,
    to_obj,
)

CLOCKS = ("in-process", "lockstep")
ERROR_SCHEMA_NAME = ERROR_SCHEMA["title"]

# offsets within one tick, ns: the plant sends at the tick, the proxy logs the fate, delivers, the twin answers
_LINK_NS = 50_000
_CLOUD_NS = 100_000
_TWIN_NS = 200_000
_EVAL_NS = 250_000
_NO_AUTO_CHUNK_S = 1e9  # chunks are closed on sample time here, never by the wall-clock timer


class _Log:
    """A run-log writer that knows the topic and schema of each wire message, closing chunks on sample time."""

    def __init__(self, writer: RunLogWriter, Ts: float, t0_ns: int | None, chunk_period_s: float):
        if not chunk_period_s > 0:
            raise ValueError(f"chunk_period_s must be > 0 (got {chunk_period_s})")
        self.w = writer
        self.ts_ns = round(Ts * 1e9)
        self.t0_ns = int(t0_ns) if t0_ns is not None else time.time_ns() // 1_000_000 * 1_000_000
        self.ticks_per_chunk = max(1, round(chunk_period_s / Ts))

    def tick_ns(self, k: int) -> int:
        return self.t0_ns + k * self.ts_ns

    def put(self, msg: Message, log_ns: int, pub_ns: int | None = None) -> None:
        name, schema = schema_for(type(msg))
        self.w.write(TOPICS[type(msg)], name, schema, to_obj(msg), log_ns, log_ns if pub_ns is None else pub_ns)

    def error(self, k: int, t: float, r: float, y: float, y_twin: float) -> None:
        obj = {"k": k, "t": t, "e_true": r - y_twin, "e_measured": y - y_twin, "band": 0.02 * abs(r)}
        ns = self.tick_ns(k) + _EVAL_NS
        self.w.write(ERROR_TOPIC, ERROR_SCHEMA_NAME, ERROR_SCHEMA, obj, ns, ns)

    def end_of_tick(self, k: int) -> None:
        if (k + 1) % self.ticks_per_chunk == 0:
            self.w.flush()


def _meta(base: RunMeta, overrides: dict) -> RunMeta:
    names = {f.name for f in dataclasses.fields(RunMeta)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ValueError(f"unknown run metadata field(s) {', '.join(unknown)} (known: {', '.join(sorted(names))})")
    return dataclasses.replace(base, **overrides)


def _check_clock(clock: str) -> None:
    if clock not in CLOCKS:
        raise ValueError(f"clock must be one of {', '.join(CLOCKS)} for an in-process run (got {clock!r})")


def _start(meta: RunMeta, log: _Log, n: int) -> Control:
    """The run's start message, with the body the plant service sends."""
    return Control(meta.plant, "start", {"t0_ns": log.t0_ns, "n": n, "Ts": meta.Ts, "clock": meta.clock,
                                         "seed": meta.seed, "scenario": meta.scenario})


def _plant_messages(log: _Log, meta: RunMeta, trace: PlantTrace, k: int, L: float) -> None:
    ns = log.tick_ns(k)
    t, u, y, r = float(trace.t[k]), float(trace.u[k]), float(trace.y[k]), float(trace.r[k])
    log.put(UplinkSample(meta.plant, k, t, u, y, ns), ns)
    log.put(TruthSample(meta.plant, k, t, r, float(trace.rdot[k]), u, y, float(trace.setpoint[k]),
                        not 0.0 <= r <= L), ns)


def export_experiment(result: ExperimentResult, arch: str, path: str | Path, *, clock: str = "in-process",
                      t0_ns: int | None = None, chunk_period_s: float = 1.0, **meta_overrides) -> Path:
    """Write architecture ``arch`` of an in-process experiment as a complete run log at ``path``.

    ``clock`` is stored in the ``run`` metadata ("in-process" or "lockstep"); ``meta_overrides`` replace other
    :class:`~common.run_log.RunMeta` fields (e.g. ``plant="p1"``, ``source="..."``). Returns the path.
    """
    _check_clock(clock)
    cfg, trace = result.config, result.trace
    name = resolve(arch)
    if name not in result.runs:
        raise ValueError(f"architecture {name!r} is not in this result (has: {', '.join(result.runs)})")
    run = result.runs[name]
    meta = _meta(RunMeta(
        seed=cfg.seed, clock=clock, arch=name, scenario=cfg.scenario.name, impairment=cfg.impairment,
        delay_s=cfg.delay_s, loss=cfg.loss, Ts=cfg.plant.Ts, process_var=cfg.plant.process_var,
        measurement_var=cfg.plant.measurement_var,
    ), meta_overrides)
    n = len(trace.t)
    summary = result.to_json()
    summary["architectures"] = {name: summary["architectures"][name]}
    L = cfg.plant.params.L
    path = Path(path)
    link = cfg.link()
    latest: int | None = None
    with open_run_log(path, meta, result.model, versions(), chunk_period_s=_NO_AUTO_CHUNK_S) as w:
        log = _Log(w, cfg.plant.Ts, t0_ns, chunk_period_s)
        start = log.tick_ns(0)
        log.put(_start(meta, log, n), start - 1_000_000)
        for k in range(n):
            ns = log.tick_ns(k)
            t, u, y, r = float(trace.t[k]), float(trace.u[k]), float(trace.y[k]), float(trace.r[k])
            _plant_messages(log, meta, trace, k, L)
            fate, arrival = link.send(Packet(k, t, u, y))
            if fate.lost != bool(run.lost[k]):
                raise ValueError(f"re-running the link gave a different fate for packet {k} than the recorded run "
                                 "(was the result made with another link seed or impairment?)")
            arrival_ns = None if arrival is None else log.tick_ns(arrival)
            log.put(LinkEvent(meta.plant, k, t, fate.lost, fate.delay_s, ns, arrival_ns), ns + _LINK_NS)
            delivered = link.deliver(k)
            packets = tuple(Delivered(p.k, p.t, p.u, p.y, log.tick_ns(p.k), ns) for p in delivered)
            log.put(CloudFrame(meta.plant, k, packets), ns + _CLOUD_NS)
            for p in delivered:
                latest = p.k if latest is None else max(latest, p.k)
            y_twin = float(run.y_twin[k])
            log.put(TwinSample(meta.plant, name, k, t, y_twin, latest, ns + _TWIN_NS), ns + _TWIN_NS)
            log.error(k, t, r, y, y_twin)
            log.end_of_tick(k)
        end = log.tick_ns(n) + _EVAL_NS
        log.put(Control(meta.plant, "end", {"n": n, **trace.beam}), end)
        w.add_metadata("summary", {"json": json.dumps(summary, allow_nan=False)})
    return path


def export_trace(trace: PlantTrace, path: str | Path, *, model: IdentifiedModel | None = None,
                 plant_config: PlantConfig | None = None, seed: int = 0, scenario: str = "identification",
                 clock: str = "in-process", t0_ns: int | None = None, chunk_period_s: float = 1.0,
                 **meta_overrides) -> Path:
    """Write just a plant trace (``/plant/uplink`` and ``/plant/truth``, control start and end) as a run log.

    Enough for ``twinsync identify --from``; without ``/twin`` it is not a scorable run. ``model`` (optional)
    goes in the ``model`` metadata record. Returns the path.
    """
    _check_clock(clock)
    pc = plant_config or PlantConfig()
    meta = _meta(RunMeta(seed=seed, clock=clock, arch="", scenario=scenario, Ts=pc.Ts, process_var=pc.process_var,
                         measurement_var=pc.measurement_var), meta_overrides)
    path = Path(path)
    n = len(trace.t)
    if model is not None:
        writer = open_run_log(path, meta, model, versions(), chunk_period_s=_NO_AUTO_CHUNK_S)
    else:
        path.parent.mkdir(parents=True, exist_ok=True)
        writer = RunLogWriter(str(path), chunk_period_s=_NO_AUTO_CHUNK_S,
                              metadata={"run": meta.to_record(), "versions": versions()})
    with writer as w:
        log = _Log(w, pc.Ts, t0_ns, chunk_period_s)
        log.put(_start(meta, log, n), log.tick_ns(0) - 1_000_000)
        for k in range(n):
            _plant_messages(log, meta, trace, k, pc.params.L)
            log.end_of_tick(k)
        log.put(Control(meta.plant, "end", {"n": n, **trace.beam}), log.tick_ns(n))
    return path


__all__ = ["CLOCKS", "export_experiment", "export_trace"]
