"""How a run recovered from a service that was down: where the twin's output has a gap (it was restarted) and
how long it took after each gap or proxy outage until the twin was in sync again by the truth.

Re-sync time (the evaluator's, from the true error): from the twin's first sample after the gap (or the first
sample after an outage window) until its error is back in the band for good, by the robust settling rule
(:func:`twinsync.metrics.resync_time`: the 1 s trailing RMS of e within 2 % of |r|), over the samples from that
point on only; None if it never is.
"""

from __future__ import annotations

import numpy as np

from twinsync.metrics import resync_time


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
