"""Sharding a fleet's twins over several twin processes (workers), without a coordinator.

Plants are hashed by plant id into ``G`` buckets (:func:`buckets_of`, the same in every process); the fleet
proxy publishes the cloud stream per bucket on ``<namespace>/fleet/cloud/<bucket>`` and a worker subscribes to the
buckets it owns. Every process computes the same bucket -> worker assignment from the live set of workers
(:func:`owners`, rendezvous hashing) at the start; a newcomer asks every live worker what it serves and takes a
balanced share (:func:`newcomer_takes`: about 1/(M+1) of the buckets, only from the others); when a worker is gone,
the survivors ask each other what they serve and each takes the orphans it is the rendezvous owner of
(:func:`orphans_to`: the same answer in every survivor, whenever it asks).

Hand-over to a newcomer loses nothing: it subscribes to its future buckets first (buffering), then asks each
current owner for the bucket's twin state; the owner answers after its tick K (the exact state, :func:`state_of`)
and stops serving the bucket; the newcomer drops what it buffered up to K and continues from K + 1. A worker that
dies has no state to give: a survivor starts the bucket afresh at the tick it first sees (only what a cloud knows).

:class:`ServedRecord` is the evaluator's side: per bucket which worker served which ticks (intervals), and the
ticks nobody served (gaps), from the worker id in each :class:`~twinsync.wire.fleet.FleetTwinPart`.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from twinsync.twins.online import OnlineKalmanFleet

MAX_ABS_M = 1e6  # m: a twin output beyond this is not a ball on a beam (as the fleet evaluator's tally)


def _score(a: str, b: str) -> int:
    return int.from_bytes(hashlib.sha256(f"{a}\x00{b}".encode()).digest()[:8], "big")


def buckets_of(ids: Sequence[str], buckets: int) -> list[int]:
    """Each plant's bucket (0..buckets-1), in the fleet's order: the plants ranked by a stable hash of their id, rank
    r in bucket r mod ``buckets`` -- the same in every process, and the buckets within one plant of each other."""
    rank = sorted(range(len(ids)), key=lambda i: (_score("plant", ids[i]), ids[i]))
    out = [0] * len(ids)
    for r, i in enumerate(rank):
        out[i] = r % buckets
    return out


def bucket_plants(ids: Sequence[str], buckets: int) -> list[list[int]]:
    """Per bucket the fleet indices of its plants, in the fleet's order (empty when the fleet has fewer plants)."""
    out: list[list[int]] = [[] for _ in range(buckets)]
    for i, b in enumerate(buckets_of(ids, buckets)):
        out[b].append(i)
    return out


def owner(bucket: int, workers: Iterable[str]) -> str:
    """The worker that owns ``bucket`` among ``workers`` (rendezvous: the highest score; ties by id)."""
    ws = sorted(workers)
    if not ws:
        raise ValueError("no workers")
    return max(ws, key=lambda w: _score(str(bucket), w))


def owners(buckets: int, workers: Iterable[str]) -> list[str]:
    """Every bucket's owner among ``workers``."""
    ws = sorted(set(workers))
    return [owner(b, ws) for b in range(buckets)]


def owned(buckets: int, workers: Iterable[str], me: str) -> set[int]:
    """The buckets ``me`` owns among ``workers`` (``me`` counted in)."""
    return {b for b, w in enumerate(owners(buckets, {*workers, me})) if w == me}


