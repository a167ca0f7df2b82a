"""Clocks for the node cores: virtual sample ticks (lockstep) or Unix-epoch nanoseconds (realtime).

A core never reads time itself: the shell passes ``now`` in the clock's unit (a tick index, or ns), and the
clock converts delays and tick numbers into that unit. Also here: :class:`Lateness` (how late a realtime
node ran its ticks) with :func:`fell_behind`, and :class:`Rejected`, the reason a core gives when it refuses
an input instead of raising.
"""

from __future__ import annotations

import math
import random
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar, Protocol

import numpy as np

from twinsync.link.impairment import delay_ticks

TICK_PHASE = 0.5
"""Realtime: the twin's tick k runs at t0 + (k + TICK_PHASE) * period. The half period lets a packet due at
sample k's time, plus transport latency, count at tick k."""


@dataclass(frozen=True, slots=True)
class Rejected:
    """An input a core refused (a duplicate, a frame for a past tick...): the one-line reason, for the shell to
    count as a bad message. Nothing of the core's state changed."""

    reason: str


class Clock(Protocol):
    """Time for a core. ``now`` and due times are ints in the clock's unit: ticks (lockstep) or ns (realtime)."""

    realtime: bool

    def after(self, now: int, delay_s: float) -> int:
        """The time ``delay_s`` (seconds of the recorded run) after ``now``."""
        ...

    def tick_due(self, k: int) -> int:
        """When the cloud tick of sample k is due."""
        ...

    def arrival_ns(self, due: int, k: int, sent_ns: int | None) -> int | None:
        """The Unix-ns arrival time to report for sample k delivered at ``due`` (it was sent at ``sent_ns``)."""
        ...


@dataclass(frozen=True)
class LockstepClock:
    """Virtual time: time is the sample tick k; delays are whole sample periods (rounded up)."""

    Ts: float  # sample period, s
    realtime: ClassVar[bool] = False

    def after(self, now: int, delay_s: float) -> int:
        return now + delay_ticks(delay_s, self.Ts)

    def tick_due(self, k: int) -> int:
        return k

    def arrival_ns(self, due: int, k: int, sent_ns: int | None) -> int | None:
        """The send time plus the delay in whole periods (what the lockstep proxy reports on the link key)."""
        return None if sent_ns is None else sent_ns + round((due - k) * self.Ts * 1e9)


@dataclass
class RealtimeClock:
    """Wall time in Unix-epoch ns. ``period_s`` is the wall-clock sample period and ``time_scale`` the wall
    seconds per recorded second: a replay at --speed X has period Ts / X and time scale 1 / X (both from the
    start message, see :meth:`apply_start`). Mutable, so a shell built before the start message can apply it."""

    t0_ns: int  # wall time of sample 0
    period_s: float  # wall-clock sample period, s
    tick_phase: float = TICK_PHASE
    time_scale: float = 1.0
    now_ns: Callable[[], int] = field(default=time.time_ns, repr=False)
    realtime: ClassVar[bool] = True

    @classmethod
    def from_start(cls, body: dict[str, Any], Ts: float, **kw: Any) -> RealtimeClock:
        """The clock of a run from its start message body (t0_ns, and Ts: the wall period), ``Ts`` the recorded
        sample period."""
        clock = cls(0, Ts, **kw)
        clock.apply_start(body, Ts)
        return clock

    def apply_start(self, body: dict[str, Any], Ts: float) -> None:
        """Take t0, the wall period and the time scale from a start message body (as the services do today)."""
        self.period_s = float(body.get("Ts", Ts))
        self.time_scale = self.period_s / Ts
        if "t0_ns" in body:
            self.t0_ns = int(body["t0_ns"])

    def now(self) -> int:
        return self.now_ns()

    def after(self, now: int, delay_s: float) -> int:
        return now + round(delay_s * self.time_scale * 1e9)

    def tick_due(self, k: int) -> int:
        return self.t0_ns + round((k + self.tick_phase) * self.period_s * 1e9)

    def arrival_ns(self, due: int, k: int, sent_ns: int | None) -> int | None:
        return due

    def tick_at(self, now_ns: int) -> int:
        """The first tick not yet due at ``now_ns`` (0 before the run): where a node joining late starts."""
        period = self.period_s * 1e9
        return max(0, math.floor((now_ns - self.t0_ns) / period - self.tick_phase) + 1)

    def sample_at(self, now_ns: int) -> int:
        """The newest plant sample sent by ``now_ns`` (-1 before the run): the plant samples at t0 + k P."""
        return max(-1, math.floor((now_ns - self.t0_ns) / (self.period_s * 1e9)))

    @property
    def period_ns(self) -> int:
        return round(self.period_s * 1e9)

    def lateness(self) -> Lateness:
        """A :class:`Lateness` for ticks of this clock; the tolerance is the margin after the tick
        ((1 - tick_phase) of a period) before the next sample's packets can be due."""
        return Lateness(self.period_ns, round((1.0 - self.tick_phase) * self.period_ns))


