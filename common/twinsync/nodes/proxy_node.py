"""The proxy's core: applies a link's fates on a clock. Transport-free; the proxy service and the in-process
experiment move packets in and out of it.

``on_uplink(pkt, now, origin)`` draws the packet's fate from the link (one ``send`` per accepted packet, in send
order: :class:`twinsync.link.netem.NetemLink`, or an impairment with one fate per packet) and holds each copy that is
delivered (a duplicate is two) until ``clock.after(now, delay)`` -- realtime, from ``origin``, the plant's send
time, so the transport to the proxy counts in the delay (:meth:`ProxyNode.on_uplink`); ``release(now)`` pops
everything due at or before ``now`` in (due, k) order. Every copy carries the CRC-32 of the sample as it was sent
(:func:`twinsync.link.netem.sample_crc`); a copy the link corrupts has one payload bit flipped, so the receiver's
check of the CRC finds it. Lockstep (``now`` = the sample's tick): at tick k the shell sends packet k, then
releases what is due at <= k as the one cloud frame of tick k (possibly empty) -- exactly what
the reference ``LockstepLink`` of tests/reference_links.py does. Realtime (``now`` in ns): the shell waits until
:meth:`ProxyNode.next_due` and publishes each released packet.

A sample outside the uplink's window (:class:`twinsync.limits.StreamWindow`: a duplicate, an index far ahead or
behind) or the run's physical limits (:class:`twinsync.limits.Limits`: |y|, |u|, t = k Ts) is refused
(:class:`~twinsync.nodes.clock.Rejected`, its reason a :class:`~twinsync.limits.Refusal`) before any fate is
drawn, so the fate stream stays that of the plant's send order, and nothing of it is held or framed.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import replace
from heapq import heappop, heappush
from typing import NamedTuple, Protocol

from twinsync.config import TwinConfig
from twinsync.limits import RESUME_SILENCE_S, Limits, StreamWindow
from twinsync.link.impairment import Fate, Impairment, Link, Packet, as_link
from twinsync.link.netem import corrupt_values, sample_crc
from twinsync.nodes.clock import Clock, LockstepClock, Rejected

TRANSIT_CREDIT_MAX_S = 1.0  # s: a send time up to this long before the arrival counts as the start of the delay
_new = tuple.__new__  # a named tuple with every field given, without its __new__'s Python call (hot path)


class Sample(Protocol):
    """What the proxy needs of an uplink packet (an impairment Packet, a wire UplinkSample...)."""

    k: int
    t: float
    u: float
    y: float


class Held(NamedTuple):
    """A delivered packet in flight: the sample (u, y as the link delivers them: flipped by a corruption), its
    uplink send time (None if unknown), when it is due (clock units), the arrival time to report on the link key
    (Unix ns, None if unknown) and the CRC-32 of the sample as sent. Immutable (a named tuple: one per copy)."""

    k: int
    t: float
    u: float
    y: float
    sent_ns: int | None
    due: int
    arrival_ns: int | None
    crc: int | None = None


_LOST = Fate(True, 0.0)


class Sent(NamedTuple):
    """An accepted uplink packet: its fate (the first copy's delay), its due time and held item (None if lost),
    every copy held (two for a duplicate), why it was lost (random, burst, outage, queue; None if it was not) and
    how many copies the link corrupted."""

    fate: Fate
    due: int | None
    held: Held | None
    copies: tuple[Held, ...] = ()
    cause: str | None = None
    corrupted: int = 0

    @property
    def duplicated(self) -> bool:
        return len(self.copies) > 1


def link_event(plant: str, k: int, t: float, sent: Sent, sent_ns: int, arrival_ns: int | None):
    """The :class:`~twinsync.wire.messages.LinkEvent` of an accepted uplink packet."""
    from twinsync.wire.messages import LinkEvent

    return LinkEvent(plant, k, t, sent.fate.lost, sent.fate.delay_s, sent_ns, arrival_ns, sent.cause,
                     len(sent.copies), sent.corrupted)


class ProxyNode:
    """Impairment + hold queue on a clock (see the module docstring): the reference
    :class:`~twinsync.link.forms.HeldLink`."""

    def __init__(self, link: Link | Impairment, clock: Clock, window: int = TwinConfig.window,
                 limits: Limits | None = None) -> None:
        self.link = as_link(link)
        self.clock = clock
        self.window = window  # an uplink index must be within this many samples of the newest one accepted
        self.limits = limits if limits is not None else replace(Limits(), Ts=getattr(clock, "Ts", Limits.Ts))
        self._heap: list[tuple[int, int, int, Held]] = []  # (due, k, seq, held): seq breaks any tie
        self._seq = itertools.count()
        # a second sample of an index with other data (t, u, y) is a conflict, not a duplicate
        self._uplink = StreamWindow(window, "uplink sample", lambda a, b: (a.t, a.u, a.y) == (b.t, b.u, b.y))
        self.sent = 0  # accepted packets (fates drawn)
        self.lost = 0
        self.delivered = 0  # released so far
        self.duplicates = 0  # refused: sample index seen before
        # a lockstep clock's period: its delays in ticks are worked out inline (the same arithmetic)
        self._lockstep_Ts: float | None = clock.Ts if type(clock) is LockstepClock else None

    def on_uplink(self, pkt: Sample, now: int, origin: int | None = None, go_on: int | None = None
                  ) -> Sent | Rejected:
        """Decide one uplink packet's fate at ``now`` (clock units: when it reached the proxy) and hold it if
        delivered. ``pkt`` may carry ``sent_ns`` (a wire UplinkSample does); it is kept for the cloud frame and the
        link event.

        ``origin`` (realtime: the plant's send time, ns) is where the link's delay starts, as on a network: a copy
        is due at ``clock.after(origin, delay)``, so the transport to the proxy is part of the delay, not added to
        it -- never before it arrived (a transport slower than the delay: released at once). An origin after
        ``now`` or more than TRANSIT_CREDIT_MAX_S before it is not a transport time (a skewed clock, a hostile
        value, a recorded send time) and is ignored, as is None (lockstep): the delay starts at ``now``.

        ``go_on``: the plant's stream may go on as far as this index, beyond the window (an edge's source back after
        a gap; the service says when: :meth:`go_on_to`); None: within the window only."""
        k, t, u, y = pkt.k, pkt.t, pkt.u, pkt.y
        window, lim = self._uplink, self.limits
        newest = window.newest
        # the common case without a call: the next indices (never seen: every index taken is <= newest), values in
        # range and t on k Ts -- exactly where StreamWindow.problem and Limits.values find nothing
        if not (newest < k <= newest + window.window and abs(u) <= lim.u_max and abs(y) <= lim.y_max
                and abs(t - k * lim.Ts) <= lim.t_tol):
            # hostile or broken: drawing a fate would shift the stream; nothing is drawn, held or framed
            why = window.problem(k, go_on, pkt) or lim.values(k, t, u, y)
            if why is not None:
                self.duplicates += why.code == "duplicate"
                return Rejected(why)
        window.take(k, pkt)
        link = self.link
        deliveries = link.send(k, t)
        self.sent += 1
        if not deliveries:
            self.lost += 1
            return _new(Sent, (_LOST, None, None, (), link.last_loss, 0))
        sent_ns = None if type(pkt) is Packet else getattr(pkt, "sent_ns", None)  # (a missing attribute costs)
        clock = self.clock
        Ts = self._lockstep_Ts
        if origin is not None and not 0 <= now - origin <= clock.after(0, TRANSIT_CREDIT_MAX_S):
            origin = None
        crc = sample_crc(k, t, u, y)
        heap, seq = self._heap, self._seq
        copies = []
        corrupted = 0
        for d in deliveries:
            delay = d.delay_s
            if Ts is not None:  # LockstepClock.after and .arrival_ns, inline
                ticks = max(0, math.ceil(delay / Ts - 1e-9))
                due = now + ticks if origin is None else max(now, origin + ticks)
                arrival = None if sent_ns is None else sent_ns + round((due - k) * Ts * 1e9)
            else:
                due = clock.after(now, delay)
                if origin is not None:
                    due = max(now, clock.after(origin, delay))
                arrival = clock.arrival_ns(due, k, sent_ns)
            if d.corrupt:
                corrupted += 1
                du, dy = corrupt_values(u, y, d.corrupt_bit)
                held = _new(Held, (k, t, du, dy, sent_ns, due, arrival, crc))
            else:
                held = _new(Held, (k, t, u, y, sent_ns, due, arrival, crc))
            heappush(heap, (due, k, next(seq), held))
            copies.append(held)
        first = copies[0]
        fate = _new(Fate, (False, deliveries[0].delay_s))
        return _new(Sent, (fate, first.due, first, tuple(copies), None, corrupted))

    @staticmethod
    def go_on_to(n: int, authenticated: bool, silent_s: float) -> int | None:
        """How far the plant's stream may go on beyond the window (``on_uplink``'s ``go_on``): anywhere in the run of
        ``n`` samples once its stream was silent RESUME_SILENCE_S (``silent_s``: since the last sample accepted),
        or at any time when every message is the run's own (``authenticated``); None: not now (a forged index ahead
        of a flowing stream is refused) -- as the evaluator's own windows (:mod:`twinsync.nodes.evaluator_node`)."""
        return n - 1 if n > 0 and (authenticated or silent_s >= RESUME_SILENCE_S) else None

    def resume(self, k: int) -> None:
        """Join a run under way (a restarted proxy): sample ``k`` is the first this node takes, so the window
        of accepted indices starts there (the samples before it got no fate from this node)."""
        if int(k) - 1 > self._uplink.newest:
            self._uplink.resync(int(k) - 1)

    def reconfigure(self, profile) -> int:
        """A run-time change of the link's profile (:meth:`twinsync.link.netem.NetemLink.reconfigure`); the first
        uplink sample index it applies to: the next one after the newest accepted (lockstep: the next sample).
        TypeError for a link that cannot change (an impairment with one fate per packet)."""
        if not hasattr(self.link, "reconfigure"):
            raise TypeError(f"a {type(self.link).__name__} link cannot be changed at run time")
        self.link.reconfigure(profile)
        return self.newest + 1

    @property
    def newest(self) -> int:
        """The newest uplink sample index accepted (-1: none yet)."""
        return self._uplink.newest

    def release(self, now: int) -> list[Held]:
        """The held packets due at or before ``now``, in (due, k) order."""
        heap = self._heap
        if not heap or heap[0][0] > now:
            return []
        out = []
        while heap and heap[0][0] <= now:
            out.append(heappop(heap)[3])
        self.delivered += len(out)
        return out

    def next_due(self) -> int | None:
        """The earliest due time held (clock units), or None if nothing is held."""
        return self._heap[0][0] if self._heap else None

    def __len__(self) -> int:
        """Packets held (in flight)."""
        return len(self._heap)


__all__ = ["Held", "ProxyNode", "Sample", "Sent", "TRANSIT_CREDIT_MAX_S", "link_event"]