def newcomer_takes(serving: dict[str, Iterable[int]], me: str) -> dict[int, str]:
    """The buckets a newcomer ``me`` takes (bucket -> its current owner), given what every live worker serves:
    ``total // (M + 1)`` of them, each from the worker serving most at the time (ties by id), the one of its buckets
    that scores highest for ``me`` -- so the load is balanced to within one bucket, and only the newcomer gains."""
    load = {w: sorted(bs) for w, bs in serving.items() if w != me}
    total = sum(len(bs) for bs in load.values())
    out: dict[int, str] = {}
    for _ in range(total // (len(load) + 1) if load else 0):
        w = max(sorted(load), key=lambda x: len(load[x]))
        b = max(load[w], key=lambda x: _score(str(x), me))
        load[w].remove(b)
        out[b] = w
    return out


def orphans_to(serving: dict[str, Iterable[int]], buckets: Iterable[int], live: Iterable[str]) -> dict[int, str]:
    """The buckets (of ``buckets``) no live worker serves, each to its rendezvous owner among ``live``: every
    survivor that looks computes the same owner for an orphan, whenever it looks."""
    served = set().union(*(set(bs) for bs in serving.values())) if serving else set()
    ws = sorted(set(live))
    return {b: owner(b, ws) for b in sorted(set(buckets) - served)} if ws else {}


# -- the exact twin state of a bucket (the vectorised core's arrays) ----------------------------------------------
_CORE = ("last", "u_hold", "newest")
_MON = ("fk", "fr", "fy", "head", "count", "sum_r", "sum_y", "newest", "alarm", "out", "_ahead_k", "_ahead_y")


def state_of(core: OnlineKalmanFleet, k: int) -> dict:
    """The whole state of ``core`` after its tick ``k`` (JSON-able lists; float64 round-trips exactly through
    msgspec's JSON). Only at a tick boundary: nothing may be pending."""
    if core.has_pending():
        raise ValueError("a bucket's state is taken at a tick boundary only (packets pending)")
    mon = core.mon
    return {"k": k, "st": [a.tolist() for a in core.st], **{f"c_{n}": getattr(core, n).tolist() for n in _CORE},
            **{f"m_{n}": getattr(mon, n).tolist() for n in _MON}, "m_next_k": mon.next_k,
            "refused": core.refused, "m_rejected": mon.rejected}


def load_state(core: OnlineKalmanFleet, state: dict) -> int:
    """Put ``state`` (:func:`state_of` of a core over the same plants) into ``core``; the tick it was taken after.
    ValueError for a state whose shapes or types are not this core's (a hostile or another fleet's reply)."""
    try:
        st = tuple(np.array(a, dtype=np.float64) for a in state["st"])
        if len(st) != 6 or any(a.shape != (core.b,) for a in st):
            raise ValueError("filter state shape")
        new_core = {n: np.array(state[f"c_{n}"], dtype=getattr(core, n).dtype) for n in _CORE}
        mon = core.mon
        new_mon = {n: np.array(state[f"m_{n}"], dtype=getattr(mon, n).dtype) for n in _MON}
        for n, a in [*new_core.items()]:
            if a.shape != getattr(core, n).shape:
                raise ValueError(f"{n} shape")
        for n, a in new_mon.items():
            if a.shape != getattr(mon, n).shape:
                raise ValueError(f"{n} shape")
        k, next_k = state["k"], state["m_next_k"]
        if type(k) is not int or type(next_k) is not int or next_k != k + 1:
            raise ValueError("tick")
        if not all(np.isfinite(a).all() for a in st):
            raise ValueError("non-finite filter state")
        if ((new_mon["head"] < 0) | (new_mon["head"] >= mon.cap) | (new_mon["count"] < 0)
                | (new_mon["count"] > mon.cap)).any():
            raise ValueError("monitor ring indices")
    except (KeyError, TypeError, ValueError, OverflowError) as exc:
        raise ValueError(f"not a bucket state of this fleet ({exc})") from None
    core.st = st
    for n, a in new_core.items():
        setattr(core, n, a)
    for n, a in new_mon.items():
        setattr(mon, n, a)
    mon.next_k = next_k
    core.refused, mon.rejected = int(state.get("refused", 0)), int(state.get("m_rejected", 0))
    return k


def start_at(core: OnlineKalmanFleet, k: int) -> None:
    """A fresh core that joins a run at tick ``k`` (a takeover without state: the prior, nothing received)."""
    core.mon.next_k = k


# -- the evaluator's record of who served what ---------------------------------------------------------------------
@dataclass
class ServedRecord:
    """Per bucket the ticks each worker served (``[worker, first_k, last_k]`` intervals, in tick order) and the
    duplicates refused; :meth:`gaps` the ticks nobody served."""

    buckets: int
    n: int
    _ks: list[dict[int, str]] = field(init=False)
    duplicates: int = 0

    def __post_init__(self) -> None:
        self._ks = [{} for _ in range(self.buckets)]

    def take(self, bucket: int, k: int, worker: str) -> bool:
        """A part of bucket ``bucket`` at tick k from ``worker``; False (a duplicate: counted) if k was served."""
        seen = self._ks[bucket]
        if k in seen:
            self.duplicates += 1
            return False
        seen[k] = worker
        return True

    def served(self, bucket: int) -> list[list]:
        """``[[worker, first_k, last_k], ...]``: maximal runs of consecutive ticks served by one worker."""
        out: list[list] = []
        for k in sorted(self._ks[bucket]):
            w = self._ks[bucket][k]
            if out and out[-1][0] == w and out[-1][2] == k - 1:
                out[-1][2] = k
            else:
                out.append([w, k, k])
        return out

    def gaps(self, bucket: int) -> list[list[int]]:
        """``[[first_k, last_k], ...]``: the ticks of 0..n-1 that no worker served in ``bucket``."""
        seen = self._ks[bucket]
        out: list[list[int]] = []
        for k in range(self.n):
            if k not in seen:
                if out and out[-1][1] == k - 1:
                    out[-1][1] = k
                else:
                    out.append([k, k])
        return out

    def count(self, bucket: int) -> int:
        return len(self._ks[bucket])

    def has_last(self, bucket: int) -> bool:
        return self.n - 1 in self._ks[bucket]


class TwinRows:
    """The evaluator's assembly of a sharded fleet's twin parts (one per worker and tick, covering the buckets it
    served at that tick) into whole-fleet :class:`FleetTwin` rows: a row is out once every bucket with plants has
    its columns of tick k; :attr:`record` keeps who served what (a bucket's columns of a (bucket, tick) already
    served are a duplicate: refused and counted, the part's other buckets taken). A tick some bucket never gets (a
    worker died) stays out: not scored, in :meth:`ServedRecord.gaps`."""

    MAX_LAYOUTS = 4096  # bucket sets whose plant layout is kept (a worker's set changes at a hand-over only)

    def __init__(self, ids: Sequence[str], buckets: int, n: int) -> None:
        self.N = len(ids)
        self.plants = bucket_plants(ids, buckets)
        self.needed = [b for b, p in enumerate(self.plants) if p]
        self.record = ServedRecord(buckets, n)
        self._rows: dict[int, list] = {}
        self._layouts: dict[tuple[int, ...], tuple[tuple[int, ...], np.ndarray]] = {}
        self.workers: set[str] = set()
        self.last_part: float | None = None  # monotonic s of the newest part taken

    def layout(self, buckets: tuple[int, ...]) -> tuple[tuple[int, ...], np.ndarray] | None:
        """The plants (fleet indices, as a part lists them, and as an index array) of a part over ``buckets``; None
        if those are not this fleet's buckets with plants, strictly increasing."""
        got = self._layouts.get(buckets)
        if got is not None:
            return got
        G = len(self.plants)
        if not buckets or any(not 0 <= b < G or not self.plants[b] for b in buckets) or any(
                a >= b for a, b in zip(buckets, buckets[1:], strict=False)):
            return None
        plants = tuple(i for b in buckets for i in self.plants[b])
        got = (plants, np.array(plants, dtype=np.int64))
        if len(self._layouts) < self.MAX_LAYOUTS:
            self._layouts[buckets] = got
        return got

    def check(self, part) -> str | None:
        """Why a well-formed part cannot be this fleet's (None: it can)."""
        lay = self.layout(part.buckets)
        if lay is None or part.plant != lay[0]:
            return f"twin part of buckets {list(part.buckets)[:8]}: not those buckets' plants"
        if not 0 <= part.k < self.record.n:
            return f"twin part tick k={part.k} outside the run"
        if part.y and not (max(part.y) <= MAX_ABS_M and min(part.y) >= -MAX_ABS_M):
            return "absurd twin output in a twin part"
        return None

    def take(self, part, now: float):
        """A checked part: (the whole row of its tick, a :class:`FleetTwin`, once complete, else None; the part's
        buckets refused as duplicates)."""
        from twinsync.wire.fleet import FleetTwin

        k, worker = part.k, part.worker
        took = [self.record.take(b, k, worker) for b in part.buckets]
        dups = [b for b, ok in zip(part.buckets, took, strict=True) if not ok]
        if len(dups) == len(took):
            return None, dups
        self.workers.add(worker)
        self.last_part = now
        row = self._rows.get(k)
        if row is None:
            N = self.N
            row = self._rows[k] = [part.arch, 0, np.empty(N), np.empty(N, np.int64), np.empty(N), np.empty(N),
                                   np.empty(N, bool), 0]
        row[1] = max(row[1], part.sent_ns)
        idx = self.layout(part.buckets)[1]
        if dups:  # only the columns of the buckets taken
            keep = np.concatenate([np.full(len(self.plants[b]), ok) for b, ok in zip(part.buckets, took,
                                                                                      strict=True)])
            idx = idx[keep]
            cols = [np.asarray(c, dtype=a.dtype)[keep] for c, a in zip(
                (part.y, part.latest_k, part.health, part.sync_est, part.alarm), row[2:7], strict=True)]
        else:
            cols = (part.y, part.latest_k, part.health, part.sync_est, part.alarm)
        for a, c in zip(row[2:7], cols, strict=True):
            a[idx] = c  # (null health or estimate: NaN, encoded as null again)
        row[7] += len(took) - len(dups)
        if row[7] < len(self.needed):
            return None, dups
        del self._rows[k]
        return FleetTwin(row[0], k, part.t, row[1], row[2].tolist(), row[3].tolist(), row[4].tolist(),
                         row[5].tolist(), row[6].tolist()), dups

    def settled(self, now: float, grace_s: float) -> bool:
        """No part came for ``grace_s`` (with every other stream in: the gaps are gaps, not stragglers)."""
        return self.last_part is not None and now - self.last_part > grace_s

    def summary(self, ids: Sequence[str]) -> tuple[dict, dict[str, dict]]:
        """The run's shard record (buckets, workers, duplicates, per bucket its plants, served and gaps) and per
        plant id its ``served`` intervals and ``twin_gaps``."""
        per_bucket, per_plant = {}, {}
        for b in self.needed:
            served, gaps = self.record.served(b), self.record.gaps(b)
            per_bucket[str(b)] = {"plants": [ids[i] for i in self.plants[b]], "served": served, "gaps": gaps}
            for i in self.plants[b]:
                per_plant[ids[i]] = {"bucket": b, "served": served, "twin_gaps": gaps}
        missing = sum(g[1] - g[0] + 1 for b in self.needed for g in self.record.gaps(b))
        return ({"buckets": self.record.buckets, "workers": sorted(self.workers),
                 "duplicates": self.record.duplicates, "missing_bucket_ticks": missing, "per_bucket": per_bucket},
                per_plant)


__all__ = ["MAX_ABS_M", "ServedRecord", "TwinRows", "bucket_plants", "buckets_of", "load_state", "newcomer_takes",
           "orphans_to", "owned", "owner", "owners", "start_at", "state_of"]
