"""A run log in segments: an evaluator restarted during a run never overwrites the log it was given. If
``runs/x.mcap`` exists it writes ``runs/x.seg1.mcap`` (then ``x.seg2.mcap``...): each segment a complete MCAP
file of its own with the run's metadata, holding what that evaluator saw.

:func:`load_stitched` reads a log with its segments and merges them, a thin layer over
:func:`twinsync.logs.run_log.load_run` (one per segment): the per-sample messages are de-duplicated by (topic, k),
the first segment holding a sample wins; the result says how many segments there were and which spans of the
run none of them holds (the gaps, while no evaluator ran). Segments of another run (their ``run_id`` records
differ) are never stitched: LogError.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from twinsync.logs.mcap_log import LogError, recover
from twinsync.logs.run_log import RunData, load_run, log_run_id
from twinsync.logs.segment_paths import segments_of
from twinsync.nodes.outage import KWindows
from twinsync.scoring.recovery import recovery


def _by_k(run: RunData, topic: str) -> dict[int, dict]:
    if topic not in run.log.topics:
        return {}
    return {o["k"]: o for _, _, o in run.log.messages(topic) if isinstance(o, dict) and type(o.get("k")) is int}


@dataclass
class Segment:
    """One segment: its run, and what stitching needs of its messages (read while its log is at hand)."""

    run: RunData
    links: dict[int, bool]  # k -> lost, from /link
    uplinks: set[int]  # k of /plant/uplink
    truth: set[int]  # k of /plant/truth
    twin: set[int]  # k of /twin

    @classmethod
    def of(cls, run: RunData) -> Segment:
        return cls(run, {k: bool(o.get("lost")) for k, o in _by_k(run, "/link").items()},
                   set(_by_k(run, "/plant/uplink")), set(_by_k(run, "/plant/truth")), set(_by_k(run, "/twin")))


def stitch(segments: list[Segment]) -> tuple[RunData, dict]:
    """One run from its segments' (in order): the aligned arrays over the union of their samples (the first
    segment's value of a sample wins), link losses counted once per k, uplink samples that no proxy drew a fate
    for counted as lost; and the stitching figures: ``{"count", "paths", "gaps": [{"first_k", "last_k",
    "samples", "from_s", "to_s", "seconds"}], "recovery": {"twin_gaps", "outages"}}`` (twinsync.scoring.recovery: the
    twin's gaps and the proxy's outages, each with the twin's re-sync time after it)."""
    runs = [seg.run for seg in segments]
    first = runs[0]
    Ts = first.meta.config.plant.Ts
    cols: dict[int, tuple] = {}
    for run in runs:
        for i, k in enumerate(run.k.tolist()):
            cols.setdefault(k, (run.t[i], run.r[i], run.y[i], run.u[i], run.off_beam[i], run.y_twin[i],
                                run.alarm[i]))
    ks = np.array(sorted(cols), dtype=int)
    rows = [cols[k] for k in ks.tolist()]

    def col(j: int, dtype=float) -> np.ndarray:
        return np.array([row[j] for row in rows], dtype=dtype)

    links: dict[int, bool] = {}
    uplinks: set[int] = set()
    truth: set[int] = set()
    twin: set[int] = set()
    for seg in segments:
        twin |= seg.twin
        for k, lost_k in seg.links.items():
            links.setdefault(k, lost_k)
        uplinks |= seg.uplinks
        truth |= seg.truth
    unfated = KWindows()
    for k in sorted(uplinks - links.keys()):
        unfated.add(k)
    lost = sum(links.values()) + len(unfated)
    expected = next((r.expected for r in runs if r.expected is not None), None)
    missing = KWindows()  # samples of the run no segment holds (no evaluator was running)
    top = expected if expected is not None else (max(truth) + 1 if truth else 0)
    for k in range(top):
        if k not in truth:
            missing.add(k)
    changes = sorted({c for r in runs for c in r.net_changes})
    run = replace(first, k=ks, t=col(0), r=col(1), y=col(2), u=col(3), off_beam=col(4, bool), y_twin=col(5),
                  alarm=col(6, bool), net_changes=changes, packets_lost=lost, expected=expected,
                  ended=any(r.ended for r in runs), missing=sum(r.missing for r in runs))
    no_twin = KWindows()  # the twin was down: truth logged, no twin output
    for k in sorted(truth - twin):
        no_twin.add(k)
    info = {"count": len(runs), "paths": [r.path for r in runs], "gaps": missing.summary(Ts),
            "recovery": recovery(ks, run.t, run.r, run.y_twin, Ts, unfated.summary(Ts),
                                 [w for w in no_twin.windows() if w[0] not in missing],
                                 [a for a, _ in missing.windows()])}
    return run, info


def load_stitched(path: str | Path) -> tuple[RunData, dict | None]:
    """The run of ``path`` with its segments stitched (:func:`stitch`) and the stitching figures, or (no
    segments) the log alone and None."""
    paths = segments_of(path)
    if len(paths) == 1:
        return load_run(paths[0]), None
    ids = {p: log_run_id(p) for p in paths}
    for p in paths[1:]:
        if None not in (ids[paths[0]], ids[p]) and ids[p] != ids[paths[0]]:
            raise LogError(f"{p} is a log of run {ids[p]}, not of {paths[0]}'s run {ids[paths[0]]}: segments of "
                           "another run are never stitched (move it away)")
    runs, skipped, recovered = [], [], []
    for p in paths:
        try:
            try:
                runs.append(Segment.of(load_run(p)))
            except LogError as exc:
                if "cut short" not in str(exc):
                    raise
                runs.append(_load_recovered(p))  # the evaluator was killed: its complete chunks count
                recovered.append(str(p))
        except LogError as exc:  # e.g. a segment that holds no scored sample
            if p == paths[0] or not any(why in str(exc) for why in ("no sample has both", "missing topics")):
                raise
            skipped.append(str(p))
    run, info = stitch(runs)
    info["count"] = len(paths)
    if recovered:
        info["recovered"] = recovered  # cut short (a killed evaluator): read as `twinsync recover` would
    if skipped:
        info["skipped"] = skipped
    return run, info


def _load_recovered(path: Path) -> Segment:
    """A segment cut short, read from its complete chunks (:func:`twinsync.logs.mcap_log.recover` into a temporary
    file); its path stays the segment's."""
    import tempfile

    with tempfile.TemporaryDirectory(prefix="twinsync-segment-") as tmp:
        fixed = Path(tmp) / path.name
        recover(path, fixed)
        seg = Segment.of(load_run(fixed))
    seg.run = replace(seg.run, path=str(path))
    return seg


__all__ = ["Segment", "load_stitched", "stitch"]
