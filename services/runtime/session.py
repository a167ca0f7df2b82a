"""A service's Zenoh session and its keys: opened with the service's settings (endpoints, its certificate's role,
the lease, real-time scheduling that the session's threads inherit), bounded subscriber queues, queryables, lossless
publishers and gets of what the plant retains; and the reads of a subscriber queue that the services' loops use.

A subscriber callback puts (key, payload, arrival ns) on a bounded inbox (``twinsync.transport.inbox``); when it is
full the callback blocks, which blocks Zenoh's reader and (with reliable + BLOCK publishers) the sender:
backpressure, not drops. The main thread consumes with timeouts, so a signal is handled promptly; the session is
closed in ``finally`` (a callback subscriber left open hangs the interpreter at exit).
"""

from __future__ import annotations

import argparse
import json
import queue
import sys
import threading
import time
from collections.abc import Callable, Iterator

import zenoh

from twinsync.config import RunConfig
from twinsync.diagnostics.hooks import BenchHooks
from twinsync.services.runtime.shutdown import BadInput
from twinsync.transport.inbox import Inbox
from twinsync.transport.zenoh_session import SessionSettings, publisher_for
from twinsync.wire.messages import Keys, encode

__all__ = ["OPEN_AT_ONCE_DELAY_MS", "RETAINED_TIMEOUT_S", "SPIN_LEAD_NS", "ServiceSession", "arrivals_until", "get",
           "get_nowait", "get_until", "queued_at"]

REALTIME_SWITCH_INTERVAL_S = 1e-4  # s: in real time a Zenoh callback waits at most about this for the GIL (Python's
# default 5 ms delayed the evaluator's receipt of a packet behind its own MCAP writing by up to that much)
SPIN_LEAD_NS = 100_000  # ns: real time, the proxy's wait for a packet's due time blocks until this long before it,
# then polls the clock (a timed wait on a lock wakes ~0.1 ms late: measured 90 µs median at load 4; the poll then ends
# ~1 µs after the due time). Only the proxy: its release time is the link's arrival time; the plant and the twin have
# half a period of tolerance and sleep
RETAINED_TIMEOUT_S = 2.0  # s, how long a get for what the plant retains (start, end) waits for replies
# ms a service's open waits for its connect endpoints (zenoh's scouting delay, 500 by default) when it opens at once
# (``run_service(open_at_once=True)``): every service that opened before the others listened waited the whole 500 ms
# out, 0.5 s of each run's start-up. 0: the open connects to the endpoints that are up and returns; those that are not
# are retried in the background, and a peer that comes later connects to this one as it opens (a full mesh). The open
# then no longer waits for the connected peers' declarations either, so nothing may rely on them before their
# liveliness is seen: ``wait_for`` does, and :class:`~twinsync.services.runtime.peers.Retained` waits for the plant
# before its get
OPEN_AT_ONCE_DELAY_MS = 0


class ServiceSession:
    """One service's open Zenoh session, its keys (``<namespace>/<plant>/...``) and what it declared on it, undeclared
    at :meth:`close`."""

    def __init__(self, name: str, args: argparse.Namespace, cfg: RunConfig, hooks: BenchHooks,
                 open_at_once: bool = False) -> None:
        self.name = name
        self.cfg = cfg
        try:
            self.keys = Keys(cfg.namespace, cfg.plant_id)
        except ValueError as exc:
            raise BadInput(str(exc)) from None
        #: set once the subscriber callbacks drop what arrives (:meth:`stop_receiving`)
        self.closing = threading.Event()
        self._declared: list = []  # subscribers and queryables (undeclared at close)
        self._tokens: list = []  # liveliness tokens (dropped at close, after the subscribers)
        self._pubs: dict[str, zenoh.Publisher] = {}
        #: real time: the plan whose receive threads the first arrival raises (``realtime.evaluator_receive_priority``)
        self._receive_plan = None
        try:
            settings = SessionSettings.from_env(
                listen=list(args.listen), connect=list(args.connect),
                **({"config_file": args.zenoh_config} if args.zenoh_config else {}),
            )
            config = settings.to_config()
            _check_certificate_role(name, config)
        except (ValueError, OSError) as exc:
            raise BadInput(str(exc)) from None
        if (lease_ms := getattr(args, "lease_ms", None)) is not None:  # how soon peers notice this one silent
            config.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
        if open_at_once and settings.config_file is None:
            config.insert_json5("scouting/delay", str(OPEN_AT_ONCE_DELAY_MS))
        plan = self._schedule() if cfg.clock == "realtime" else None  # before the session: its threads inherit
        self.session = zenoh.open(config)  # the policy, the CPUs and the timer slack
        hooks.mark("session")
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

    def subscribe(self, key: str, maxsize: int = 4096, into: Inbox | queue.Queue | None = None,
                  wake: Inbox | queue.Queue | None = None) -> Inbox:
        """A bounded queue (:class:`~twinsync.transport.inbox.Inbox`) of (key, payload bytes, arrival ns) for ``key``
        (``into``: that queue, shared with another key's subscription: one queue, in arrival order). ``wake``:
        another queue, which gets a None after each item (unless it is full), so that a main loop blocked on it
        sees this key's item at once (e.g. the run's ``done`` while it waits for data: :func:`get` returns None,
        as on a timeout)."""
        q = Inbox(maxsize) if into is None else into
        closing = self.closing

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
        self._declared.append(self.session.declare_subscriber(key, handler))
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

        self._declared.append(self.session.declare_queryable(key, on_query))

    def keep(self, declaration) -> None:
        """Undeclare ``declaration`` (e.g. a liveliness subscriber) at :meth:`close`."""
        self._declared.append(declaration)

    def keep_token(self, token) -> None:
        """Hold a liveliness token until :meth:`close` (after the subscribers are undeclared)."""
        self._tokens.append(token)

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

    def stop_receiving(self) -> None:
        """The subscriber callbacks drop what arrives from now on: a service that no longer reads its queues must
        not block on them (the evaluator's ``done`` reaches its own ``<prefix>/**`` subscriber: with a queue full
        of a flood, that put would block for ever)."""
        self.closing.set()

    def close(self) -> None:
        """Undeclare everything, drop the tokens, close the session."""
        self.closing.set()
        for declaration in self._declared:
            try:
                declaration.undeclare()
            except Exception:  # noqa: BLE001 - closing anyway
                pass
        self._tokens.clear()
        self.session.close()


def _check_certificate_role(service: str, config: zenoh.Config) -> None:
    """A TLS client certificate in the configuration must be this service's role's (ValueError naming it): with
    another role's, the secure router would drop the service's puts and the run would wait for them."""
    from twinsync.transport.deploy import certificate_role, role_problem

    path = json.loads(config.get_json("transport/link/tls/connect_certificate"))
    if path:
        if (why := role_problem(service, certificate_role(path))) is not None:
            raise ValueError(f"the certificate {path} {why}")


def get(q: queue.Queue, timeout: float = 0.1):
    """Next item of a subscriber queue, or None after ``timeout`` (s)."""
    try:
        return q.get(timeout=timeout)
    except queue.Empty:
        return None


def get_nowait(q: queue.Queue):
    try:
        return q.get_nowait()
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
