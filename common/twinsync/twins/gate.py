"""The checks every twin applies to a delivered packet before it uses it, and the count of what it refused.

A twin is fed whatever the network hands it, so it must survive anything: a value that is not a number, a
position no ball-and-beam can have, a sample index the plant cannot have sent yet. Each refusal is counted in
``rejected`` (a :class:`collections.Counter` by reason) and the packet is dropped; nothing is raised.

Reasons (:data:`REASONS`):

* ``non-finite``: u or y is NaN or infinite.
* ``out-of-range``: |y| or |u| beyond the run's physical limits (:class:`twinsync.limits.Limits`, from the
  configuration: ``limits.beam_multiple`` beam half-lengths, the saturation ``plant.theta_max``): no plant
  measures that; a twin that took it would be wrecked for the rest of the run (a Kalman filter never forgets
  such an innovation quickly).
* ``negative-index``: k < 0.
* ``future``: k more than ``window`` samples beyond the twin's next tick. The plant sent sample k at its time
  k Ts, before the twin's tick k (the twin steps at (k + 1/2) Ts in real time, after the packets of tick k in
  lockstep), so a legitimate packet has k <= the next tick; ``window`` samples of slack allow for a plant clock
  running ahead of the cloud's. Anything further is corrupt, and taking it would make the twin's "newest"
  sample jump ahead (a Kalman twin would predict 10^12 steps; every later, genuine packet would look stale).
* ``duplicate``: a sample index the twin already holds (the first copy wins).
* ``conflict``: a sample index the twin already holds, with other values (the first wins): two genuine-looking
  packets of one sample, which no link delivers (its copies are alike; a corrupted one fails its CRC before).
* ``too-old``: older than the window the twin keeps (Kalman twins: more than ``window`` samples before the
  newest accepted sample).
* ``stale``: older than the newest sample a hold-the-newest twin (I, III, III+) already holds: it can no longer
  be used (those twins follow the newest sample only).
"""

from __future__ import annotations

import math
from collections import Counter

from twinsync.limits import Limits
from twinsync.link.impairment import Packet

MAX_ABS = 1e6  # m: no position is ever this large (the backstop of the sync monitor, twinsync.monitor.health)
REASONS = ("non-finite", "out-of-range", "negative-index", "future", "duplicate", "conflict", "too-old", "stale")


class PacketGate:
    """Value and index checks shared by every twin; ``rejected`` counts the refusals by reason.

    ``window`` (samples) is the slack allowed beyond the twin's next tick (see the module docstring); ``limits``
    the run's (default: the default configuration's); call :meth:`stepped` from the twin's ``step(k)``.
    """

    def __init__(self, window: int, limits: Limits | None = None) -> None:
        self.window = int(window)
        limits = limits if limits is not None else Limits()
        self.y_max, self.u_max = limits.y_max, limits.u_max
        self.rejected: Counter[str] = Counter()
        self.k_next = 0  # the twin's next tick: no genuine packet is newer than this (+ window)

    def stepped(self, k: int) -> None:
        """The twin stepped to tick k."""
        if k + 1 > self.k_next:
            self.k_next = k + 1

    def reject(self, reason: str) -> bool:
        self.rejected[reason] += 1
        return False

    def admit(self, pkt: Packet) -> bool:
        """Whether a packet passes the value and index checks (counted in ``rejected`` if not)."""
        if not (math.isfinite(pkt.y) and math.isfinite(pkt.u)):
            return self.reject("non-finite")
        if abs(pkt.y) > self.y_max or abs(pkt.u) > self.u_max:
            return self.reject("out-of-range")
        if pkt.k < 0:
            return self.reject("negative-index")
        if pkt.k > self.k_next + self.window:
            return self.reject("future")
        return True


class HeldSample:
    """The newest accepted sample, held on loss, for the twins that follow the newest sample only (I, III, III+).

    ``k`` is its index (-1: none yet), ``y`` (m) and ``u`` (rad) its values (None until the first packet).
    """

    def __init__(self, gate: PacketGate) -> None:
        self.gate = gate
        self.k = -1
        self.y: float | None = None
        self.u: float | None = None

    def receive(self, pkt: Packet) -> bool:
        """Take the packet if it is valid and newer than the one held; True if taken."""
        if not self.gate.admit(pkt):
            return False
        if pkt.k == self.k:
            return self.gate.reject("duplicate" if (pkt.y, pkt.u) == (self.y, self.u) else "conflict")
        if pkt.k < self.k:
            return self.gate.reject("stale")
        self.k, self.y, self.u = pkt.k, pkt.y, pkt.u
        return True


__all__ = ["HeldSample", "MAX_ABS", "PacketGate", "REASONS"]
