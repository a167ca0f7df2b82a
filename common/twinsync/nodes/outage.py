"""Sample indices a run lost because a service was down, as windows: the uplink samples that no proxy drew a
fate for (the proxy was down), or the twin samples that were flagged stale. Transport-free and bounded.

:class:`KWindows` keeps a set of sample indices as runs of consecutive ones, ``[first, last]``: memory grows with
the number of windows, not their length. :class:`OutageTracker` pairs the plant's uplink samples with the
proxy's link events (one per sample it drew a fate for): an uplink sample whose link event has not come within
``horizon`` samples of the newest uplink sample is *unfated* (lost in an outage); a link event that comes later
still takes it back. At the end (:meth:`OutageTracker.settle` with ``final``) every sample still waiting is
unfated.
"""

from __future__ import annotations

import bisect


class KWindows:
    """A set of non-negative sample indices stored as sorted, disjoint windows ``[first, last]``."""

    def __init__(self) -> None:
        self._firsts: list[int] = []
        self._lasts: list[int] = []
        self.count = 0

    def add(self, k: int) -> bool:
        """Add k; False if it was there already."""
        i = bisect.bisect_right(self._firsts, k) - 1
        if i >= 0 and k <= self._lasts[i]:
            return False
        self.count += 1
        joins_left = i >= 0 and self._lasts[i] == k - 1
        joins_right = i + 1 < len(self._firsts) and self._firsts[i + 1] == k + 1
        if joins_left and joins_right:
            self._lasts[i] = self._lasts.pop(i + 1)
            self._firsts.pop(i + 1)
        elif joins_left:
            self._lasts[i] = k
        elif joins_right:
            self._firsts[i + 1] = k
        else:
            self._firsts.insert(i + 1, k)
            self._lasts.insert(i + 1, k)
        return True

    def discard(self, k: int) -> bool:
        """Remove k (splitting its window); False if it was not there."""
        i = bisect.bisect_right(self._firsts, k) - 1
        if i < 0 or k > self._lasts[i]:
            return False
        self.count -= 1
        first, last = self._firsts[i], self._lasts[i]
        if first == last:
            self._firsts.pop(i)
            self._lasts.pop(i)
        elif k == first:
            self._firsts[i] = k + 1
        elif k == last:
            self._lasts[i] = k - 1
        else:
            self._lasts[i] = k - 1
            self._firsts.insert(i + 1, k + 1)
            self._lasts.insert(i + 1, last)
        return True

    def add_range(self, a: int, b: int) -> None:
        """Add every k in [a, b] (a <= b): the set :meth:`add` of each would give, in one merge."""
        firsts, lasts = self._firsts, self._lasts
        i = bisect.bisect_left(lasts, a - 1)  # the windows from i on end at or after a - 1 (touch or overlap)
        j = bisect.bisect_right(firsts, b + 1)  # those before j start at or before b + 1
        covered = sum(max(0, min(lasts[x], b) - max(firsts[x], a) + 1) for x in range(i, j))
        self.count += b - a + 1 - covered
        if i < j:
            a, b = min(a, firsts[i]), max(b, lasts[j - 1])
        firsts[i:j] = [a]
        lasts[i:j] = [b]

    def discard_range(self, a: int, b: int) -> None:
        """Remove every k in [a, b] (a <= b): the set :meth:`discard` of each would give, in one cut."""
        firsts, lasts = self._firsts, self._lasts
        i = bisect.bisect_left(lasts, a)  # the windows from i on end at or after a
        j = bisect.bisect_right(firsts, b)  # those before j start at or before b
        if i >= j:
            return
        self.count -= sum(min(lasts[x], b) - max(firsts[x], a) + 1 for x in range(i, j))
        keep_f, keep_l = [], []
        if firsts[i] < a:
            keep_f.append(firsts[i])
            keep_l.append(a - 1)
        if lasts[j - 1] > b:
            keep_f.append(b + 1)
            keep_l.append(lasts[j - 1])
        firsts[i:j] = keep_f
        lasts[i:j] = keep_l

    def overlaps(self, a: int, b: int) -> bool:
        """Whether any k in [a, b] is in the set."""
        i = bisect.bisect_left(self._lasts, a)
        return i < len(self._firsts) and self._firsts[i] <= b

    def __contains__(self, k: int) -> bool:
        i = bisect.bisect_right(self._firsts, k) - 1
        return i >= 0 and k <= self._lasts[i]

    def __len__(self) -> int:
        return self.count

    @property
    def n_windows(self) -> int:
        return len(self._firsts)

    @property
    def first_window(self) -> tuple[int, int]:
        """The lowest window, (first, last); IndexError when empty."""
        return self._firsts[0], self._lasts[0]

    def windows(self) -> list[tuple[int, int]]:
        """The windows, in order: (first k, last k)."""
        return list(zip(self._firsts, self._lasts, strict=True))

    def summary(self, Ts: float) -> list[dict]:
        """Each window as ``{"first_k", "last_k", "samples", "from_s", "to_s", "seconds"}`` (Ts: s per sample;
        ``seconds`` the window's length, samples x Ts)."""
        return [{"first_k": a, "last_k": b, "samples": b - a + 1, "from_s": a * Ts, "to_s": b * Ts,
                 "seconds": (b - a + 1) * Ts} for a, b in self.windows()]


class OutageTracker:
    """Uplink samples with no fate from any proxy (module docstring); ``horizon`` in samples."""

    def __init__(self, horizon: int) -> None:
        self.horizon = max(1, int(horizon))
        self.unfated = KWindows()  # lost in an outage
        self._waiting = KWindows()  # uplink seen, no link event yet
        self._fated = KWindows()  # link event seen
        self.newest = -1

    def uplink(self, k: int) -> None:
        """The plant published uplink sample k."""
        if k not in self._fated:
            self._waiting.add(k)
        self.newest = max(self.newest, k)
        self.settle()

    def link(self, k: int) -> None:
        """A proxy drew sample k's fate (its link event)."""
        self._fated.add(k)
        self._waiting.discard(k)
        self.unfated.discard(k)  # a late link event takes it back

    def uplinks(self, a: int, b: int) -> None:
        """:meth:`uplink` of each k in [a, b], in order (the same state: the samples settled at each step are
        those settled once at the end)."""
        if self._fated.overlaps(a, b):
            for k in range(a, b + 1):
                if k not in self._fated:
                    self._waiting.add(k)
        else:
            self._waiting.add_range(a, b)
        self.newest = max(self.newest, b)
        self.settle()

    def links(self, a: int, b: int) -> None:
        """:meth:`link` of each k in [a, b]."""
        self._fated.add_range(a, b)
        self._waiting.discard_range(a, b)
        self.unfated.discard_range(a, b)

    def settle(self, final: bool = False) -> None:
        """Move the samples waiting longer than the horizon (``final``: all of them) to ``unfated``."""
        limit = None if final else self.newest - self.horizon
        for first, last in self._waiting.windows():
            if limit is not None and first > limit:
                break
            for k in range(first, last + 1 if limit is None else min(last, limit) + 1):
                self._waiting.discard(k)
                self.unfated.add(k)

    @property
    def lost(self) -> int:
        """Uplink samples lost in an outage (no fate drawn) so far."""
        return len(self.unfated)


__all__ = ["KWindows", "OutageTracker"]
