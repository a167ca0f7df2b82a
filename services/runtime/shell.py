"""The thin shell every service shares: flags, a Zenoh session, bounded subscriber queues, liveliness,
clean shutdown on SIGINT/SIGTERM and counting of bad messages.

A subscriber callback puts (key, payload) on a bounded inbox (``twinsync.transport.inbox``); when it is full the
callback blocks, which blocks Zenoh's reader and (with reliable + BLOCK publishers) the sender: backpressure, not
drops. The main thread consumes with timeouts, so a signal is handled promptly; the session is closed in
``finally`` (a callback subscriber left open hangs the interpreter at exit).
"""

from __future__ import annotations

import argparse
import gc
import json
import queue
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any, NoReturn

import zenoh

import twinsync.services as _services
from twinsync.config import ConfigError, RunConfig
from twinsync.diagnostics.stage_trace import StageTrace, stage_trace
from twinsync.diagnostics.startup_trace import NoTimeline, startup_timeline
from twinsync.errors import BadInput
from twinsync.limits import Refusal
from twinsync.nodes.rejections import SERVICES as REPORTING_SERVICES
from twinsync.nodes.rejections import RejectionLimiter, excerpt, reason_of
from twinsync.services.cli.run_args import config_from_args
from twinsync.sysid.model import IdentifiedModel
from twinsync.transport.inbox import Inbox
from twinsync.transport.zenoh_session import MissingServices, SessionSettings, announce, publisher_for, wait_for
from twinsync.wire.messages import (
    Batch,
    Control,
    Keys,
    Rejection,
    WireError,
    control_body,
    decode,
    decode_batch,
    decode_many,
    encode,
)
from twinsync.wire.run_start import start_problem


class Shutdown(Exception):
    """SIGINT or SIGTERM arrived."""


def add_common_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("zenoh")
    g.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7451 (repeatable)")
    g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="zenoh endpoint to connect to (repeatable)")
    g.add_argument("--zenoh-config", default=None, metavar="FILE",
                   help="zenoh JSON5 config file (default: $ZENOH_CONFIG, else loopback peer, scouting off)")
    g.add_argument("--ready-timeout", type=float, default=30.0,
                   help="seconds to wait for the other services before naming the missing ones (default 30)")
    g.add_argument("--peer-grace", type=float, default=PEER_GRACE_S, metavar="S",
                   help=f"seconds a peer this service needs may be gone before it ends, the run incomplete (default "
                        f"{PEER_GRACE_S:g}; `twinsync up --restart on-failure` gives more, time for a restart)")


class Interrupts:
    """SIGINT/SIGTERM as a :class:`Shutdown` exception in the main thread, but never inside a critical
    section (e.g. closing an MCAP chunk: an exception there would lose the chunk); a signal that arrives in
    one is raised when the section ends. After the first signal, further ones are ignored."""

    def __init__(self) -> None:
        self.depth = 0
        self.pending: str | None = None

    def install(self) -> None:
        signal.signal(signal.SIGTERM, self._handler)
        signal.signal(signal.SIGINT, self._handler)

    @staticmethod
    def ignore() -> None:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        signal.signal(signal.SIGINT, signal.SIG_IGN)

    def _handler(self, signum, _frame) -> None:
        self.ignore()
        name = signal.Signals(signum).name
        if self.depth:
            self.pending = name
            return
        raise Shutdown(name)

    def critical(self) -> Interrupts:
        """A critical section (``with``; nestable): this object, whose enter and exit are plain methods (entered
        once per message: cheaper than a generator-based context manager)."""
        return self

    def __enter__(self) -> None:
        self.depth += 1

    def __exit__(self, *_exc) -> None:
        self.depth -= 1
        if self.depth == 0 and self.pending is not None:
            name, self.pending = self.pending, None
            raise Shutdown(name)


class PeerWatch:
    """Whether a service this one needs is alive: ``gone_for()`` is how long (s) its liveliness token has been
    gone, None while it is alive (or before it was ever seen: a peer that never came is ``wait_for``'s)."""

    def __init__(self, service: str) -> None:
        self.service = service
        self._gone_since: float | None = None
        self._ever = False

    def seen(self, alive: bool) -> None:
        self._ever = self._ever or alive
        self._gone_since = None if alive else (self._gone_since or time.monotonic())

    def alive(self) -> bool:
        """Seen alive, and not gone since."""
        return self._ever and self._gone_since is None

    def gone_for(self) -> float | None:
        if not self._ever or self._gone_since is None:
            return None
        return time.monotonic() - self._gone_since


