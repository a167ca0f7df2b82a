"""A sharded fleet's twin process (a worker, :mod:`twinsync.fleet.shard`): the twins of the buckets it owns, each bucket
its own vectorised core (:class:`~twinsync.twins.online.OnlineKalmanFleet` over the bucket's plants: the same
arithmetic per plant as the unsharded fleet twin), fed by ``<namespace>/fleet/cloud/<bucket>`` and publishing one
:class:`~twinsync.wire.fleet.FleetTwinPart` per tick for all the buckets it ticked (lockstep: those of the frames
taken at once) on ``.../twin/<worker>``: the per-message cost is paid per worker and tick, not per bucket.

Keys: the worker's liveliness token ``<namespace>/fleet/twins/<worker>`` (the live set every worker assigns buckets
from), its hand-over queryable ``<namespace>/fleet/shard/<worker>/<bucket>``. A worker started at the run's start
(``t0..``) serves the buckets it wins among the initial workers; one that joins (``--join``) asks every live worker
what it serves (``.../shard/<worker>/serving``), subscribes to a balanced share (:func:`twinsync.fleet.shard.
newcomer_takes`), waits for each one's first frame F, then asks the current owner for the bucket's state: the owner
answers after its tick K = max(F - 1, what it did) and stops serving the bucket; the newcomer continues from K + 1
(what it buffered). When a worker's token goes (and stays gone), each survivor asks the others what they serve and
takes the orphans it is the rendezvous owner of (:func:`twinsync.fleet.shard.orphans_to`):
afresh, from the first frame it gets (lockstep) or the tick due (real time); the evaluator records the gap.

Real time: every bucket ticks at t0 + (k + 1/2) Ts with what has arrived; a newcomer's request names the packets of
its first frame, and the owner hands over after a tick once it has them too (one publisher, one link per peer:
it then has every packet before them, the newcomer every one after; what both have is refused once, by sample k).
"""

from __future__ import annotations

import json
import os
import queue
import signal
import time
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
import zenoh

from twinsync.fleet.shard import bucket_plants, load_state, newcomer_takes, orphans_to, owner, start_at, state_of
from twinsync.limits import Limits, Refusal
from twinsync.monitor.health import SyncMonitor
from twinsync.nodes import RealtimeClock
from twinsync.nodes.rejections import WORKER_PREFIX
from twinsync.services.fleet.shell import FleetShell, initial_workers
from twinsync.services.runtime.shell import PEER_GRACE_S, BadInput, Shell, arrivals_until, get, get_nowait, peer_gone
from twinsync.twins import TwinContext, twin_class
from twinsync.twins.online import OnlineKalmanFleet
from twinsync.wire.fleet import FleetCloud, FleetTwinPart, decode, stage_of
from twinsync.wire.messages import Control, WireError, check_id

FIRST_FRAME_TIMEOUT_S = 5.0  # s a newcomer waits for a frame of each bucket it wins (none: the run is over)
GONE_CONFIRM_S = 0.05  # s a worker's token must stay gone (and a get not find it) before its buckets are taken
HANDOVER_TIMEOUT_S = 10.0  # s a newcomer waits for an owner's state (none: the owner is gone; it starts afresh)


@dataclass
class _Bucket:
    b: int
    plants: tuple[int, ...]
    core: OnlineKalmanFleet
    sub: object = None
    next_k: int | None = None  # None: takes the first frame it gets (a fresh start)
    buffer: list | None = None  # a newcomer's frames while it waits for the state (None: serving)
    lost_at: float | None = None  # monotonic s the token of its previous worker was lost (a takeover)
    handover: list = field(default_factory=list)  # pending queries: (query, request)
    _lut: np.ndarray | None = None  # fleet index -> column (:meth:`local`)

    @property
    def index(self) -> dict[int, int]:
        """Fleet index -> the plant's column in the bucket's core."""
        return {i: j for j, i in enumerate(self.plants)}

    def local(self, plant: np.ndarray) -> np.ndarray:
        """Fleet indices (< the fleet's size) -> their columns in the bucket's core (-1: not this bucket's)."""
        if self._lut is None:
            self._lut = np.full(max(self.plants, default=-1) + 1, -1, dtype=np.int64)
            self._lut[list(self.plants)] = np.arange(len(self.plants))
        inside = plant < len(self._lut)
        return np.where(inside, self._lut[np.where(inside, plant, 0)], -1)


