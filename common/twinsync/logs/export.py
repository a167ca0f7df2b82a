"""Write an in-process run as a run log in the layout of :mod:`twinsync.logs.run_log` (what the live evaluator writes).

:func:`export_experiment` turns one architecture of an :class:`~twinsync.studies.experiment.ExperimentResult` into a
complete log (plant uplink and truth, link fates, lockstep cloud frames, twin output, errors, control start and
end, ``run``/``model``/``versions``/``summary`` metadata); :func:`export_trace` writes just a plant trace
(``/plant/uplink`` and ``/plant/truth``), e.g. the identification experiment, for ``twinsync identify --from``.

Timestamps are Unix ns on the sample grid, ``t0_ns + k * Ts``, with a few microseconds between the stages of one
tick (plant -> link -> cloud -> twin -> evaluator) so that log-time order is the lockstep order. The link is
re-run from the experiment's seed (the same proxy node as the run's), which reproduces the packet fates the twin
saw; a mismatch with the recorded losses raises ``ValueError``. Chunks are closed every ``chunk_period_s`` of
*sample* time (not wall time), so the files are multi-chunk like live logs and their layout does not depend on
the machine.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from twinsync.config import RunConfig
from twinsync.limits import Limits
from twinsync.link.impairment import Packet
from twinsync.link.netem import uplink_link
from twinsync.logs.log_time import STAGE_OFFSET_NS
from twinsync.logs.mcap_log import RunLogWriter
from twinsync.logs.run_log import TOPICS, RunMeta, open_run_log, schema_for, versions
from twinsync.nodes import LockstepClock, ProxyNode, link_event
from twinsync.plant.loop import PlantTrace
from twinsync.scoring.metrics import SYNC_BAND
from twinsync.studies.experiment import ExperimentResult
from twinsync.sysid.model import IdentifiedModel
from twinsync.twins import resolve
from twinsync.wire.messages import (
    AlarmEvent,
    CloudFrame,
    Control,
    Delivered,
    ErrorSample,
    FaultEvent,
    LinkEvent,
    Message,
    TruthSample,
    TwinSample,
    UplinkSample,
    to_obj,
)

CLOCKS = ("in-process", "lockstep")

# offsets within one tick, ns: the plant sends at the tick, the proxy logs the fate, delivers, the twin answers
_LINK_NS = STAGE_OFFSET_NS[LinkEvent]
_CLOUD_NS = STAGE_OFFSET_NS[CloudFrame]
_TWIN_NS = STAGE_OFFSET_NS[TwinSample]
_EVAL_NS = STAGE_OFFSET_NS[ErrorSample]
_ALARM_NS = STAGE_OFFSET_NS[AlarmEvent]
_FAULT_NS = STAGE_OFFSET_NS[FaultEvent]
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

    def error(self, plant: str, k: int, t: float, r: float, y: float, y_twin: float) -> None:
        self.put(ErrorSample(plant, k, t, r - y_twin, y - y_twin, SYNC_BAND * abs(r)), self.tick_ns(k) + _EVAL_NS)

    def end_of_tick(self, k: int) -> None:
        if (k + 1) % self.ticks_per_chunk == 0:
            self.w.flush()


def _or_none(x: float) -> float | None:
    """A float of a per-tick array, None where it is NaN (not known at that tick)."""
    return None if x != x else float(x)


def _meta(config: RunConfig, arch: str, clock: str, overrides: dict) -> RunMeta:
    """The run record; ``overrides``: ``source``, or a configuration key given by its last part (``plant_id``,
    ``namespace``, ``seed``)."""
    extra = {"source": overrides.pop("source", "")}
    known = {"plant_id", "namespace", "seed"}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise ValueError(f"unknown run metadata field(s) {', '.join(unknown)} (known: source, "
                         f"{', '.join(sorted(known))})")
    return RunMeta(config=config.with_overrides(overrides) if overrides else config, arch=arch, clock=clock, **extra)


def _check_clock(clock: str) -> None:
    if clock not in CLOCKS:
        raise ValueError(f"clock must be one of {', '.join(CLOCKS)} for an in-process run (got {clock!r})")


def _start(meta: RunMeta, log: _Log, n: int) -> Control:
    """The run's start message, with the body the plant service sends."""
    c = meta.config
    return Control(c.plant_id, "start", {"t0_ns": log.t0_ns, "n": n, "Ts": c.plant.Ts, "clock": meta.clock,
                                         "seed": c.seed, "scenario": c.scenario.name})


def _plant_messages(log: _Log, plant: str, trace: PlantTrace, k: int) -> None:
    ns = log.tick_ns(k)
    t, u, y, r = float(trace.t[k]), float(trace.u[k]), float(trace.y[k]), float(trace.r[k])
    log.put(UplinkSample(plant, k, t, u, y, ns), ns)
    log.put(TruthSample(plant, k, t, r, float(trace.rdot[k]), u, y, float(trace.setpoint[k]),
                        bool(trace.off_beam[k])), ns)


