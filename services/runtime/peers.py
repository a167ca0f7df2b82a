"""Liveliness and peers: a service declares itself alive (a liveliness token at ``<prefix>/alive/<service>``),
waits for the services it needs, follows whether they are still alive (:class:`PeerWatch`), waits for the
evaluator's ``done`` at the end, and -- joining a run under way -- takes what the plant retains first
(:class:`Retained`).
"""

from __future__ import annotations

import argparse
import queue
import sys
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import zenoh

from twinsync.diagnostics.hooks import BenchHooks
from twinsync.services.runtime.session import ServiceSession, get
from twinsync.services.runtime.shutdown import PEER_GONE_EXIT
from twinsync.transport.zenoh_session import MissingServices, announce, wait_for
from twinsync.wire.messages import Control

if TYPE_CHECKING:
    from twinsync.services.runtime.shell import Shell

__all__ = ["LATE_JOIN_S", "PEER_GRACE_S", "PeerWatch", "Peers", "Retained", "peer_gone"]

PEER_GRACE_S = 5.0  # a service ends when a peer it needs has been gone this long (a restart may come back sooner)
LATE_JOIN_S = 1.0  # s: a start got by the get, sent longer ago than this, means the run is under way (a restart)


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


def peer_gone(name: str, peer: str, gone_s: float) -> int:
    """Say that ``peer`` is gone and return the exit code to end with."""
    print(f"{name}: error: the {peer} is gone (no liveliness for {gone_s:.1f} s); ending, the run is incomplete",
          file=sys.stderr, flush=True)
    return PEER_GONE_EXIT


class Peers:
    """A service's liveliness on its session: its tokens, its watches of others, its waits for them."""

    def __init__(self, name: str, link: ServiceSession, args: argparse.Namespace, hooks: BenchHooks) -> None:
        self.name = name
        self.link = link
        self.args = args  # (--ready-timeout, --peer-grace)
        self.hooks = hooks

    def watch(self, service: str) -> PeerWatch:
        """Follow ``service``'s liveliness token from now on (:class:`PeerWatch`)."""
        w = PeerWatch(service)

        def on_token(sample: zenoh.Sample) -> None:
            w.seen(sample.kind == zenoh.SampleKind.PUT)

        self.link.keep(self.link.session.liveliness().declare_subscriber(self.link.keys.alive(service), on_token,
                                                                         history=True))
        return w

    def announce(self, service: str | None = None) -> None:
        """Declare this service (or the role it stands in for) alive, after its subscribers exist."""
        self.link.keep_token(announce(self.link.session, self.link.keys, service or self.name))
        self.hooks.mark("announced")

    def wait_for(self, services: set[str]) -> None:
        """Return once every one of ``services`` is seen alive (SystemExit naming the missing after
        ``--ready-timeout``)."""
        try:
            wait_for(self.link.session, self.link.keys, services, self.args.ready_timeout)
        except MissingServices as exc:
            raise SystemExit(f"{self.name}: {exc}") from None
        self.hooks.mark("peers")

    def wait_done(self, ctl: queue.Queue, timeout_s: float, decode: Callable[[str, bytes, type], object],
                  evaluator: PeerWatch | None = None) -> bool:
        """Wait for the evaluator's ``control/done`` on ``ctl`` (each item through ``decode``), at most ``timeout_s``,
        or (``evaluator`` watched) until its liveliness has been gone for ``--peer-grace`` s."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if evaluator is not None and (gone := evaluator.gone_for()) is not None and gone > self.args.peer_grace:
                print(f"{self.name}: no 'done': the evaluator is gone (no liveliness for {gone:.1f} s); the run is "
                      "incomplete", file=sys.stderr, flush=True)
                return False
            item = get(ctl)
            if item and (msg := decode(item[0], item[1], Control)) is not None and msg.kind == "done":
                self.hooks.mark("finished")
                return True
        print(f"{self.name}: no 'done' from the evaluator in {timeout_s:g} s; the run is incomplete", file=sys.stderr,
              flush=True)
        return False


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