REALTIME_SWITCH_INTERVAL_S = 1e-4  # s: in real time a Zenoh callback waits at most about this for the GIL (Python's
# default 5 ms delayed the evaluator's receipt of a packet behind its own MCAP writing by up to that much)
SPIN_LEAD_NS = 100_000  # ns: real time, the proxy's wait for a packet's due time blocks until this long before it,
# then polls the clock (a timed wait on a lock wakes ~0.1 ms late: measured 90 µs median at load 4; the poll then ends
# ~1 µs after the due time). Only the proxy: its release time is the link's arrival time; the plant and the twin have
# half a period of tolerance and sleep
GC_GEN0_REALTIME = 50_000  # real time: allocations between two young collections (Python's default is 700)
LATE_JOIN_S = 1.0  # s: a start got by the get, sent longer ago than this, means the run is under way (a restart)
RETAINED_TIMEOUT_S = 2.0  # s, how long a get for what the plant retains (start, end) waits for replies
PEER_GRACE_S = 5.0  # a service ends when a peer it needs has been gone this long (a restart may come back sooner)
INCOMPLETE_EXIT = 3  # the exit code of a run that is not complete (a service gone, the evaluator scoring a part)
PEER_GONE_EXIT = INCOMPLETE_EXIT  # a service that ended because a peer it needs was gone
MAX_HELD_REJECTIONS = 10_000  # Rejection messages a service holds until the evaluator is seen (bounded input)
# ms a service's open waits for its connect endpoints (zenoh's scouting delay, 500 by default) when it opens at once
# (``run_service(open_at_once=True)``): every service that opened before the others listened waited the whole 500 ms
# out, 0.5 s of each run's start-up. 0: the open connects to the endpoints that are up and returns; those that are not
# are retried in the background, and a peer that comes later connects to this one as it opens (a full mesh). The open
# then no longer waits for the connected peers' declarations either, so nothing may rely on them before their
# liveliness is seen: ``wait_for`` does, and :class:`Retained` waits for the plant before its get
OPEN_AT_ONCE_DELAY_MS = 0


def peer_gone(name: str, peer: str, gone_s: float) -> int:
    """Say that ``peer`` is gone and return the exit code to end with."""
    print(f"{name}: error: the {peer} is gone (no liveliness for {gone_s:.1f} s); ending, the run is incomplete",
          file=sys.stderr, flush=True)
    return PEER_GONE_EXIT