def export_experiment(result: ExperimentResult, arch: str, path: str | Path, *, clock: str = "in-process",
                      t0_ns: int | None = None, chunk_period_s: float = 1.0, **meta_overrides) -> Path:
    """Write architecture ``arch`` of an in-process experiment as a complete run log at ``path``.

    ``clock`` is stored in the ``run`` metadata ("in-process" or "lockstep"); ``meta_overrides`` replace other
    :class:`~twinsync.logs.run_log.RunMeta` fields (e.g. ``plant="p1"``, ``source="..."``). Returns the path.
    """
    _check_clock(clock)
    cfg, trace = result.config, result.trace
    name = resolve(arch)
    if name not in result.runs:
        raise ValueError(f"architecture {name!r} is not in this result (has: {', '.join(result.runs)})")
    run = result.runs[name]
    meta = _meta(cfg, name, clock, meta_overrides)
    plant = meta.config.plant_id
    n = len(trace.t)
    summary = result.to_json((name,))
    path = Path(path)
    proxy = ProxyNode(uplink_link(cfg), LockstepClock(cfg.plant.Ts), cfg.twin.window, Limits.of(cfg))
    latest: int | None = None
    alarm_up = fault_up = False
    with open_run_log(path, meta, result.model, versions(), chunk_period_s=_NO_AUTO_CHUNK_S) as w:
        log = _Log(w, cfg.plant.Ts, t0_ns, chunk_period_s)
        start = log.tick_ns(0)
        log.put(_start(meta, log, n), start - 1_000_000)
        for k in range(n):
            ns = log.tick_ns(k)
            t, u, y, r = float(trace.t[k]), float(trace.u[k]), float(trace.y[k]), float(trace.r[k])
            _plant_messages(log, plant, trace, k)
            sent = proxy.on_uplink(Packet(k, t, u, y), k)
            fate, arrival = sent.fate, sent.due
            if fate.lost != bool(run.lost[k]):
                raise ValueError(f"re-running the link gave a different fate for packet {k} than the recorded run "
                                 "(was the result made with another link seed or impairment?)")
            arrival_ns = None if arrival is None else log.tick_ns(arrival)
            log.put(link_event(plant, k, t, sent, ns, arrival_ns), ns + _LINK_NS)
            delivered = proxy.release(k)
            packets = tuple(Delivered(p.k, p.t, p.u, p.y, log.tick_ns(p.k), ns, p.crc) for p in delivered)
            log.put(CloudFrame(plant, k, packets), ns + _CLOUD_NS)
            for p in delivered:
                latest = p.k if latest is None else max(latest, p.k)
            y_twin = float(run.y_twin[k])
            health, est, alarm = _or_none(run.health[k]), _or_none(run.sync_est[k]), bool(run.alarm[k])
            fault = bool(run.fault[k])
            log.put(TwinSample(plant, name, k, t, y_twin, latest, ns + _TWIN_NS, health, est, alarm, fault=fault),
                    ns + _TWIN_NS)
            log.error(plant, k, t, r, y, y_twin)
            if alarm != alarm_up:  # as the evaluator logs it
                alarm_up = alarm
                log.put(AlarmEvent(plant, name, k, t, alarm, health, est), ns + _ALARM_NS)
            if fault != fault_up:
                fault_up = fault
                log.put(FaultEvent(plant, name, k, t, fault), ns + _FAULT_NS)
            log.end_of_tick(k)
        end = log.tick_ns(n) + _EVAL_NS
        log.put(Control(plant, "end", {"n": n, **trace.beam}), end)
        w.add_metadata("summary", {"json": json.dumps(summary, allow_nan=False)})
    return path


def export_trace(trace: PlantTrace, path: str | Path, *, model: IdentifiedModel | None = None,
                 config: RunConfig | None = None, clock: str = "in-process", t0_ns: int | None = None,
                 chunk_period_s: float = 1.0, **meta_overrides) -> Path:
    """Write just a plant trace (``/plant/uplink`` and ``/plant/truth``, control start and end) as a run log.

    Enough for ``twinsync identify --from``; without ``/twin`` it is not a scorable run. ``model`` (optional)
    goes in the ``model`` metadata record. Returns the path.
    """
    _check_clock(clock)
    meta = _meta(config or RunConfig(), "", clock, meta_overrides)
    pc, plant = meta.config.plant, meta.config.plant_id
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
            _plant_messages(log, plant, trace, k)
            log.end_of_tick(k)
        log.put(Control(plant, "end", {"n": n, **trace.beam}), log.tick_ns(n))
    return path


__all__ = ["CLOCKS", "export_experiment", "export_trace"]
