"""How a run recovered from a service that was down: where the twin's output has a gap (it was restarted) and
how long it took after each gap or proxy outage until the twin was in sync again by the truth.

Re-sync time (the evaluator's, from the true error): from the twin's first sample after the gap (or the first
sample after an outage window) until its error is back in the band for good, by the robust settling rule
(:func:`twinsync.scoring.metrics.resync_time`: the 1 s trailing RMS of e within 2 % of |r|), over the samples from that
point on only; None if it never is.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from twinsync.scoring.metrics import resync_time, window_samples
from twinsync.scoring.streaming import MovingRms, Settling


def gaps(ks: np.ndarray) -> list[tuple[int, int]]:
    """The runs of missing sample indices inside ``ks`` (sorted): (first missing, last missing)."""
    ks = np.asarray(ks, int)
    if len(ks) < 2:
        return []
    jumps = np.flatnonzero(np.diff(ks) > 1)
    return [(int(ks[i]) + 1, int(ks[i + 1]) - 1) for i in jumps]


def resync_after(t: np.ndarray, r: np.ndarray, y_twin: np.ndarray, t_from: float,
                 t_until: float | None = None) -> float | None:
    """Seconds from ``t_from`` until the twin is in sync for good (module docstring), on the samples from then
    (until ``t_until``, the next incident, if given)."""
    t = np.asarray(t, float)
    sel = (t >= t_from) & (t < t_until) if t_until is not None else t >= t_from
    if not sel.any():
        return None
    r_sel = np.asarray(r, float)[sel]
    return resync_time(t[sel], r_sel - np.asarray(y_twin, float)[sel], r_sel, t_from)


def recovery(k: np.ndarray, t: np.ndarray, r: np.ndarray, y_twin: np.ndarray, Ts: float,
             outages: list[dict], twin_gaps: list[tuple[int, int]] | None = None,
             other_starts: list[int] = ()) -> dict:
    """The run's recovery figures: ``twin_gaps`` (the twin was down: its output missing from first_k to last_k,
    then its re-sync time after it came back; default: the gaps of the aligned ``k``) and ``outages`` (each
    proxy outage window with the twin's re-sync time after it), both as lists of dicts. Each re-sync is
    measured up to the next incident (a gap, an outage, or one of ``other_starts``: k where e.g. the log has a
    gap), so a later one does not hide it."""
    spans = gaps(k) if twin_gaps is None else list(twin_gaps)
    starts = sorted({a for a, _ in spans} | {w["first_k"] for w in outages} | set(other_starts))

    def resync(last_k: int) -> float | None:
        nxt = next((s for s in starts if s > last_k), None)
        return resync_after(t, r, y_twin, (last_k + 1) * Ts, None if nxt is None else nxt * Ts)

    out_gaps = [{"first_k": a, "last_k": b, "seconds": (b - a + 1) * Ts, "resync_s": resync(b)} for a, b in spans]
    out_outages = [{**w, "resync_s": resync(w["last_k"])} for w in outages]
    return {"twin_gaps": out_gaps, "outages": out_outages}


class _Resync:
    """The re-sync after one incident, one sample at a time: :func:`resync_after`'s rule on the samples from
    ``t_from`` on (the moving RMS restarted there, its window from the first period of those samples)."""

    __slots__ = ("t_from", "closed", "_first_t", "_rms", "_settling")

    def __init__(self, t_from: float) -> None:
        self.t_from = t_from
        self.closed = False  # the next incident began: no later sample counts
        self._first_t: float | None = None
        self._rms = MovingRms()
        self._settling = Settling()

    def add(self, t: float, e: float, ref: float) -> None:
        if self._first_t is None:
            self._first_t = t
        elif self._rms.n is None:
            self._rms.set_window(window_samples(np.array([self._first_t, t])))
        self._settling.add(t, self._rms.add(e), ref)

    def value(self) -> float | None:
        settled = self._settling.value()
        return None if settled is None else settled - float(self.t_from)


class RecoveryStream:
    """:func:`recovery` over the scored samples as they come (in k order), in bounded memory.

    The twin's gaps are seen in the scored indices; the proxy's outage windows are those known so far in
    ``outages`` (a :class:`~twinsync.nodes.outage.KWindows` that an outage tracker fills). Every sample goes to
    the re-sync trackers ``delay`` samples after it was scored, by when the outage windows before it are known
    (a tracker knows an outage ``horizon`` samples after it). ``result(outages)`` then equals
    ``recovery(k, t, r, y_twin, Ts, outages)`` on the same samples.
    """

    def __init__(self, Ts: float, delay: int, outages=None) -> None:
        self.Ts, self.delay, self._outages = Ts, int(delay), outages
        self._known: tuple = (None, None)  # (what the incidents were computed from, the incidents)
        self._line: deque[tuple[int, float, float, float]] = deque()  # (k, t, r, y') awaiting the trackers
        self._prev_k: int | None = None
        self.gaps: list[tuple[int, int]] = []
        self._trackers: dict[int, _Resync] = {}  # last k of an incident -> its re-sync

    def sample(self, k: int, t: float, r: float, y_twin: float) -> None:
        """One scored sample (k strictly increasing)."""
        if self._prev_k is not None and k > self._prev_k + 1:
            self.gaps.append((self._prev_k + 1, k - 1))
        self._prev_k = k
        self._line.append((k, t, r, y_twin))
        while self._line and self._line[0][0] <= k - self.delay:
            self._feed(*self._line.popleft())

    def samples(self, k: list[int], t: list, r: list, y_twin: list) -> None:
        """:meth:`sample` of each scored sample in turn (k strictly increasing): at once while there is no
        incident (no gap, no outage, nothing to track: a sample passed on to the trackers changes nothing)."""
        if not k:
            return
        key = (len(self.gaps), None if self._outages is None else (self._outages.count, self._outages.n_windows))
        if (self.gaps or self._trackers or (key[1] is not None and key[1][0]) or k[-1] - k[0] != len(k) - 1
                or (self._prev_k is not None and k[0] != self._prev_k + 1)):
            for args in zip(k, t, r, y_twin, strict=True):
                self.sample(*args)
            return
        self._prev_k = k[-1]
        line = self._line
        line.extend(zip(k, t, r, y_twin, strict=True))
        cut, fed = k[-1] - self.delay, False
        while line and line[0][0] <= cut:
            line.popleft()
            fed = True
        if fed and self._known[0] != key:  # as _feed leaves it: no incidents
            self._known = (key, ([], []))

    def _feed(self, k: int, t: float, r: float, y_twin: float) -> None:
        key = (len(self.gaps), None if self._outages is None else (self._outages.count, self._outages.n_windows))
        if self._known[0] != key:  # recomputed only when a gap or an outage window came or changed
            incidents = self.gaps + ([] if self._outages is None else self._outages.windows())
            self._known = (key, (incidents, sorted({a for a, _ in incidents})))
        incidents, starts = self._known[1]
        for _, b in incidents:
            if b < k and b not in self._trackers:
                self._trackers[b] = _Resync((b + 1) * self.Ts)
        for b, tr in self._trackers.items():
            if tr.closed or t < tr.t_from:
                continue
            nxt = next((s for s in starts if s > b), None)
            if nxt is not None and t >= nxt * self.Ts:
                tr.closed = True
            else:
                tr.add(t, r - y_twin, r)

    def result(self, outages: list[dict]) -> dict:
        """The run is over: ``twin_gaps`` and ``outages`` (the final windows, as :func:`recovery` takes them)."""
        while self._line:
            self._feed(*self._line.popleft())

        def resync(last_k: int) -> float | None:
            tr = self._trackers.get(last_k)
            return None if tr is None or tr._first_t is None else tr.value()

        out_gaps = [{"first_k": a, "last_k": b, "seconds": (b - a + 1) * self.Ts, "resync_s": resync(b)}
                    for a, b in self.gaps]
        return {"twin_gaps": out_gaps, "outages": [{**w, "resync_s": resync(w["last_k"])} for w in outages]}


__all__ = ["RecoveryStream", "gaps", "recovery", "resync_after"]
