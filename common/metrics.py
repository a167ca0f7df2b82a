"""Synchronization metrics on aligned sample series (definitions in the README, "Metrics").

e_k = y_k - y'_k at equal sample times k, against a reference y (the plant's true position or its
measurement). Settling time (the paper's definition): the first time after which |e| stays within 2 % of
|y|; ``None`` ("never") if |e| is outside the band at any sample of the final second. The robust variant
applies the same rule to the 1 s trailing moving RMS of e, so a single noise spike cannot set it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class ErrorMetrics:
    mean_abs: float  # m
    rms: float  # m
    max_abs_after: float | None  # max |e| at t >= after_s, m (None: no sample that late)
    settling_time_s: float | None
    settling_time_robust_s: float | None

    def as_dict(self) -> dict:
        return asdict(self)


def settling_time(t: np.ndarray, err: np.ndarray, ref: np.ndarray, band: float = 0.02,
                  final_window_s: float = 1.0) -> float | None:
    """First time after which |err| <= band*|ref| for good; None if violated within the final window."""
    t = np.asarray(t, float)
    outside = np.abs(err) > band * np.abs(ref)
    if not outside.any():
        return float(t[0]) if len(t) else None
    last = int(np.flatnonzero(outside)[-1])
    if t[last] > t[-1] - final_window_s:
        return None
    return float(t[last + 1])


def moving_rms(x: np.ndarray, n: int) -> np.ndarray:
    """Trailing moving RMS over n samples (shorter at the start)."""
    c = np.concatenate([[0.0], np.cumsum(np.asarray(x, float) ** 2)])
    idx = np.arange(1, len(x) + 1)
    lo = np.maximum(idx - n, 0)
    return np.sqrt((c[idx] - c[lo]) / (idx - lo))


def resync_time(t: np.ndarray, err: np.ndarray, ref: np.ndarray, t_fault: float, window_s: float = 1.0,
                band: float = 0.02) -> float | None:
    """Time after a fault at ``t_fault`` (s) until the twin is in sync again for good: the robust settling rule
    (1 s trailing moving RMS of the error within ``band`` |ref|) applied to the samples from the fault on,
    measured from the fault; None if it never re-syncs (or no sample lies after the fault)."""
    t = np.asarray(t, float)
    after = t >= t_fault
    if not after.any():
        return None
    Ts = float(t[1] - t[0]) if len(t) > 1 else 1.0
    rms = moving_rms(np.asarray(err, float), max(1, round(window_s / Ts)))
    settled = settling_time(t[after], rms[after], np.asarray(ref, float)[after], band)
    return None if settled is None else settled - float(t_fault)


def error_metrics(t: np.ndarray, ref: np.ndarray, twin: np.ndarray, after_s: float = 25.0,
                  window_s: float = 1.0) -> ErrorMetrics:
    """Metrics of e = ref - twin over aligned arrays (t in s, ref and twin in m)."""
    t = np.asarray(t, float)
    e = np.asarray(ref, float) - np.asarray(twin, float)
    if len(e) == 0:
        raise ValueError("no aligned samples to score")
    Ts = float(t[1] - t[0]) if len(t) > 1 else 1.0
    late = e[t >= after_s]
    n = max(1, round(window_s / Ts))
    return ErrorMetrics(
        mean_abs=float(np.mean(np.abs(e))),
        rms=float(np.sqrt(np.mean(e**2))),
        max_abs_after=float(np.max(np.abs(late))) if len(late) else None,
        settling_time_s=settling_time(t, e, ref),
        settling_time_robust_s=settling_time(t, moving_rms(e, n), ref),
    )