class Worker:
    """One worker's buckets, live set and hand-overs (module docstring)."""

    def __init__(self, sh: Shell, fs: FleetShell, model, me: str) -> None:
        from twinsync.twins.noise_model import noise_from_model

        self.sh, self.fs, self.me = sh, fs, me
        self.G = fs.fleet.buckets
        self.Ts = sh.cfg.plant.Ts
        self.n = sh.cfg.n_samples
        self.cfgs = fs.fleet.configs()
        self.arch = self.cfgs[0].twin.arch  # one for the fleet: the online core's (twinsync.fastpath)
        self.fit = noise_from_model(model)
        self.model = model
        self.plants = bucket_plants(fs.fleet.ids, self.G)
        self.mine: dict[int, _Bucket] = {}
        self.cloud: queue.Queue = queue.Queue(maxsize=4096)
        self.events: queue.Queue = queue.Queue()  # liveliness: (put?, worker, monotonic s)
        self.queries: queue.Queue = queue.Queue()  # hand-over requests: (bucket, query)
        self.live: set[str] = set()
        self.serving: frozenset[int] = frozenset()  # what this worker serves (read by the zenoh thread)
        self.gone: dict[str, float] = {}  # worker -> monotonic s its token was lost (to confirm)
        self.prefix = sh.keys.prefix
        self._zsubs: list = []
        self._tokens: list = []
        self.skipped = 0  # buffered frames the state already covered
        self.lockstep = sh.cfg.clock == "lockstep"
        self.t0_ns: int | None = None  # real time: the run's start (the start message's, or an owner's reply)
        self._out: dict[int, dict[int, object]] = {}  # tick -> bucket -> its TwinTicks, to publish (:meth:`flush`)

    # -- zenoh plumbing ----------------------------------------------------------------------------------------
    def _on_cloud(self, sample: zenoh.Sample) -> None:
        if (item := self.sh.link.accept(sample, time.time_ns(), self.cloud)) is None:
            return  # refused unauthenticated (counted)
        while not self.sh._closing.is_set():
            try:
                self.cloud.put(item, timeout=0.1)
                return
            except queue.Full:
                continue

    def declare(self) -> None:
        lv = self.sh.session.liveliness()

        def on_token(sample: zenoh.Sample) -> None:
            w = str(sample.key_expr).rsplit("/", 1)[-1]
            self.events.put((sample.kind == zenoh.SampleKind.PUT, w, time.monotonic()))

        self._zsubs.append(lv.declare_subscriber(f"{self.prefix}/twins/*", on_token, history=True))
        self._zsubs.append(self.sh.session.declare_queryable(f"{self.prefix}/shard/{self.me}/*", self._on_query))

    def _on_query(self, query: zenoh.Query) -> None:
        payload = query.payload.to_bytes() if query.payload is not None else b""
        if (why := self.sh.link.query_problem(query, payload)) is not None:  # not the run's (counted)
            self.sh.link.reply_error(query, json.dumps({"error": f"refused ({why.code}): {why}"}).encode())
            query.drop()
            return
        tail = str(query.key_expr).rsplit("/", 1)[-1]
        if tail == "serving":  # answered at once, here: what this worker serves (a frozenset, replaced whole)
            self.sh.link.reply(query, str(query.key_expr), json.dumps(sorted(self.serving)).encode())
            query.drop()
            return
        self.queries.put((int(tail) if tail.isdigit() else -1, query))

    def ask_serving(self, workers: Iterable[str]) -> dict[str, list[int]]:
        """What each of ``workers`` serves (its answer to ``shard/<w>/serving``; none in time: left out)."""
        gets = {w: self.sh.link.query(f"{self.prefix}/shard/{w}/serving", timeout_s=HANDOVER_TIMEOUT_S / 4)
                for w in workers if w != self.me}
        out = {self.me: sorted(self.serving)}
        for w, replies in gets.items():
            for r in replies:
                if (payload := self.sh.link.verified(r)) is not None:
                    try:
                        got = json.loads(payload)
                    except ValueError:
                        break
                    if isinstance(got, list) and all(type(b) is int and 0 <= b < self.G for b in got):
                        out[w] = got
                break
        return out

    def token(self) -> None:
        self._tokens.append(self.sh.session.liveliness().declare_token(f"{self.prefix}/twins/{self.me}"))

    def _core(self, b: int) -> OnlineKalmanFleet:
        twins, monitors = [], []
        for i in self.plants[b]:
            ctx = TwinContext.of_run(self.cfgs[i], self.model)
            twins.append(twin_class(self.arch)(ctx, noise_fit=self.fit))
            monitors.append(SyncMonitor.of_context(ctx, noise_fit=self.fit))
        return OnlineKalmanFleet(twins, monitors, Limits.widest([self.cfgs[i] for i in self.plants[b]]))

    def take(self, b: int, *, next_k: int | None = None, buffer: bool = False, lost_at: float | None = None) -> None:
        """Serve bucket b (subscribe to its cloud stream)."""
        bk = _Bucket(b, tuple(self.plants[b]), self._core(b), next_k=next_k, buffer=[] if buffer else None,
                     lost_at=lost_at)
        if next_k is not None:
            start_at(bk.core, next_k)
        bk.sub = self.sh.session.declare_subscriber(self.fs.key(f"cloud/{b}"), self._on_cloud)
        self.mine[b] = bk
        self.serving = frozenset(self.mine)

    def drop(self, b: int) -> None:
        bk = self.mine.pop(b)
        self.serving = frozenset(self.mine)
        bk.sub.undeclare()

    def close(self) -> None:
        for bk in self.mine.values():
            bk.sub.undeclare()
        self.mine.clear()
        for s in self._zsubs:
            s.undeclare()
        self._zsubs.clear()
        self._tokens.clear()

    # -- the twin of a bucket ----------------------------------------------------------------------------------
    def on_frame(self, item: tuple) -> None:
        cls, b = stage_of(item[0][len(self.prefix) + 1:])
        bk = self.mine.get(b) if cls is FleetCloud else None
        if bk is None:
            return  # a bucket handed over (what was queued of it): its new owner has it
        try:
            frame = decode(item[1], FleetCloud, self.fs.n)
        except WireError as exc:
            self.sh.count_bad(item[0], str(exc))
            return
        cols = frame.arrays()
        if (frame.tick is None) == self.lockstep or (bk.local(cols.plant) < 0).any():
            self.sh.count_bad(item[0], f"not a {self.sh.cfg.clock} frame of bucket {b}'s plants")
            return
        if bk.buffer is not None:
            if frame.plant and (why := bk.core.limits.columns(cols.k, cols.t, cols.u, cols.y)) is not None:
                self.sh.count_bad(item[0], why)  # the rest (order, duplicates) is the core's when it is replayed
                return
            bk.buffer.append(frame)
        elif self.lockstep:
            self.step(bk, frame, item[0])
        elif (why := self.receive(bk, frame)) is not None:
            self.sh.count_bad(item[0], why)

    def receive(self, bk: _Bucket, frame: FleetCloud, check: bool = True) -> Refusal | None:
        """A frame's packets into the bucket's twins (real time: folded at its next tick), or the frame refused
        whole (:meth:`OnlineKalmanFleet.frame_problem`: beyond the limits, a duplicate, far ahead); ``check=False``
        (a hand-over's buffer, checked when it came): the core drops the packets it already holds one by one."""
        c = frame.arrays()
        local = bk.local(c.plant)
        if check and (why := bk.core.frame_problem(local, c.k, c.t, c.u, c.y)) is not None:
            return why
        bk.core.receive_frame(local, c.k, c.u, c.y)
        return None

    def step(self, bk: _Bucket, frame: FleetCloud, key: str) -> None:
        if bk.next_k is None:  # a fresh start: from the first frame it gets
            bk.next_k = frame.tick
            start_at(bk.core, frame.tick)
        if frame.tick < bk.next_k:
            self.skipped += 1
            return
        if frame.tick != bk.next_k or frame.tick >= self.n:
            self.sh.count_bad(key, f"unexpected frame tick {frame.tick} of bucket {bk.b} (next is {bk.next_k})")
            return
        if (why := self.receive(bk, frame)) is not None:
            self.sh.count_bad(key, why)  # refused whole: the genuine frame of the tick may still come
            return
        self.tick(bk)

    def tick(self, bk: _Bucket) -> None:
        """The bucket's tick ``next_k``: its twins' outputs published; a pending hand-over served after it."""
        k = bk.next_k
        self._out.setdefault(k, {})[bk.b] = (bk.plants, bk.core.tick(k))  # published by flush()
        bk.next_k = k + 1
        if bk.lost_at is not None:
            ms = (time.monotonic() - bk.lost_at) * 1e3
            print(f"twin {self.me}: took over bucket {bk.b} at tick {k}, serving {ms:.0f} ms after the token of its "
                  f"worker was lost (lost at monotonic {bk.lost_at:.3f} s)", flush=True)
            bk.lost_at = None
        self.serve_handover(bk)

    def flush(self) -> None:
        """Publish the outputs of the buckets ticked since the last flush: one part per tick, its buckets in
        increasing order (NaN, cannot tell: encoded as null, msgspec's JSON for a non-finite float)."""
        for k in sorted(self._out):
            got = self._out[k]
            bs = sorted(got)
            ts = [got[b][1] for b in bs]
            y, newest, health, est, alarm = ((getattr(ts[0], c) if len(ts) == 1 else np.concatenate(
                [getattr(t, c) for t in ts])).tolist() for c in ("y", "newest", "health", "sync_est", "alarm"))
            plants = got[bs[0]][0] if len(bs) == 1 else tuple(i for b in bs for i in got[b][0])
            if k == self.n - 1:  # this worker's last part: its final rejection counts before it
                self.sh.report_final()
            self.fs.publish(f"twin/{self.me}", FleetTwinPart(self.arch, self.me, tuple(bs), k, k * self.Ts,
                                                             time.time_ns(), plants, y, newest, health, est, alarm))
            if self.sh.args.die_at is not None and k >= self.sh.args.die_at:
                os.kill(os.getpid(), signal.SIGKILL)  # fault injection: a worker that dies (no goodbye, no hand-over)
        self._out.clear()

    # -- hand-over: the owner's side ---------------------------------------------------------------------------
    def on_query(self, b: int, query) -> None:
        bk = self.mine.get(b)
        try:
            req = json.loads(query.payload.to_bytes()) if query.payload is not None else None
            ok = (isinstance(req, dict) and type(req.get("from")) is int and isinstance(req.get("worker"), str)
                  and isinstance(req.get("after", {}), dict)
                  and all(type(v) is int and k.isdigit() for k, v in req.get("after", {}).items()))
        except ValueError:
            ok = False
        if bk is None or bk.buffer is not None or not ok:
            why = "not serving that bucket" if ok else "a hand-over request needs worker and from (a tick)"
            self.sh.link.reply_error(query, json.dumps({"error": why}).encode())
            query.drop()
            if not ok:
                self.sh.count_bad(str(query.key_expr), why)
            return
        bk.handover.append((query, req))
        self.serve_handover(bk)

    def serve_handover(self, bk: _Bucket) -> None:
        """Answer a pending hand-over once this bucket has done tick from - 1 (or the run is over)."""
        if not bk.handover:
            return
        done = -1 if bk.next_k is None else bk.next_k - 1
        query, req = bk.handover[0]
        if done < self.n - 1:
            if self.lockstep and done < req["from"] - 1:
                return
            # real time: once every packet of the newcomer's first frame is in (all before it are, then: one link)
            index = bk.index
            if not self.lockstep and any(int(i) not in index or bk.core.newest[index[int(i)]] < k
                                         for i, k in req.get("after", {}).items()):
                return
        if bk.core.has_pending() and done < self.n - 1:
            return  # packets taken since the bucket's last tick: its state after the next one (tick() asks again)
        if req["worker"] not in self.live or req["worker"] in self.gone:  # the asker died waiting: keep the bucket
            self.sh.link.reply_error(query, b'{"error": "the asking worker is gone"}')
            query.drop()
            bk.handover.pop(0)
            return
        state = state_of(bk.core, done) if bk.next_k is not None and not bk.core.has_pending() else None
        self.sh.link.reply(query, str(query.key_expr), json.dumps({"bucket": bk.b, "state": state, "k": done,
                                                                   "t0_ns": self.t0_ns}).encode())
        query.drop()  # the final reply: the asker's get ends now, not when this object is collected
        to = req["worker"]
        for q, _ in bk.handover[1:]:
            self.sh.link.reply_error(q, b'{"error": "handed over"}')
            q.drop()
        bk.handover.clear()
        print(f"twin {self.me}: handed bucket {bk.b} over to {to} after tick {done}", flush=True)
        self.drop(bk.b)

    # -- hand-over: the newcomer's side ------------------------------------------------------------------------
    def join(self) -> None:
        """Take a balanced share of what the live workers serve (:func:`newcomer_takes`): buffer, then ask the
        owners."""
        deadline = time.monotonic() + max(self.sh.args.join_after, 0.0)
        while time.monotonic() < deadline:
            time.sleep(min(0.05, max(0.0, deadline - time.monotonic())))
        deadline = time.monotonic() + self.sh.args.ready_timeout
        needed = {b for b in range(self.G) if self.plants[b]}
        while True:  # until every bucket is served by a live worker (the run's initial ones all up, no orphans)
            live = {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in
                    self.sh.session.liveliness().get(f"{self.prefix}/twins/*", timeout=1.0) if r.ok is not None}
            live.discard(self.me)
            serving = self.ask_serving(live) if live else {}
            if live and needed <= set().union(*map(set, serving.values())):
                break
            if time.monotonic() > deadline:
                raise SystemExit(f"twin {self.me}: --join: the fleet's buckets not all served by live twin processes "
                                 f"in {self.sh.args.ready_timeout:g} s")
            time.sleep(0.1)
        was = newcomer_takes(serving, self.me)
        wins = sorted(was)
        for b in wins:
            self.take(b, buffer=True)
        print(f"twin {self.me}: joining {', '.join(sorted(live))}: taking buckets {wins}", flush=True)
        self.token()
        self.live = live | {self.me}
        deadline = time.monotonic() + FIRST_FRAME_TIMEOUT_S
        while any(not self.mine[b].buffer for b in wins if b in self.mine) and time.monotonic() < deadline:
            if (item := get(self.cloud, 0.05)) is not None:
                self.on_frame(item)
        asks = {}
        for b in wins:  # every owner asked at once: the buckets are handed over at about the same tick
            bk = self.mine[b]
            if not bk.buffer:
                print(f"twin {self.me}: no frame of bucket {b} in {FIRST_FRAME_TIMEOUT_S:g} s: leaving it to "
                      f"{was[b]}", flush=True)
                self.drop(b)
                continue
            f0 = bk.buffer[0]
            first = max(f0.tick, self.sh.args.join_from) if self.lockstep else 0
            after = {} if self.lockstep else {str(i): k for i, k in zip(f0.plant, f0.k, strict=True)}
            body = json.dumps({"worker": self.me, "from": first, "after": after}).encode()
            asks[b] = self.sh.link.query(f"{self.prefix}/shard/{was[b]}/{b}", body, HANDOVER_TIMEOUT_S)
        t0 = time.monotonic()
        for b, replies in asks.items():
            bk = self.mine[b]
            buffered = bk.buffer[0].tick if self.lockstep else -1
            key = f"{self.prefix}/shard/{was[b]}/{b}"
            reply = _first_ok(replies, self.sh.link.verified, lambda r, key=key: self.sh.link.error_verified(key, r))
            if reply == "refused":  # the owner is alive and does not serve it: another does; leave it be
                print(f"twin {self.me}: {was[b]} does not serve bucket {b}: leaving it", flush=True)
                bk.buffer = None
                self.drop(b)
                continue
            if reply is not None and not self.lockstep:
                if type(reply.get("t0_ns")) is not int:
                    reply = None
                elif self.t0_ns is None:
                    self.t0_ns = reply["t0_ns"]
            ms = (time.monotonic() - t0) * 1e3
            frames, bk.buffer = bk.buffer, None
            if reply is None:  # its owner is gone: afresh from what was buffered
                print(f"twin {self.me}: no state of bucket {b} from {was[b]}: starting it afresh at tick "
                      f"{buffered}", flush=True)
                bk.next_k = None
            else:
                try:
                    k = reply["k"] if reply.get("state") is None else load_state(bk.core, reply["state"])
                    if type(k) is not int or k < buffered - 1:
                        raise ValueError(f"handed over after tick {k}, before my first frame {buffered}")
                except (ValueError, KeyError, TypeError) as exc:
                    self.sh.count_bad(f"{self.prefix}/shard/{was[b]}/{b}", f"bad hand-over reply ({exc})")
                    bk.next_k = None
                else:
                    bk.next_k = k + 1
                    if reply.get("state") is None:
                        start_at(bk.core, k + 1)
                    print(f"twin {self.me}: took bucket {b} from {was[b]} after its tick {k} (hand-over "
                          f"{ms:.0f} ms)", flush=True)
            for f in frames:
                if self.lockstep:
                    self.step(bk, f, self.fs.key(f"cloud/{b}"))
                else:  # what the owner had is refused by the core (each plant's packets come in order)
                    before = bk.core.refused
                    self.receive(bk, f, check=False)
                    self.skipped += bk.core.refused - before
                    bk.core.refused = before
        self.flush()
        if not self.lockstep and self.t0_ns is None:
            raise SystemExit(f"twin {self.me}: --join: no owner answered with the run's start; cannot tick")
        if not self.lockstep:
            for bk in self.mine.values():
                if bk.next_k is None:  # no state: afresh at the tick due now
                    bk.next_k = max(0, (time.time_ns() - self.t0_ns) // round(self.Ts * 1e9))
                    start_at(bk.core, bk.next_k)
            # what arrived meanwhile is queued behind: on_frame takes it in order

    # -- the live set ------------------------------------------------------------------------------------------
    def on_event(self, put: bool, w: str, at: float) -> None:
        """A worker's token came (``put``) or went at ``at`` (monotonic s): a loss is acted on by :meth:`confirm`."""
        if w == self.me:
            return
        if put:
            self.live.add(w)  # a newcomer asks for what it wins: nothing to do until it does
            self.gone.pop(w, None)
        elif w in self.live:
            self.gone.setdefault(w, at)

    def confirm(self, k: int) -> None:
        """Take the buckets of the workers gone for :data:`GONE_CONFIRM_S` whose token a liveliness get does not
        find either (a link re-established between two peers can drop and redeclare a token); ``k``: real time, the
        tick due next."""
        now = time.monotonic()
        for w, at in list(self.gone.items()):
            if now - at < GONE_CONFIRM_S:
                continue
            del self.gone[w]
            if any(r.ok is not None for r in self.sh.session.liveliness().get(f"{self.prefix}/twins/{w}",
                                                                               timeout=GONE_CONFIRM_S)):
                continue
            self.live.discard(w)
            if not self.live:
                continue
            orphans = orphans_to(self.ask_serving(self.live - {w}), (b for b in range(self.G) if self.plants[b]),
                                 self.live)
            if not self.lockstep and self.t0_ns is not None:  # not before the wall clock's tick: the gone may
                # have served up to it (this worker may lag behind it)
                k = max(k, (time.time_ns() - self.t0_ns) // round(self.Ts * 1e9) + 1)
            for b, who in orphans.items():
                if who == self.me and b not in self.mine:
                    print(f"twin {self.me}: worker {w} is gone: taking bucket {b}", flush=True)
                    self.take(b, lost_at=at, next_k=None if self.lockstep else k)


def _first_ok(replies, verified, error_verified) -> dict | str | None:
    """The first good reply of a get (a dict), ``"refused"`` (an error reply), or None (none in time, not JSON, not
    the run's: ``verified(reply)``, its payload or None; ``error_verified(reply)``, whether an error reply is)."""
    for r in replies:
        if r.ok is None:
            if not error_verified(r):
                continue  # not the run's (counted): the owner's own may follow
            return "refused"
        if (payload := verified(r)) is None:
            continue  # not the run's (counted): the owner's own may follow
        try:
            out = json.loads(payload)
        except ValueError:
            return None
        return out if isinstance(out, dict) else None
    return None


def worker_id(args) -> str:
    me = args.worker or (f"j{os.getpid()}" if args.join else "t0")
    try:
        return check_id(me, "worker id")
    except ValueError as exc:
        raise BadInput(str(exc)) from None


def _buckets_text(buckets: Iterable[int]) -> str:
    """The buckets a twin serves for people: ``0, 3, 5`` (``none``)."""
    return ", ".join(map(str, sorted(buckets))) or "none"


def body(sh: Shell, fs: FleetShell, model) -> int:
    """The worker's run (lockstep): serve, hand over, take over, until the evaluator's ``done``."""
    from twinsync.fastpath import fast_paths, online_needs

    if (why := fast_paths(fs.fleet.configs()).online_twin) is not None:
        raise BadInput(f"a sharded fleet needs the vectorised twin core ({online_needs()}): {why}")
    me = worker_id(sh.args)
    initial = initial_workers(fs.fleet.twins)
    if not sh.args.join and me not in initial:
        raise BadInput(f"worker {me!r} is not one of the run's initial twin processes ({', '.join(initial)}); "
                       "one more is started with --join")
    w = Worker(sh, fs, model, me)
    sh.reports.reporter = f"{WORKER_PREFIX}{me}"  # (each twin process's rejections counted apart: twin-<me>)
    ctl = sh.subscribe(sh.keys.control_all)
    evaluator = sh.watch("evaluator")
    w.declare()
    fs.declare(f"twin/{me}")
    try:
        if sh.args.join:
            w.join()
        else:
            w.live = set(initial)
            for b in range(w.G):
                if owner(b, initial) == me and w.plants[b]:
                    w.take(b, next_k=0)
            w.token()
            sh.announce(f"twin-{me}")
            sh.wait_for({"evaluator"})
        sh.realtime_settled()
        print(f"twin {me}: sharded fleet of {fs.n} twins in {w.G} buckets; serving {_buckets_text(w.mine)}", flush=True)
        clock = None if w.lockstep else RealtimeClock(0, w.Ts)
        k = min((bk.next_k for bk in w.mine.values()), default=0)
        while True:
            if (gone := evaluator.gone_for()) is not None and gone > PEER_GRACE_S:
                return peer_gone("twin", "evaluator", gone)
            while (c := get(ctl, 0)) is not None:
                msg = sh.decode(c[0], c[1], Control)
                if msg is not None and msg.kind == "done":
                    print(f"twin {me}: done, serving {_buckets_text(w.mine)}", flush=True)
                    return 0
                if msg is not None and msg.kind == "start" and fs.check_start(c[0], msg.body) and w.t0_ns is None:
                    w.t0_ns = int(msg.body["t0_ns"])
            while True:
                try:
                    put, who, at = w.events.get_nowait()
                except queue.Empty:
                    break
                w.on_event(put, who, at)
            if w.gone:
                w.confirm(k)
            while True:
                try:
                    b, query = w.queries.get_nowait()
                except queue.Empty:
                    break
                w.on_query(b, query)
            if w.lockstep:  # the frames queued (up to 64) at once, then their ticks' parts
                item, taken = get(w.cloud, 0.02), 0
                while item is not None:
                    w.on_frame(item)
                    taken += 1
                    item = get_nowait(w.cloud) if taken < 64 else None
                w.flush()
                continue
            if w.t0_ns is None or k >= w.n:
                time.sleep(0.01)
                continue
            if clock.t0_ns != w.t0_ns:
                clock.apply_start({"t0_ns": w.t0_ns}, w.Ts)
            for item in arrivals_until(w.cloud, clock.tick_due(k)):
                w.on_frame(item)
            for bk in list(w.mine.values()):
                if bk.buffer is None and bk.next_k == k:
                    w.tick(bk)
            w.flush()
            k += 1
    finally:
        w.close()

