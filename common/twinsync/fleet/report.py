"""A fleet run's result (per-plant and fleet-wide metrics), from the evaluator's tally while it runs or from the
fleet's MCAP log afterwards (``twinsync report`` on a fleet log): the log is streamed chunk by chunk through the same
core, :class:`twinsync.nodes.fleet_tally.FleetTally` (the columns go to files; memory: a chunk and a few ticks), so
the numbers are the evaluator's. Also the result's table.
"""

from __future__ import annotations

import json
import tomllib

import msgspec

from twinsync.config import ConfigError
from twinsync.fleet.spec import Fleet, fleet_from_dict
from twinsync.logs.mcap_log import LogError, LogScan
from twinsync.logs.run_log import TOPICS as RUN_TOPICS
from twinsync.logs.run_log import RunMeta
from twinsync.nodes.fleet_tally import FleetTally
from twinsync.nodes.rejections import from_log, refused_phrase
from twinsync.scoring.result import FleetResult, FleetSummary
from twinsync.sysid.model import IdentifiedModel
from twinsync.wire.fleet import TOPICS, FleetError, FleetTwinPart, decode
from twinsync.wire.messages import Control, Rejection, WireError

CONTROL_TOPIC = RUN_TOPICS[Control]
REJECTED = RUN_TOPICS[Rejection]
_CONTROL = msgspec.json.Decoder(Control)


def result_of(tally: FleetTally, fleet: Fleet, model: IdentifiedModel | None, clock: str, complete: bool,
              rejected: dict, log: str, score: bool = True) -> FleetResult:
    """The fleet result object (``twinsync up --fleet --json``, the log's ``summary``) of a tally taken in whole;
    ``rejected``: every service's refusals (:func:`twinsync.nodes.rejections.summarize`), ``bad_messages`` their
    total; ``score=False``: without metrics (nothing to score: no tick with both truth and twin output)."""
    per, metrics = tally.scores(fleet.configs(), model) if score else ({}, {})
    summary = FleetSummary(plants=fleet.n, arch=tally.arch, clock=clock, complete=complete, samples=tally.samples(),
                           packets_lost=int(tally.lost.sum()), metrics=metrics, bad_messages=rejected["total"])
    result = FleetResult(fleet=summary, plants=per, log=log, rejected=rejected)
    if (lateness := tally.lateness_summary()) is not None:
        result.lateness = lateness
    return result


def is_fleet_log(scan: LogScan) -> bool:
    return "fleet" in scan.metadata


def fleet_log_result(path: str) -> FleetResult:
    """The result of a fleet's MCAP log (as its evaluator computed it; the refusals from ``/rejected``);
    LogError (one line) for a file that is not a readable fleet log."""
    scan = LogScan(path)
    md = scan.metadata
    if not is_fleet_log(scan):
        raise LogError(f"{path} is not a fleet run log (no fleet metadata)")
    try:
        meta = RunMeta.from_record(md.get("run", {}))
        fleet = fleet_from_dict(meta.config, tomllib.loads(md["fleet"]["toml"]), source=f"the fleet of {path}")
        model = IdentifiedModel.from_dict(json.loads(md["model"]["json"])) if "model" in md else None
    except (KeyError, ValueError, ConfigError, tomllib.TOMLDecodeError) as exc:
        raise LogError(f"{path}: bad fleet metadata ({type(exc).__name__}: {exc})") from None
    cfg = meta.config
    tally = FleetTally(fleet.n, cfg.plant.Ts, cfg.clock)
    if fleet.buckets is not None:  # sharded: a lockstep cloud frame per bucket with plants and tick
        from twinsync.fleet.shard import bucket_plants

        tally.cloud_frames = sum(1 for p in bucket_plants(fleet.ids, fleet.buckets) if p)
    stages = {t: c for c, t in TOPICS.items() if c not in (FleetError, FleetTwinPart)}  # (the parts: in the rows)
    try:
        rejections: list = []  # the /rejected messages, each a JSON object
        for chunk in scan.chunks([CONTROL_TOPIC, REJECTED, *stages], times=True):
            rejections += [json.loads(payload) for _, _, payload in chunk.get(REJECTED, ())]
            for _, _, payload in chunk.get(CONTROL_TOPIC, ()):
                msg = _CONTROL.decode(payload)
                if msg.kind == "start" and tally.n is None:
                    tally.start(msg.body, 0.0)
                elif msg.kind == "end":
                    tally.end(0.0)
            if tally.n is None:
                continue
            for topic, cls in stages.items():
                for _, arrival_ns, payload in chunk.get(topic, ()):
                    msg = decode(payload, cls, fleet.n)
                    if tally.check(msg) is None:  # (the evaluator logged only what it took)
                        tally.record(msg, 0.0, arrival_ns)
        if tally.n is None:
            raise LogError(f"{path}: no fleet start message in the log")
        result = result_of(tally, fleet, model, cfg.clock, tally.complete(), from_log(rejections), path)
        logged = json.loads(md["summary"]["json"]) if md.get("summary", {}).get("json") else {}
        if "shard" in logged:  # who served which ticks: the evaluator's record (the log keeps the parts too)
            result["shard"] = logged["shard"]
            for pid, rec in logged.get("plants", {}).items():
                served = {key: rec[key] for key in ("bucket", "served", "twin_gaps") if key in rec}
                result["plants"].setdefault(pid, {}).update(served)
        return result
    except (msgspec.DecodeError, WireError, KeyError, TypeError, ValueError) as exc:
        raise LogError(f"{path} is not a valid fleet run log (bad message: {type(exc).__name__}: "
                       f"{str(exc)[:200]})") from None
    finally:
        tally.close()


