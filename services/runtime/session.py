"""A service's Zenoh session and its keys: opened with the service's settings (endpoints, its certificate's role,
the lease, real-time scheduling that the session's threads inherit), bounded subscriber queues, queryables, lossless
publishers and gets of what the plant retains; and the reads of a subscriber queue that the services' loops use.

Every message is authenticated (:mod:`twinsync.wire.auth`, with the run secret of ``--secret FILE``; none with
``--insecure``): a put carries the run id and its MAC in its attachment (a :class:`SignedPublisher`), and the
subscriber callback checks it before anything else looks at the message -- a bad or missing MAC, another run's id:
refused, never queued, counted per key and reason (:class:`RefusedTally`; the consumer's thread hands the counts to
the rejection reports as it reads its queue). So are the queries and replies of the run's queryables (the plant's
retained start and end, the proxy's link control): an unauthenticated query gets an error reply, a reply that is not
the run's is dropped.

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
from twinsync.errors import SecretError
from twinsync.limits import Refusal
from twinsync.services.runtime.shutdown import BadInput
from twinsync.transport.inbox import Inbox
from twinsync.transport.zenoh_session import SessionSettings, publisher_for
from twinsync.wire.auth import RunAuth
from twinsync.wire.messages import Keys, encode

__all__ = ["OPEN_AT_ONCE_DELAY_MS", "RETAINED_TIMEOUT_S", "SPIN_LEAD_NS", "RefusedTally", "ServiceSession",
           "SignedPublisher", "arrivals_until", "get", "get_nowait", "get_until", "queued_at", "run_auth"]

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
MAX_REFUSED_PAIRS = 256  # (key, reason) pairs a RefusedTally holds between two takes; more keys fold into one


def run_auth(args: argparse.Namespace) -> RunAuth | None:
    """The run's message authentication from ``--secret FILE``, or None with ``--insecure`` (nothing tagged, nothing
    checked); BadInput (one line) for neither, both, a secret file that cannot be used, or a ``--run-id`` that is
    not the secret's run (:func:`twinsync.wire.run_start.run_id_for`)."""
    path, insecure = getattr(args, "secret", None), getattr(args, "insecure", False)
    if path and insecure:
        raise BadInput("give --secret FILE or --insecure, not both")
    if insecure:
        return None
    if not path:
        raise BadInput("no run secret: give --secret FILE (`twinsync up` writes one for each run; `twinsync secret "
                       "FILE` makes one), or --insecure to run without message authentication")
    try:
        auth = RunAuth.from_file(path)
    except SecretError as exc:
        raise BadInput(str(exc)) from None
    run_id = getattr(args, "run_id", None)
    if run_id is not None and not auth.run_id.startswith(run_id):
        raise BadInput(f"--run-id {run_id} is not the run of --secret {path} (its run is {auth.run_id[:len(run_id)]})")
    return auth


class SignedPublisher:
    """A publisher whose every put carries the run's MAC of its payload in the attachment
    (:meth:`twinsync.wire.auth.RunAuth.signer`); ``put(payload)`` as a ``zenoh.Publisher``'s."""

    __slots__ = ("_put", "_sign", "publisher")

    def __init__(self, publisher: zenoh.Publisher, sign: Callable[[bytes], bytes]) -> None:
        self.publisher = publisher
        self._put, self._sign = publisher.put, sign

    def put(self, payload: bytes) -> None:
        self._put(payload, attachment=self._sign(payload))


class _Mark:
    """A subscriber queue's sign that its tally holds refusals: taken by :func:`get` / :func:`get_nowait`, which
    hand them on (:meth:`RefusedTally.take`) and go on to the next item."""

    __slots__ = ("qid", "tally")

    def __init__(self, tally: RefusedTally, qid: int) -> None:
        self.tally, self.qid = tally, qid

    def taken(self) -> None:
        self.tally.unmark(self.qid)
        self.tally.take()


