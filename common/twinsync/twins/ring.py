"""The packets a filtering twin keeps so that it never throws data away: buffered by sample index, folded in
sample order, and re-filtered from a stored posterior when a late or reordered one arrives (bounded window).

Used by the Kalman twins (II) and the UKF; the filter itself stays theirs. Per fold::

    plan = ring.plan()            # what to fold, and the posterior to resume from (a late packet: rewind)
    for k in plan.todo:           # the filter predicts across gaps with the held input, then updates with k
        ...; ring.keep(k, state, pkt.u)
    ring.done(plan)

Acceptance (on top of :class:`~twinsync.twins.gate.PacketGate`): a packet older than ``window`` samples behind
the newest accepted one is "too-old", one already buffered a "duplicate" (a "conflict" if its values differ); each
is counted and dropped.
Memory: the packets and posteriors within the window plus one anchor before it, pruned in amortised batches.
"""

from __future__ import annotations

from collections import Counter
from typing import Any, NamedTuple

from twinsync.limits import Limits
from twinsync.link.impairment import Packet
from twinsync.twins.gate import PacketGate

_new = tuple.__new__  # a named tuple with every field given, without its __new__'s Python call (hot path)


class FoldPlan(NamedTuple):
    """One fold: resume from ``resume`` (a stored state; None: the filter's current one, or a fresh start when
    ``last`` is None), the sample it belongs to, the input held after it (rad), and the samples to fold."""

    resume: Any
    last: int | None
    u_hold: float
    todo: list[int]


class PacketRing:
    """Buffered packets and per-sample posteriors of one twin (see the module docstring)."""

    def __init__(self, window: int, limits: Limits | None = None) -> None:
        self.window = window
        self.gate = PacketGate(window, limits)
        self.packets: dict[int, Packet] = {}  # accepted packets within the window (folded or not), by k
        self.posts: dict[int, tuple[Any, float]] = {}  # (state, input after it) per folded sample, + one anchor
        self.head = -1  # newest accepted sample index
        self.newest = -1  # newest folded sample index (the estimate's sample)
        self.u_last = 0.0  # input applied after the newest folded sample, rad
        self.pending: list[int] = []  # accepted samples not folded yet
        self.refiltered = 0  # samples folded again after a late packet
        self.epoch = 0  # bumped whenever the estimate changes (keys a nowcast cache)

    @property
    def rejected(self) -> Counter[str]:
        return self.gate.rejected

    def receive(self, pkt: Packet) -> None:
        """Buffer a delivered packet for the next fold (or count and drop it)."""
        if not self.gate.admit(pkt):
            return
        k = pkt.k
        head = self.head
        if head >= 0 and k <= head - self.window:
            self.gate.reject("too-old")
            return
        if (first := self.packets.get(k)) is not None:  # every accepted k within the window is still buffered
            same = (first.t, first.u, first.y) == (pkt.t, pkt.u, pkt.y)
            self.gate.reject("duplicate" if same else "conflict")
            return
        self.packets[k] = pkt
        self.pending.append(k)
        if k > head:
            self.head = k

    def plan(self) -> FoldPlan | None:
        """What the next fold does (None: nothing arrived). In order, it goes on from the current estimate; a
        late packet rewinds to the posterior of the folded sample before it and re-filters everything after."""
        pending = self.pending
        if not pending:
            return None
        j = pending[0] if len(pending) == 1 else min(pending)
        if j > self.newest:  # in order: the filter already holds the newest posterior
            self.pending = []
            newest = self.newest
            return _new(FoldPlan, (None, newest if newest >= 0 else None, self.u_last,
                                   pending if len(pending) == 1 else sorted(pending)))
        prev = max((s for s in self.posts if s < j), default=None)
        todo = sorted(k for k in self.packets if prev is None or k > prev)
        self.refiltered += sum(1 for k in todo if k in self.posts)
        if prev is None:  # j is the earliest sample: restart the filter there
            plan = FoldPlan(None, None, self.u_last, todo)
        else:
            state, u_hold = self.posts[prev]
            plan = FoldPlan(state, prev, u_hold, todo)
        pending.clear()
        return plan

    def keep(self, k: int, state: Any, u: float) -> None:
        """The posterior after folding sample k, and the input applied after it."""
        self.posts[k] = (state, u)

    def done(self, plan: FoldPlan) -> None:
        """The fold of ``plan`` is complete."""
        last = plan.todo[-1]
        self.newest, self.u_last = last, self.posts[last][1]
        self.epoch += 1
        if len(self.posts) > 2 * self.window + 1:  # amortised: a full prune every window folds
            self._prune()

    def _prune(self) -> None:
        """Keep the packets and posteriors within the window, and the newest posterior before it (the anchor a
        late packet in the window re-filters from). Only memory depends on it (the acceptance rule is fixed:
        k > head - window), so it runs when the ring holds 2 window + 1 posteriors, leaving window + 1."""
        cut = self.head - self.window
        for k in [k for k in self.packets if k <= cut]:
            del self.packets[k]
        old = [k for k in self.posts if k <= cut]
        if len(old) > 1:
            anchor = max(old)
            for k in old:
                if k != anchor:
                    del self.posts[k]


__all__ = ["FoldPlan", "PacketRing"]