def format_fleet(result: dict, per_plant: bool = False) -> str:
    """The fleet result's table: the fleet-wide metrics, the five worst plants, the lateness per process; with
    ``per_plant`` a row per plant too."""
    f = result["fleet"]
    lines = [f"fleet of {f['plants']} plants, {f['arch']} twins, clock {f['clock']}: {f['samples']['truth']} samples "
             f"of {f['samples']['expected']}, {f['packets_lost']} packets lost"]
    for name in ("mean_abs_error_true", "rms_error_true", "settling_time_s", "alarms_raised"):
        s = f["metrics"].get(name)
        if s:
            q = _QUANTITY[name]
            lines.append(f"  {name:<24} mean {q(s['mean'], True)}  min {q(s['min'])}  max {q(s['max'])} "
                         f"({s['plants']} plants)")
    scored = {pid: p for pid, p in result["plants"].items() if "architectures" in p}
    worst = sorted(scored.items(),
                   key=lambda kv: -(kv[1]["architectures"][f["arch"]]["mean_abs_error_true"] or 0))[:5]
    if worst:
        which = "worst first" if len(worst) == len(scored) else f"the {len(worst)} worst of {len(scored)}"
        lines.append(f"  plants by mean|e| ({which}): " + ", ".join(
            f"{pid} {_m(p['architectures'][f['arch']]['mean_abs_error_true'])} ({p['packets_lost']} lost)"
            for pid, p in worst))
    for name, s in (result.get("lateness") or {}).items():
        p99 = "" if s.get("p99_ms") is None else f" (p99 {s['p99_ms']:.2f} ms)"
        lines.append(f"  late ticks {name}: {s['late_ticks']} of {s['ticks']}{p99}")
    if (rej := result.get("rejected")) and rej["total"]:
        lines.append(f"  {refused_phrase(rej)}; /rejected in the log, by reason in --json)")
    if (sh := result.get("shard")) is not None:
        lines.append(f"  sharded in {sh['buckets']} buckets over twin processes {', '.join(sh['workers'])}: "
                     f"{sh['missing_bucket_ticks']} bucket ticks not served, {sh['duplicates']} duplicates")
        for b, rec in sh["per_bucket"].items():
            served = ", ".join(f"{w} {a}..{z}" for w, a, z in rec["served"])
            lines.append(f"    bucket {b} ({len(rec['plants'])} plants): {served}"
                         + (f"; gaps {rec['gaps']}" if rec["gaps"] else ""))
    if per_plant:
        rows = plant_rows(result)
        widths = [max(len(r[j]) for r in rows) for j in range(len(rows[0]))]
        for r in rows:
            cells = zip(r, widths, strict=True)
            lines.append("  " + "  ".join(c.rjust(w) if j else c.ljust(w) for j, (c, w) in enumerate(cells)))
    lines.append(f"log: {result['log']}")
    return "\n".join(lines)


def plant_rows(result: dict) -> list[tuple[str, ...]]:
    """A row per plant: id, seed, samples, packets lost, mean |e| and RMS e (m, vs the true position), alarms."""
    arch = result["fleet"]["arch"]
    rows = [("plant", "seed", "samples", "lost", "mean|e| m", "rms e m", "alarms")]
    for pid, p in result["plants"].items():
        if "architectures" not in p:
            continue  # not scored
        m = p["architectures"][arch]
        rows.append((pid, str(p["seed"]), str(p["samples"]), str(p["packets_lost"]),
                     _m(m.get("mean_abs_error_true"), unit=""), _m(m.get("rms_error_true"), unit=""),
                     _n(m.get("alarms_raised"))))
    return rows


def _m(v: float | None, mean: bool = False, unit: str = " m") -> str:
    """An error in m, as every table gives it (4 decimals)."""
    return "-" if v is None else f"{v:.4f}{unit}"


def _s(v: float | None, mean: bool = False) -> str:
    """A time in s (2 decimals)."""
    return "-" if v is None else f"{v:.2f} s"


def _n(v: float | None, mean: bool = False) -> str:
    """A count: a plant's whole, a mean over plants with 3 significant figures."""
    return "-" if v is None else f"{v:.3g}" if mean else f"{v:.0f}"


_QUANTITY = {"mean_abs_error_true": _m, "rms_error_true": _m, "settling_time_s": _s, "alarms_raised": _n}


__all__ = ["CONTROL_TOPIC", "fleet_log_result", "format_fleet", "is_fleet_log", "plant_rows", "result_of"]
