"""Rejection reporting: what a service refuses -- a message it cannot decode, another plant's, a control message
not of its key's kind, a start of another run -- is dropped, counted per key and reason, warned of on stderr
(the first three of each, then every thousandth) and told the evaluator as
:class:`~twinsync.wire.messages.Rejection` messages (the first few of each, then one a second with the count;
:class:`~twinsync.nodes.rejections.RejectionLimiter`), which it logs on ``/rejected``.

A reporting service holds its reports until the evaluator is seen alive: one sent before may reach no subscriber,
and the next report of its kind comes a second later at the soonest.
"""

from __future__ import annotations

import sys
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

import zenoh

from twinsync.config import ConfigError, RunConfig
from twinsync.diagnostics.hooks import BenchHooks
from twinsync.limits import Refusal
from twinsync.nodes.rejections import FINAL, RejectionLimiter, excerpt, reason_of
from twinsync.nodes.rejections import SERVICES as REPORTING_SERVICES
from twinsync.services.runtime.peers import PeerWatch
from twinsync.services.runtime.shutdown import BadInput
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
)
from twinsync.wire.run_start import start_problem

__all__ = ["MAX_HELD_REJECTIONS", "Intake", "RejectionReporter"]

MAX_HELD_REJECTIONS = 10_000  # Rejection messages a service holds until the evaluator is seen (bounded input)


class RejectionReporter:
    """One service's count of what it dropped, and its reports to the evaluator."""

    def __init__(self, name: str, plant: str, publish: Callable[[Rejection], None]) -> None:
        self.name = name
        self.plant = plant
        #: the service its reports name, and are published under (``<prefix>/rejected/<reporter>``): its own name,
        #: or a sharded fleet's twin process's (``twin-t0``), so that the evaluator counts each process apart
        self.reporter = name
        self._publish = publish  # (a report on <prefix>/rejected/<reporter>)
        self.bad: Counter = Counter()  # dropped messages per key
        self.limiter = RejectionLimiter()  # ... per (key, reason), exactly
        #: where this service's Rejection messages go (default: published on <prefix>/rejected/<name>)
        self.on_rejection: Callable[[Rejection], None] | None = None
        #: a reporting service's Rejection messages held until the evaluator is seen alive (None: published at once)
        self._held: list[Rejection] | None = [] if name in REPORTING_SERVICES else None
        #: the evaluator's liveliness, once watched: seen alive, the held reports go
        self.evaluator: PeerWatch | None = None

    def count_bad(self, key: str, why: str, k: int | None = None, times: int = 1) -> None:
        """Count a dropped message (``times`` alike) by key and reason (:func:`twinsync.nodes.rejections.reason_of`:
        a :class:`~twinsync.limits.Refusal`'s code, else the text without its numbers); the first three of each,
        and every thousandth, get a one-line warning; the first few, then one a second with the count, are told
        the evaluator (:class:`~twinsync.wire.messages.Rejection`, logged on ``/rejected``)."""
        key, reason, n, send = self.limiter.count(key, reason_of(why), time.monotonic(), times)
        self.bad[key] += times
        if n - times < 3 or n // 1000 > (n - times) // 1000:
            print(f"warning: dropped bad message #{self.bad[key]} on {key}: {excerpt(why, 300)}", file=sys.stderr,
                  flush=True)
        if send:
            k = getattr(why, "k", None) if k is None else k
            if k is not None and not -(2**63) <= k < 2**63:
                k = None
            self.reject(Rejection(self.plant, self.reporter, key, reason, excerpt(why), k, n))

    def report_final(self) -> None:
        """Tell the evaluator every count the rate held back (:meth:`RejectionLimiter.unreported`), as its final
        one (:data:`~twinsync.nodes.rejections.FINAL`): at the run's end, so that its summary holds the exact
        counts (the evaluator logs its own final counts itself)."""
        if self.name not in REPORTING_SERVICES:
            return
        for key, reason, n in self.limiter.unreported():
            self.reject(Rejection(self.plant, self.reporter, key, reason, FINAL, None, n))

    def reject(self, msg: Rejection) -> None:
        """Tell the evaluator of a rejection (or hand it to :attr:`on_rejection`); never fails the service."""
        if self.on_rejection is not None:
            self.on_rejection(msg)
            return
        if self._held is not None:  # the evaluator not seen yet
            if self.evaluator is None or not self.evaluator.alive():
                if len(self._held) < MAX_HELD_REJECTIONS:  # (a later report of its kind has the count)
                    self._held.append(msg)
                return
            self.release()
        self._send(msg)

    def release(self) -> None:
        """Publish the rejections held until now, and the next ones at once (the evaluator is alive, or this
        service closes)."""
        held, self._held = self._held, None
        for msg in held or ():
            self._send(msg)

    def _send(self, msg: Rejection) -> None:
        try:
            self._publish(msg)
        except (zenoh.ZError, ValueError) as exc:  # the session is closing, or a value we could not encode
            print(f"warning: could not publish a rejection ({excerpt(exc, 200)})", file=sys.stderr, flush=True)


class Intake:
    """A service's decoding of what arrives: a message, a lockstep batch and its items, a run's start; what it
    refuses is counted (:meth:`RejectionReporter.count_bad`) and comes back as None (False for a start)."""

    def __init__(self, keys: Keys, cfg: RunConfig, count_bad: Callable[[str, str], None], hooks: BenchHooks,
                 run_id: str | None = None) -> None:
        self.keys = keys
        self.cfg = cfg
        self.run_id = run_id  # this service's run (None: it takes any run's start)
        self.count_bad = count_bad
        self.hooks = hooks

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
        checked by :meth:`decode` on its own), or None (counted, as :meth:`decode` does) for a malformed one,
        another plant's or another stream's."""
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
        """A run's start message: True if it carries this service's configuration (and its run id, if it has one);
        a start with another configuration is refused (BadInput: this service must not take part); a malformed
        one, or one of another run, is counted."""
        theirs = body.get("config") if isinstance(body, dict) else None
        if (why := start_problem(body)) is not None:
            self.count_bad(key, Refusal("bad-start", why))
            return False
        if self.run_id is not None and body.get("run_id") != self.run_id:
            self.count_bad(key, Refusal("other-run", f"a start of run {body.get('run_id')!r}, not of this run "
                                                     f"({self.run_id})"))
            return False
        if not isinstance(theirs, dict):
            self.count_bad(key, Refusal("bad-start", "start message without a configuration"))
            return False
        try:
            other = RunConfig.from_dict(theirs)
        except ConfigError as exc:
            self.count_bad(key, Refusal("bad-start", f"start message with a bad configuration ({exc})"))
            return False
        # (the scheduling is each host's own, and [edge] -- the plant's OPC UA server and certificates -- the plant
        # host's: they may differ, they change no number)
        diffs = [d for d in self.cfg.differences(other) if not d.startswith(("realtime.", "edge.", "edge:"))]
        if diffs:
            more = f" (and {len(diffs) - 1} more)" if len(diffs) > 1 else ""
            raise BadInput(f"my configuration differs from the run's: {diffs[0]}{more}; refusing to take part")
        self.hooks.mark("start")
        return True