@dataclass
class Shell:
    """One service's connection to the system."""

    name: str
    args: argparse.Namespace
    cfg: RunConfig
    interrupts: Interrupts = field(default_factory=Interrupts)
    keys: Keys = field(init=False)
    session: zenoh.Session = field(init=False)
    bad: Counter = field(default_factory=Counter)  # dropped messages per key
    rejections: RejectionLimiter = field(default_factory=RejectionLimiter)  # ... per (key, reason), exactly
    #: where this service's Rejection messages go (default: published on <prefix>/rejected/<name>)
    on_rejection: Callable[[Rejection], None] | None = None
    #: a reporting service's Rejection messages held until the evaluator is seen alive (None: published at once): one
    #: sent before that may reach no subscriber, and the next report of its kind comes a second later at the soonest
    _held_rejections: list | None = None
    _evaluator_watch: PeerWatch | None = None  # (:meth:`watch`: a service that watches the evaluator releases them too)
    _subs: list = field(default_factory=list)
    _pubs: dict = field(default_factory=dict)
    _tokens: list = field(default_factory=list)
    _closing: threading.Event = field(default_factory=threading.Event)
    _traces: list = field(default_factory=list)
    #: the bench's start-up and end timeline (twinsync.diagnostics.startup_trace; a no-op unless
    # $TWINSYNC_STARTUP_TRACE is set)
    timeline: NoTimeline = field(default_factory=NoTimeline)
    #: open the session without waiting for connect endpoints that are not up yet (:data:`OPEN_AT_ONCE_DELAY_MS`)
    open_at_once: bool = False
    #: real time: the plan whose receive threads the first arrival raises (``realtime.evaluator_receive_priority``)
    _receive_plan: object = None

    def __post_init__(self) -> None:
        if self.name in REPORTING_SERVICES:
            self._held_rejections = []
        try:
            self.keys = Keys(self.cfg.namespace, self.cfg.plant_id)
        except ValueError as exc:
            raise BadInput(str(exc)) from None
        try:
            settings = SessionSettings.from_env(
                listen=list(self.args.listen), connect=list(self.args.connect),
                **({"config_file": self.args.zenoh_config} if self.args.zenoh_config else {}),
            )
            config = settings.to_config()
            _check_certificate_role(self.name, config)
        except (ValueError, OSError) as exc:
            raise BadInput(str(exc)) from None
        if (lease_ms := getattr(self.args, "lease_ms", None)) is not None:  # how soon peers notice this one silent
            config.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
        if self.open_at_once and settings.config_file is None:
            config.insert_json5("scouting/delay", str(OPEN_AT_ONCE_DELAY_MS))
        plan = self._schedule() if self.cfg.clock == "realtime" else None  # before the session: its threads inherit
        self.session = zenoh.open(config)  # the policy, the CPUs and the timer slack
        self.timeline.mark("session")
        if plan is not None:
            sys.setswitchinterval(REALTIME_SWITCH_INTERVAL_S)

    def _schedule(self):
        """Real time: apply this service's ``[realtime]`` scheduling (:mod:`twinsync.transport.scheduling`), or
        BadInput (exit 2); the plan applied."""
        from twinsync.transport.scheduling import SchedulingError, apply, plan_for

        plan = plan_for(self.name, self.cfg.realtime)
        try:
            apply(plan)
        except SchedulingError as exc:
            raise BadInput(str(exc)) from None
        if plan.privileged or plan.cpus or plan.nice:
            print(f"{self.name}: scheduling: {plan.describe()}", flush=True)
        if plan.receive_priority:
            self._receive_plan = plan
        return plan

    def _raise_receive_threads(self) -> None:
        """On the first arrival, in the callback thread: its receive threads at ``realtime.evaluator_receive_
        priority`` (:func:`twinsync.transport.scheduling.raise_receive_threads`); a refusal is one line, and it goes
        on."""
        from twinsync.transport.scheduling import SchedulingError, raise_receive_threads

        plan, self._receive_plan = self._receive_plan, None
        if plan is None:  # (another callback thread raised them)
            return
        try:
            raised = raise_receive_threads(plan)
            print(f"{self.name}: scheduling: receive threads ({', '.join(raised)}) SCHED_FIFO priority "
                  f"{plan.receive_priority}", flush=True)
        except SchedulingError as exc:
            print(f"{self.name}: warning: {exc}", file=sys.stderr, flush=True)

    # -- plumbing -------------------------------------------------------------------------------------
    def subscribe(self, key: str, maxsize: int = 4096, into: Inbox | queue.Queue | None = None,
                  wake: Inbox | queue.Queue | None = None) -> Inbox:
        """A bounded queue (:class:`~twinsync.transport.inbox.Inbox`) of (key, payload bytes, arrival ns) for ``key``
        (``into``: that queue, shared with another key's subscription: one queue, in arrival order). ``wake``:
        another queue, which gets a None after each item (unless it is full), so that a main loop blocked on it
        sees this key's item at once (e.g. the run's ``done`` while it waits for data: :func:`get` returns None,
        as on a timeout)."""
        q = Inbox(maxsize) if into is None else into
        closing = self._closing

        def on_sample(sample: zenoh.Sample) -> None:
            arrival_ns = time.time_ns()  # (first: the stamp is the receipt's, before any conversion)
            if self._receive_plan is not None:
                self._raise_receive_threads()
            item = (str(sample.key_expr), sample.payload.to_bytes(), arrival_ns)
            while not closing.is_set():
                try:
                    q.put(item, timeout=0.1)
                    break
                except queue.Full:
                    continue
            if wake is not None:
                try:
                    wake.put_nowait(None)
                except queue.Full:
                    pass  # the loop has items to take anyway

        # indirect, in real time too: zenoh-python's one callback thread runs it, fed by a channel from zenoh's receive
        # threads. A direct callback runs on a receive thread that Python does not know, so every call made and
        # destroyed a Python thread state to take the GIL: at 100 Hz it cost the evaluator a third of its CPU and
        # 0.07 ms of every arrival at a busy instant (bench_services.py --trace, side by side), the hop costs less
        handler = zenoh.handlers.Callback(on_sample, indirect=True)
        self._subs.append(self.session.declare_subscriber(key, handler))
        return q

    def serve(self, key: str, handler: Callable[[bytes], tuple[bool, bytes]]) -> None:
        """A queryable on ``key``: ``handler(payload)`` (b"" for a query without one) returns (ok, reply bytes),
        sent as a reply or as an error reply. It runs on a Zenoh thread: it must not block for long."""

        def on_query(query: zenoh.Query) -> None:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            try:
                ok, reply = handler(payload)
            except Exception as exc:  # noqa: BLE001 - a query never takes the service down
                ok, reply = False, json.dumps({"error": f"internal error: {exc}"}).encode()
            if ok:
                query.reply(key, reply)
            else:
                query.reply_err(reply)

        self._subs.append(self.session.declare_queryable(key, on_query))

    def watch(self, service: str) -> PeerWatch:
        """Follow ``service``'s liveliness token from now on (:class:`PeerWatch`)."""
        w = PeerWatch(service)

        def on_token(sample: zenoh.Sample) -> None:
            w.seen(sample.kind == zenoh.SampleKind.PUT)

        self._subs.append(self.session.liveliness().declare_subscriber(self.keys.alive(service), on_token,
                                                                       history=True))
        if service == "evaluator":
            self._evaluator_watch = w
        return w

    def publisher(self, key: str) -> zenoh.Publisher:
        """The lossless publisher of ``key`` (declared once), for a caller that puts encoded payloads itself."""
        pub = self._pubs.get(key)
        if pub is None:
            # real time: express (sent at once, never held back to fill a batch); lockstep: batched for throughput
            pub = self._pubs[key] = publisher_for(self.session, key, lossless=True,
                                                  express=self.cfg.clock == "realtime")
        return pub

    def publish(self, key: str, msg) -> None:
        self.publisher(key).put(encode(msg))

    def critical(self):
        """A section that a SIGINT/SIGTERM does not cut (the signal is raised as it ends)."""
        return self.interrupts.critical()

    def announce(self, service: str | None = None) -> None:
        """Declare this service (or the role it stands in for) alive, after its subscribers exist."""
        self._tokens.append(announce(self.session, self.keys, service or self.name))
        self.timeline.mark("announced")

    def wait_for(self, services: set[str]) -> None:
        try:
            wait_for(self.session, self.keys, services, self.args.ready_timeout)
        except MissingServices as exc:
            raise SystemExit(f"{self.name}: {exc}") from None
        self.timeline.mark("peers")
        if "evaluator" in services:  # its subscribers are declared before its token: what is sent now reaches it
            self._release_rejections()

    def wait_done(self, ctl: queue.Queue, timeout_s: float, evaluator: PeerWatch | None = None) -> bool:
        """Wait for the evaluator's ``control/done`` on ``ctl`` (so nothing is cut at close), at most
        ``timeout_s``, or (``evaluator`` watched) until its liveliness has been gone for ``--peer-grace`` s."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if evaluator is not None and (gone := evaluator.gone_for()) is not None and gone > self.args.peer_grace:
                print(f"{self.name}: no 'done': the evaluator is gone (no liveliness for {gone:.1f} s); the run is "
                      "incomplete", file=sys.stderr, flush=True)
                return False
            item = get(ctl)
            if item and (msg := self.decode(item[0], item[1], Control)) is not None and msg.kind == "done":
                self.timeline.mark("finished")
                return True
        print(f"{self.name}: no 'done' from the evaluator in {timeout_s:g} s; the run is incomplete", file=sys.stderr,
              flush=True)
        return False

    def retained(self, key: str, timeout_s: float = RETAINED_TIMEOUT_S) -> list[tuple[str, bytes, int]]:
        """What is retained on ``key`` (e.g. the plant's start, served on a queryable): the replies of one
        ``get``, as subscriber items (key, payload, arrival ns). Call it after subscribing to ``key``, so
        nothing is missed; an item may then come both ways (a service drops the second copy)."""
        out = []
        try:
            for reply in self.session.get(key, timeout=timeout_s):
                if reply.ok is not None:
                    out.append((str(reply.ok.key_expr), reply.ok.payload.to_bytes(), time.time_ns()))
        except zenoh.ZError as exc:
            print(f"{self.name}: warning: cannot get {key} ({exc})", file=sys.stderr, flush=True)
        return out

    def decode(self, key: str, payload: bytes, expected: type | None = None):
        """Decoded message, or None (counted, one-line warning) for a malformed one, another plant's, or a control
        message whose body is not its kind's (:func:`twinsync.wire.messages.control_body`) or whose kind is not its
        key's."""
        try:
            msg = decode(payload, expected)
        except WireError as exc:
            self.count_bad(key, Refusal("malformed", str(exc)))
            return None
        if getattr(msg, "plant", self.keys.plant) != self.keys.plant:
            self.count_bad(key, Refusal("other-plant", f"message for plant {msg.plant!r}, not {self.keys.plant!r}"))
            return None
        if type(msg) is Control:  # (the wire's classes have no subclasses; a Struct class's isinstance costs more)
            try:
                control_body(msg)
            except WireError as exc:
                self.count_bad(key, Refusal("bad-control", str(exc)))
                return None
            if key.startswith(f"{self.keys.prefix}/control/") and key.rsplit("/", 1)[1] != msg.kind:
                self.count_bad(key, Refusal("bad-control", f"a {msg.kind} control message on {key}"))
                return None
        return msg

    def decode_batch(self, key: str, payload: bytes, stream: str) -> Batch | None:
        """Lockstep: a :class:`~twinsync.wire.messages.Batch` envelope of ``stream`` (its items still raw: each is
        checked by :meth:`decode` on its own), or None (counted, as :meth:`decode` does) for a malformed one, another
        plant's or another stream's."""
        try:
            batch = decode_batch(payload)
        except WireError as exc:
            self.count_bad(key, Refusal("malformed", str(exc)))
            return None
        if batch.plant != self.keys.plant:
            self.count_bad(key, Refusal("other-plant", f"batch for plant {excerpt(batch.plant, 32)!r}, not "
                                                       f"{self.keys.plant!r}"))
            return None
        if batch.stream != stream:
            self.count_bad(key, Refusal("malformed", f"a {batch.stream} batch on {key}"))
            return None
        return batch

    def decode_items(self, key: str, batch: Batch, expected: type) -> list[tuple[bytes, Any]]:
        """The items of a batch (:meth:`decode_batch`) that :meth:`decode` takes, as (bytes, message), in order;
        each bad one counted as :meth:`decode` counts it. Decoded together first (one check for the lot: the
        common case); any item refused, each on its own."""
        payloads = [bytes(raw) for raw in batch.items]
        plant = self.keys.plant
        try:
            msgs = decode_many(payloads, expected)
        except WireError:
            msgs = None
        if msgs is not None and all(m.plant == plant for m in msgs):
            return list(zip(payloads, msgs, strict=True))
        return [(p, m) for p in payloads if (m := self.decode(key, p, expected)) is not None]

    def check_start(self, key: str, body: object) -> bool:
        """A run's start message: True if it carries this service's configuration; a start with another
        configuration is refused (BadInput: this service must not take part); a malformed one is counted."""
        theirs = body.get("config") if isinstance(body, dict) else None
        if (why := start_problem(body)) is not None:
            self.count_bad(key, Refusal("bad-start", why))
            return False
        if not isinstance(theirs, dict):
            self.count_bad(key, Refusal("bad-start", "start message without a configuration"))
            return False
        try:
            other = RunConfig.from_dict(theirs)
        except ConfigError as exc:
            self.count_bad(key, Refusal("bad-start", f"start message with a bad configuration ({exc})"))
            return False
        # (the scheduling is each host's own: [realtime] may differ, it changes no number)
        diffs = [d for d in self.cfg.differences(other) if not d.startswith("realtime.")]
        if diffs:
            more = f" (and {len(diffs) - 1} more)" if len(diffs) > 1 else ""
            raise BadInput(f"my configuration differs from the run's: {diffs[0]}{more}; refusing to take part")
        self.timeline.mark("start")
        return True

    def count_bad(self, key: str, why: str, k: int | None = None) -> None:
        """Count a dropped message by key and reason (:func:`twinsync.nodes.rejections.reason_of`: a
        :class:`~twinsync.limits.Refusal`'s code, else the text without its numbers); the first three of each,
        and every thousandth, get a one-line warning; the first few, then one a second with the count, are told
        the evaluator (:class:`~twinsync.wire.messages.Rejection`, logged on ``/rejected``)."""
        key, reason, n, send = self.rejections.count(key, reason_of(why), time.monotonic())
        self.bad[key] += 1
        if n <= 3 or n % 1000 == 0:
            print(f"warning: dropped bad message #{self.bad[key]} on {key}: {excerpt(why, 300)}", file=sys.stderr,
                  flush=True)
        if send:
            k = getattr(why, "k", None) if k is None else k
            if k is not None and not -(2**63) <= k < 2**63:
                k = None
            self.reject(Rejection(self.keys.plant, self.name, key, reason, excerpt(why), k, n))

    def reject(self, msg: Rejection) -> None:
        """Tell the evaluator of a rejection (or hand it to :attr:`on_rejection`); never fails the service."""
        if self.on_rejection is not None:
            self.on_rejection(msg)
            return
        if self._held_rejections is not None:  # the evaluator not seen yet
            if self._evaluator_watch is None or not self._evaluator_watch.alive():
                if len(self._held_rejections) < MAX_HELD_REJECTIONS:  # (a later report of its kind has the count)
                    self._held_rejections.append(msg)
                return
            self._release_rejections()
        self._publish_rejection(msg)

    def _publish_rejection(self, msg: Rejection) -> None:
        try:
            self.publish(self.keys.rejected(self.name), msg)
        except (zenoh.ZError, ValueError) as exc:  # the session is closing, or a value we could not encode
            print(f"warning: could not publish a rejection ({excerpt(exc, 200)})", file=sys.stderr, flush=True)

    def _release_rejections(self) -> None:
        """Publish the rejections held until now, and the next ones at once."""
        held, self._held_rejections = self._held_rejections, None
        for msg in held or ():
            self._publish_rejection(msg)

    def stop_receiving(self) -> None:
        """The subscriber callbacks drop what arrives from now on: a service that no longer reads its queues must
        not block on them (the evaluator's ``done`` reaches its own ``<prefix>/**`` subscriber: with a queue full
        of a flood, that put would block for ever)."""
        self._closing.set()

    def realtime_settled(self) -> None:
        """Real time, once set up (before the run's loop): what start-up allocated is frozen out of the cyclic
        collector (``gc.freeze``) and young collections are rarer, so the collector's passes -- a full one over the
        start-up heap takes milliseconds -- do not make ticks late; reference counting still frees what a tick
        allocates (its messages hold no cycles). Nothing in lockstep."""
        if self.cfg.clock != "realtime":
            return
        gc.collect()
        gc.freeze()
        _, gen1, gen2 = gc.get_threshold()
        gc.set_threshold(GC_GEN0_REALTIME, gen1, gen2)

    def stage_trace(self, fields: tuple[str, ...], name: str | None = None) -> StageTrace | None:
        """A bench-only trace of this service's real-time stages (:mod:`twinsync.diagnostics.stage_trace`; None unless
        ``$TWINSYNC_TRACE`` is set), written when the shell closes; ``name``: a second trace's (default the
        service's)."""
        trace = stage_trace(name or self.name, fields)
        if trace is not None:
            self._traces.append(trace)
        return trace

    def close(self) -> None:
        self._release_rejections()  # (a service that never waited for the evaluator: what it holds, sent now)
        self._closing.set()
        for trace in self._traces:
            try:
                trace.close()
            except OSError as exc:
                print(f"{self.name}: warning: cannot write the stage trace ({exc})", file=sys.stderr, flush=True)
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:  # noqa: BLE001 - closing anyway
                pass
        self._tokens.clear()
        self.session.close()
        self.timeline.mark("closed")
        self.timeline.close()


def _check_certificate_role(service: str, config: zenoh.Config) -> None:
    """A TLS client certificate in the configuration must be this service's role's (ValueError naming it): with
    another role's, the secure router would drop the service's puts and the run would wait for them."""
    from twinsync.transport.deploy import certificate_role, role_problem

    path = json.loads(config.get_json("transport/link/tls/connect_certificate"))
    if path:
        if (why := role_problem(service, certificate_role(path))) is not None:
            raise ValueError(f"the certificate {path} {why}")


class Retained:
    """A service's control queue with what the plant retains in front of it: the replies of one ``get`` on
    ``key`` (made now, after the subscription exists, once the plant is alive) come first from :meth:`next`, then
    the queue. The same message may come both ways: :meth:`take` remembers what was acted on, :meth:`taken_again`
    recognises it."""

    def __init__(self, sh: Shell, q: queue.Queue, key: str) -> None:
        self.q = q
        # the plant serves what it retains; its queryables are declared before its token, so once it is seen alive
        # the get reaches them (a session that opened at once may not know a peer's declarations before)
        sh.wait_for({"plant"})
        self._first = sh.retained(key)
        self._retained_ids = {id(item) for item in self._first}
        self._taken: set[bytes] = set()

    def next(self):
        """The next control item (key, payload, arrival ns), or None if there is none now."""
        return self._first.pop(0) if self._first else get(self.q, 0)

    def joined_late(self, item, body: dict) -> bool:
        """The start ``item`` says this service joined the run under way (a restart): it came from the get, and
        it was published more than LATE_JOIN_S before now -- a service that was there at the start may get the
        start by the get too (it races the put), but only moments after it was sent."""
        t0 = body.get("t0_ns")
        return self.was_retained(item) and type(t0) is int and time.time_ns() - t0 > LATE_JOIN_S * 1e9

    def was_retained(self, item) -> bool:
        """``item`` came from the get (the run was already under way when this service joined)."""
        return id(item) in self._retained_ids

    def take(self, payload: bytes) -> None:
        self._taken.add(payload)

    def taken_again(self, payload: bytes) -> bool:
        """A second copy of a message already acted on (the get's and the subscription's)."""
        return payload in self._taken


def load_model(path: str | None, cfg: RunConfig, who: str) -> IdentifiedModel:
    """The model file given, or (none given) the one identified for ``cfg`` (from the model cache)."""
    if path:
        try:
            return IdentifiedModel.load(path)
        except ValueError as exc:
            raise BadInput(str(exc)) from None
    from twinsync.studies.model_cache import cached_model

    model, _, _ = cached_model(cfg, lambda: print(f"{who}: no --model, identifying one (seed {cfg.seed})",
                                                  flush=True))
    return model


def get(q: queue.Queue, timeout: float = 0.1):
    """Next item of a subscriber queue, or None after ``timeout`` (s)."""
    try:
        return q.get(timeout=timeout)
    except queue.Empty:
        return None


def arrivals_until(q: queue.Queue, due_ns: int) -> Iterator:
    """The items of a subscriber queue that arrive until ``due_ns`` (Unix ns: a tick's due time), then those
    already queued: what a real-time tick takes in before it steps."""
    while True:
        wait = (due_ns - time.time_ns()) / 1e9
        item = get(q, wait) if wait > 0 else get_nowait(q)
        if item is None:
            if wait <= 0:
                return
            continue
        yield item


def queued_at(q: queue.Queue, due_ns: int) -> Iterator:
    """The items of a subscriber queue queued at ``due_ns`` (Unix ns: a tick's due time), then those queued while
    they are taken: the same items as :func:`arrivals_until` takes, but it sleeps until the due time instead of
    waking for each arrival (the twin's tick: a frame is only counted at the tick, and a wake-up at each arrival
    costs a CPU at the instant the proxy's other receivers need one)."""
    if (wait_ns := due_ns - time.time_ns()) > 0:
        time.sleep(wait_ns / 1e9)
    while (item := get_nowait(q)) is not None:
        yield item


def get_until(q: queue.Queue, due_ns: int | None, timeout_s: float = 0.1):
    """The next item of a subscriber queue, or None at ``due_ns`` (Unix ns; None: after ``timeout_s``), whichever
    comes first, at the due time and not a wake-up later: it blocks until SPIN_LEAD_NS before the due time, then
    polls the queue and the clock (the proxy's release of a held packet)."""
    if due_ns is None:
        return get(q, timeout_s)
    wait_ns = due_ns - SPIN_LEAD_NS - time.time_ns()
    if wait_ns > 0:
        item = get(q, min(timeout_s, wait_ns / 1e9))
        if item is not None or time.time_ns() < due_ns - SPIN_LEAD_NS:
            return item
    # a busy poll without a system call: time.sleep(0) sleeps ~50 µs (timer slack), sched_yield gives the core away
    # for a time slice on a busy host; the interpreter still hands the GIL to a callback every switch interval
    while (item := get_nowait(q)) is None and time.time_ns() < due_ns:
        pass
    return item


def finish_run(sh: Shell, log, result: dict, path) -> None:
    """The evaluator's end of a run: the result into the log's summary, then ``done`` to the others (after it
    stops receiving: its own ``done`` must not wait behind its full queue)."""
    with sh.critical():
        log.add_metadata("summary", {"json": json.dumps(result)})
    sh.stop_receiving()
    sh.publish(sh.keys.control("done"), Control(sh.keys.plant, "done", {"log": str(path)}))
    sh.timeline.mark("finished")


def get_nowait(q: queue.Queue):
    try:
        return q.get_nowait()
    except queue.Empty:
        return None


def run_service(name: str, parser: argparse.ArgumentParser, body, argv: list[str] | None = None, *,
                open_at_once: bool = False) -> int:
    """Parse flags, open the shell, run ``body(shell)``; close everything on any exit path. ``open_at_once``: the
    session's open does not wait for peers (:data:`OPEN_AT_ONCE_DELAY_MS`)."""
    timeline = startup_timeline(name)
    timeline.mark("python", _services.PYTHON_UP_NS)  # (read now: a forked service sets its own)
    timeline.mark("imported")
    args = parser.parse_args(argv)
    try:
        cfg = config_from_args(args)
    except ConfigError as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        return 2
    timeline.mark("configured")
    interrupts = Interrupts()
    interrupts.install()
    try:
        shell = Shell(name, args, cfg, interrupts, timeline=timeline, open_at_once=open_at_once)
    except Shutdown:
        return 143
    except BadInput as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        return 2
    except zenoh.ZError as exc:  # a router that is down, a certificate it refuses: the set-up is wrong
        why = str(exc).split(" at /")[0].strip()
        hint = (" (is the router up, and is this service's certificate one of the run's?)"
                if args.zenoh_config else "")
        print(f"{name}: error: cannot open a zenoh session: {why}{hint}", file=sys.stderr)
        return 2
    try:
        return int(_profiled(name, body, shell) or 0)
    except BadInput as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        return 2
    except Shutdown as sig:
        print(f"{name}: {sig}, shutting down", file=sys.stderr, flush=True)
        return 0
    finally:
        interrupts.ignore()
        shell.timeline.mark("returned")
        shell.close()
        if shell.bad:
            print(f"{name}: dropped bad messages: {dict(shell.bad)}", file=sys.stderr, flush=True)


def exit_service(code: int) -> NoReturn:
    """End a service's process (``python -m``) with ``code``, after :func:`run_service` closed its session and
    finished its files: the heap is frozen first (``gc.freeze``), so the interpreter's exit does not walk it with the
    collector again (~30 ms of CPU a service, four at once at a run's end; its exit then takes ~8 ms); the exit is
    otherwise the usual one (atexit, threads joined, streams flushed, objects freed by reference counting)."""
    gc.freeze()
    sys.exit(code)


def _profiled(name: str, body, shell: Shell):
    """``body(shell)``; benchmarking aids, off by default: under cProfile if ``$TWINSYNC_PROFILE`` names a directory
    (written to <dir>/<name>.prof: ``python -m pstats`` reads it), and with ``$TWINSYNC_CPU`` a directory, the
    process's CPU seconds (user + system, every thread) spent in the body written to <dir>/<name>.cpu.json."""
    import os

    profile_dir, cpu_dir = os.environ.get("TWINSYNC_PROFILE"), os.environ.get("TWINSYNC_CPU")
    if not profile_dir and not cpu_dir:
        return body(shell)
    import cProfile
    import resource

    def cpu_s() -> float:
        r = resource.getrusage(resource.RUSAGE_SELF)
        return r.ru_utime + r.ru_stime

    prof = cProfile.Profile() if profile_dir else None
    cpu0 = cpu_s()
    try:
        return prof.runcall(body, shell) if prof is not None else body(shell)
    finally:
        if prof is not None:
            prof.dump_stats(os.path.join(profile_dir, f"{name}.prof"))
        if cpu_dir:
            with open(os.path.join(cpu_dir, f"{name}.cpu.json"), "w") as f:
                json.dump({"cpu_s": cpu_s() - cpu0}, f)


class ServiceParser(argparse.ArgumentParser):
    """Bad flags: one line and exit code 2."""

    def error(self, message: str):
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(2)