class RefusedTally:
    """What a session refused before anything else looked at it (a bad MAC, another run's), counted exactly per
    (key, reason) from any thread, until :meth:`take` hands the counts to ``sink`` on the consumer's thread (the
    rejection reports are not thread-safe): a refusal on a subscription puts one mark in its queue while none is
    pending there, which the queue's reader takes; a refusal elsewhere (a query, a reply) marks the session's first
    queue. At most :data:`MAX_REFUSED_PAIRS` pairs between two takes (the others counted under the last one).
    ``closing``: once set, a mark no longer waits for room in a full queue."""

    def __init__(self, closing: threading.Event) -> None:
        self.closing = closing
        #: the queue marked for a refusal that is not a subscription's (the session's first subscriber queue)
        self.default_queue: Inbox | queue.Queue | None = None
        self._lock = threading.Lock()
        self._counts: dict[tuple[str, str], list] = {}  # (key, reason) -> [the first refusal, count]
        self._marked: set[int] = set()  # ids of the queues with a mark in them
        self._marks: dict[int, _Mark] = {}
        #: where the counts go: sink(key, refusal, count) (the shell's rejection reports)
        self.sink: Callable[[str, Refusal, int], None] | None = None

    def add(self, key: str, why: Refusal, q: Inbox | queue.Queue | None = None) -> None:
        """Count one refusal (any thread); ``q``: the queue whose reader hands it on (default :attr:`default_queue`;
        a mark put there unless one is pending; the put waits for room as an item's does)."""
        pair = (key, why.code)
        q = self.default_queue if q is None else q
        with self._lock:
            if (entry := self._counts.get(pair)) is not None:
                entry[1] += 1
            else:
                if len(self._counts) >= MAX_REFUSED_PAIRS:
                    pair = next(reversed(self._counts))
                    self._counts[pair][1] += 1
                else:
                    self._counts[pair] = [why, 1]
            if q is None or id(q) in self._marked:
                return
            self._marked.add(id(q))
            mark = self._marks.get(id(q)) or self._marks.setdefault(id(q), _Mark(self, id(q)))
        while not self.closing.is_set():
            try:
                q.put(mark, timeout=0.1)
                return
            except queue.Full:
                continue

    def unmark(self, qid: int) -> None:
        with self._lock:
            self._marked.discard(qid)

    def take(self) -> None:
        """Hand every count on to ``sink`` (the consumer's thread); kept if there is no sink yet."""
        if self.sink is None:
            return
        with self._lock:
            counts, self._counts = self._counts, {}
        for (key, _), (why, n) in counts.items():
            self.sink(key, why, n)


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
        #: the run's message authentication (None: ``--insecure``)
        self.auth = run_auth(args)
        #: what was refused unauthenticated, until the consumer's thread takes it (:class:`RefusedTally`)
        self.refused = RefusedTally(self.closing)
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
                  wake: Inbox | queue.Queue | None = None, keep: Callable[[str], bool] | None = None) -> Inbox:
        """A bounded queue (:class:`~twinsync.transport.inbox.Inbox`) of (key, payload bytes, arrival ns) for ``key``
        (``into``: that queue, shared with another key's subscription: one queue, in arrival order). ``wake``:
        another queue, which gets a None after each item (unless it is full), so that a main loop blocked on it
        sees this key's item at once (e.g. the run's ``done`` while it waits for data: :func:`get` returns None,
        as on a timeout). ``keep(key)``: whether a sample's key is one to take at all (else passed over before its
        MAC is checked: another run's in a namespace shared with it)."""
        q = Inbox(maxsize) if into is None else into
        closing, accept = self.closing, self.accept
        if self.refused.default_queue is None:
            self.refused.default_queue = q

        def on_sample(sample: zenoh.Sample) -> None:
            arrival_ns = time.time_ns()  # (first: the stamp is the receipt's, before any conversion)
            if self._receive_plan is not None:
                self._raise_receive_threads()
            if keep is not None and not keep(str(sample.key_expr)):
                return
            if (item := accept(sample, arrival_ns, q)) is None:
                return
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

    def accept(self, sample: zenoh.Sample, arrival_ns: int, q: Inbox | queue.Queue | None = None) -> tuple | None:
        """A subscriber's sample as an item (key, payload bytes, arrival ns), or None: refused unauthenticated
        (counted, :class:`RefusedTally`; ``q``: the queue whose reader hands the count on)."""
        key, payload = str(sample.key_expr), sample.payload.to_bytes()
        if self.auth is not None and self._refused(key, payload, sample.attachment, q) is not None:
            return None
        return key, payload, arrival_ns

    def query_problem(self, query: zenoh.Query, payload: bytes) -> Refusal | None:
        """Why a query (its ``payload``, b"" for none) is not the run's (counted), or None."""
        return None if self.auth is None else self._refused(str(query.key_expr), payload, query.attachment)

    def _refused(self, key: str, payload: bytes, attachment: zenoh.ZBytes | None,
                 q: Inbox | queue.Queue | None = None) -> Refusal | None:
        """The check of a message's MAC (:meth:`twinsync.wire.auth.RunAuth.check`): its refusal, counted (``q``:
        :meth:`RefusedTally.add`'s), or None."""
        why = self.auth.check(key, payload, None if attachment is None else attachment.to_bytes())
        if why is not None:
            self.refused.add(key, why, q)
        return why

    def reply(self, query: zenoh.Query, key: str, payload: bytes) -> None:
        """Reply ``payload`` on ``key`` to ``query``, with the run's MAC."""
        if self.auth is None:
            query.reply(key, payload)
        else:
            query.reply(key, payload, attachment=self.auth.tag(key, payload))

    def query(self, key: str, payload: bytes | None = None, timeout_s: float = RETAINED_TIMEOUT_S):
        """A ``get`` on ``key`` with the run's MAC of ``payload`` (none: of b""); its replies, each to be read
        through :meth:`verified`."""
        att = None if self.auth is None else self.auth.tag(key, payload or b"")
        return self.session.get(key, payload=payload, attachment=att, timeout=timeout_s)

    def reply_error(self, query: zenoh.Query, payload: bytes) -> None:
        """An error reply ``payload`` (JSON) to ``query``, with the run's MAC (:func:`error_encoding`)."""
        query.reply_err(payload, encoding=error_encoding(self.auth, str(query.key_expr), payload))

    def error_verified(self, key: str, reply: zenoh.Reply) -> bool:
        """Whether an error reply to a get on ``key`` is the run's (:func:`error_problem`; if not, counted)."""
        why = error_problem(self.auth, key, reply.err)
        if why is not None:
            self.refused.add(key, why)
        return why is None

    def verified(self, reply: zenoh.Reply) -> bytes | None:
        """A good reply's payload if it is the run's (else counted and None); None for an error reply."""
        if reply.ok is None:
            return None
        sample = reply.ok
        payload = sample.payload.to_bytes()
        if self.auth is not None and self._refused(str(sample.key_expr), payload, sample.attachment) is not None:
            return None
        return payload

    def serve(self, key: str, handler: Callable[[bytes], tuple[bool, bytes]]) -> None:
        """A queryable on ``key``: ``handler(payload)`` (b"" for a query without one) returns (ok, reply bytes),
        sent as a reply (with the run's MAC) or as an error reply. A query that is not the run's gets an error reply
        (counted). It runs on a Zenoh thread: it must not block for long."""

        def on_query(query: zenoh.Query) -> None:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            if (why := self.query_problem(query, payload)) is not None:
                self.reply_error(query, json.dumps({"error": f"refused ({why.code}): {why}"}).encode())
                return
            try:
                ok, reply = handler(payload)
            except Exception as exc:  # noqa: BLE001 - a query never takes the service down
                ok, reply = False, json.dumps({"error": f"internal error: {exc}"}).encode()
            if ok:
                self.reply(query, key, reply)
            else:
                self.reply_error(query, reply)

        self._declared.append(self.session.declare_queryable(key, on_query))

    def keep(self, declaration) -> None:
        """Undeclare ``declaration`` (e.g. a liveliness subscriber) at :meth:`close`."""
        self._declared.append(declaration)

    def keep_token(self, token) -> None:
        """Hold a liveliness token until :meth:`close` (after the subscribers are undeclared)."""
        self._tokens.append(token)

    def publisher(self, key: str) -> zenoh.Publisher | SignedPublisher:
        """The lossless publisher of ``key`` (declared once, its puts signed), for a caller that puts encoded
        payloads itself."""
        pub = self._pubs.get(key)
        if pub is None:
            # real time: express (sent at once, never held back to fill a batch); lockstep: batched for throughput
            pub = self._pubs[key] = self.signed(publisher_for(self.session, key, lossless=True,
                                                              express=self.cfg.clock == "realtime"), key)
        return pub

    def tagger(self, key: str) -> Callable[[bytes], bytes | None]:
        """The attachment of a payload put on ``key`` (None with ``--insecure``), for a caller that puts prepared
        payloads on the publisher itself (``put(payload, attachment=tag)``)."""
        return (lambda _payload: None) if self.auth is None else self.auth.signer(key)

    def signed(self, publisher: zenoh.Publisher, key: str) -> zenoh.Publisher | SignedPublisher:
        """``publisher`` (of ``key``) with its puts carrying the run's MAC (as it is with ``--insecure``)."""
        return publisher if self.auth is None else SignedPublisher(publisher, self.auth.signer(key))

    def publish(self, key: str, msg) -> None:
        self.publisher(key).put(encode(msg))

    def retained(self, key: str, timeout_s: float = RETAINED_TIMEOUT_S) -> list[tuple[str, bytes, int]]:
        """What is retained on ``key`` (e.g. the plant's start, served on a queryable): the replies of one
        ``get``, as subscriber items (key, payload, arrival ns). Call it after subscribing to ``key``, so
        nothing is missed; an item may then come both ways (a service drops the second copy)."""
        out = []
        try:
            for reply in self.query(key, timeout_s=timeout_s):
                if (payload := self.verified(reply)) is not None:
                    out.append((str(reply.ok.key_expr), payload, time.time_ns()))
        except zenoh.ZError as exc:
            print(f"{self.name}: warning: cannot get {key} ({exc})", file=sys.stderr, flush=True)
        self.refused.take()  # (this thread reads the queues: a forged reply counted now)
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