class Lateness:
    """How late a realtime node ran its ticks relative to their due times.

    A tick is *late* if it ran more than ``tolerance_ns`` after its due time. The default tolerance is half a
    period: the twin's tick k is due at (k + 1/2) Ts, and until it is half a period late no packet due at
    sample k+1 can have arrived, so it steps on exactly what the in-process run has; a later tick may take
    in the next sample's packet early. (:meth:`RealtimeClock.lateness` uses (1 - tick_phase) of a period.)

    Memory is bounded: every value is kept exactly in an int64 numpy array grown by doubling, up to
    ``capacity`` values (default 2**20: 8 MiB, about 2.9 h of 10 ms ticks); beyond that the median and p99
    come from a uniform reservoir sample of ``capacity`` values (seeded, Algorithm R), while the tick and
    late counts, the late fraction and the maximum stay exact.
    """

    def __init__(self, period_ns: int, tolerance_ns: int | None = None, capacity: int = 2**20) -> None:
        if period_ns <= 0 or capacity <= 0:
            raise ValueError("period and capacity must be > 0")
        self.period_ns = int(period_ns)
        self.tolerance_ns = self.period_ns // 2 if tolerance_ns is None else int(tolerance_ns)
        self.capacity = int(capacity)
        self.ticks = 0
        self.late_ticks = 0
        self.max_ns: int | None = None
        self._values = np.empty(min(1024, self.capacity), np.int64)
        self._rng = random.Random(0)

    def record(self, late_ns: int) -> None:
        """One tick ran ``late_ns`` after its due time (negative: early)."""
        late_ns = int(late_ns)
        i = self.ticks
        self.ticks += 1
        self.late_ticks += late_ns > self.tolerance_ns
        if self.max_ns is None or late_ns > self.max_ns:
            self.max_ns = late_ns
        if i < self.capacity:
            if i == len(self._values):
                grown = np.empty(min(2 * len(self._values), self.capacity), np.int64)
                grown[:i] = self._values
                self._values = grown
            self._values[i] = late_ns
        else:
            j = self._rng.randrange(i + 1)
            if j < self.capacity:
                self._values[j] = late_ns

    def summary(self) -> dict[str, Any]:
        """ticks, late_ticks, late_fraction, lateness median/p99/max in ms (None without ticks), and the
        period and tolerance in ms."""
        kept = self._values[: min(self.ticks, self.capacity)]
        ms = lambda ns: None if ns is None else float(ns) / 1e6  # noqa: E731
        return {
            "ticks": self.ticks,
            "late_ticks": self.late_ticks,
            "late_fraction": self.late_ticks / self.ticks if self.ticks else 0.0,
            "median_ms": ms(np.median(kept)) if len(kept) else None,
            "p99_ms": ms(np.percentile(kept, 99)) if len(kept) else None,
            "max_ms": ms(self.max_ns),
            "period_ms": ms(self.period_ns),
            "tolerance_ms": ms(self.tolerance_ns),
            "exact": self.ticks <= self.capacity,
        }


FELL_BEHIND_FRACTION = 0.01  # more late ticks than this share means the node could not keep up


def fell_behind(summary: dict[str, Any]) -> str | None:
    """A plain one-line warning if a node fell behind the wall clock -- more than 1 % of its ticks late, or
    one tick more than a whole period late -- else None."""
    ticks, late = summary["ticks"], summary["late_ticks"]
    max_ms, period_ms = summary["max_ms"], summary["period_ms"]
    if not ticks or (late <= FELL_BEHIND_FRACTION * ticks and (max_ms is None or max_ms <= period_ms)):
        return None
    return (f"fell behind the wall clock: {late} of {ticks} ticks ({summary['late_fraction']:.1%}) ran more "
            f"than {summary['tolerance_ms']:g} ms late (median {summary['median_ms']:.2f} ms, p99 "
            f"{summary['p99_ms']:.2f} ms, max {max_ms:.2f} ms, period {period_ms:g} ms); late ticks see "
            f"packets at other ticks than the in-process run, so these numbers differ from it")


__all__ = ["Clock", "FELL_BEHIND_FRACTION", "Lateness", "LockstepClock", "RealtimeClock", "Rejected", "TICK_PHASE",
           "fell_behind"]