def error_encoding(auth: RunAuth | None, key: str, payload: bytes) -> zenoh.Encoding:
    """The encoding of an error reply ``payload`` to a query on ``key``: JSON, with the run's MAC (the attachment's
    bytes, :meth:`twinsync.wire.auth.RunAuth.tag`, as hex) as its schema -- an error reply has no attachment (none
    with ``--insecure``)."""
    plain = zenoh.Encoding.APPLICATION_JSON
    return plain if auth is None else plain.with_schema(auth.tag(key, payload).hex())


def error_problem(auth: RunAuth | None, key: str, err: zenoh.ReplyError) -> Refusal | None:
    """Why an error reply to a get on ``key`` is not the run's (:meth:`twinsync.wire.auth.RunAuth.check` of the MAC
    in its encoding's schema, :func:`error_encoding`), or None (also with ``--insecure``: ``auth`` None)."""
    if auth is None:
        return None
    _, _, schema = str(err.encoding).partition(";")
    try:
        tag = bytes.fromhex(schema) if schema else None
    except ValueError:
        tag = b""
    return auth.check(key, err.payload.to_bytes(), tag)


def _check_certificate_role(service: str, config: zenoh.Config) -> None:
    """A TLS client certificate in the configuration must be this service's role's (ValueError naming it): with
    another role's, the secure router would drop the service's puts and the run would wait for them."""
    from twinsync.transport.deploy import certificate_role, role_problem

    path = json.loads(config.get_json("transport/link/tls/connect_certificate"))
    if path:
        if (why := role_problem(service, certificate_role(path))) is not None:
            raise ValueError(f"the certificate {path} {why}")


def get(q: queue.Queue, timeout: float = 0.1):
    """Next item of a subscriber queue, or None after ``timeout`` (s). A mark of refusals (:class:`RefusedTally`) is
    handed on, and the next item queued behind it returned (None if there is none yet, as after a wake-up)."""
    try:
        item = q.get(timeout=timeout)
    except queue.Empty:
        return None
    if type(item) is _Mark:
        item.taken()
        return get_nowait(q)
    return item


def get_nowait(q: queue.Queue):
    """The next item queued, or None; the marks of refusals on the way handed on (:func:`get`)."""
    while True:
        try:
            item = q.get_nowait()
        except queue.Empty:
            return None
        if type(item) is not _Mark:
            return item
        item.taken()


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
