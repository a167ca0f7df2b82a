"""Synchronization metrics on aligned sample series (definitions in docs/science.md, "Metrics").

e_k = y_k - y'_k at equal sample times k, against a reference y (the plant's true position or its
measurement). Settling time (the paper's definition): the first time after which |e| stays within 2 % of
|y|; ``None`` ("never") if |e| is outside the band at any sample of the final second. The robust variant
applies the same rule to the 1 s trailing moving RMS of e, so a single noise spike cannot set it.

Every sum here runs left to right over the samples in k order (``np.cumsum`` is sequential, unlike ``np.sum``'s
pairwise summation), so :mod:`twinsync.scoring.streaming`, which takes one sample at a time, computes the same floats
bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from twinsync.scoring.result import TwinMetrics

SYNC_BAND = 0.02  # in sync: |e| (or its 1 s RMS) within this share of |y| (the paper's 2 %)
SYNC_WINDOW_S = 1.0  # s, the robust rule's trailing window (and the final window that must stay in band)
#: s, the settling window: the steady-state figures (mean |e| after it, the headline's steady ratio) leave out the
#: samples at t < this from the run's start (the twin's start-up transient and the bound's, ~1.5 s on the paper's link)
SETTLE_WINDOW_S = 5.0


@dataclass(frozen=True)
class ErrorMetrics:
    mean_abs: float  # m
    rms: float  # m
    max_abs_after: float | None  # max |e| at t >= after_s, m (None: no sample that late)
    settling_time_s: float | None
    settling_time_robust_s: float | None
    mean_abs_steady: float | None = None  # m, mean |e| at t >= the settling window (None: no sample that late)

    def as_dict(self) -> dict:
        return asdict(self)


def running_sum(x: np.ndarray) -> float:
    """The sum of x added left to right (what a running total gives, one value at a time); 0.0 if empty."""
    return float(np.cumsum(x)[-1]) if len(x) else 0.0


def window_samples(t: np.ndarray, window_s: float = SYNC_WINDOW_S) -> int:
    """Samples in a trailing window of ``window_s`` (s), from the series' first period t[1] - t[0]."""
    Ts = float(t[1] - t[0]) if len(t) > 1 else 1.0
    return max(1, round(window_s / Ts))


def settling_time(t: np.ndarray, err: np.ndarray, ref: np.ndarray, band: float = SYNC_BAND,
                  final_window_s: float = SYNC_WINDOW_S) -> float | None:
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
    """Trailing moving RMS over n samples (shorter at the start), from the running sum of x^2 (left to right)."""
    x = np.asarray(x, float)
    c = np.concatenate([[0.0], np.cumsum(x * x)])
    idx = np.arange(1, len(x) + 1)
    lo = np.maximum(idx - n, 0)
    return np.sqrt((c[idx] - c[lo]) / (idx - lo))


def resync_time(t: np.ndarray, err: np.ndarray, ref: np.ndarray, t_fault: float, window_s: float = SYNC_WINDOW_S,
                band: float = SYNC_BAND, rms: np.ndarray | None = None) -> float | None:
    """Time after a fault at ``t_fault`` (s) until the twin is in sync again for good: the robust settling rule
    (1 s trailing moving RMS of the error within ``band`` |ref|) applied to the samples from the fault on,
    measured from the fault; None if it never re-syncs (or no sample lies after the fault). ``rms``: that moving
    RMS if already computed."""
    t = np.asarray(t, float)
    after = t >= t_fault
    if not after.any():
        return None
    if rms is None:
        rms = moving_rms(np.asarray(err, float), window_samples(t, window_s))
    settled = settling_time(t[after], rms[after], np.asarray(ref, float)[after], band)
    return None if settled is None else settled - float(t_fault)


def error_metrics(t: np.ndarray, ref: np.ndarray, twin: np.ndarray, after_s: float = 25.0,
                  window_s: float = SYNC_WINDOW_S, rms: np.ndarray | None = None,
                  settle_window_s: float = SETTLE_WINDOW_S) -> ErrorMetrics:
    """Metrics of e = ref - twin over aligned arrays (t in s, ref and twin in m); ``rms``: the moving RMS of e
    over ``window_s`` if already computed; the steady mean |e| over t >= ``settle_window_s`` (s)."""
    t = np.asarray(t, float)
    e = np.asarray(ref, float) - np.asarray(twin, float)
    if len(e) == 0:
        raise ValueError("no aligned samples to score")
    late = e[t >= after_s]
    steady = e[t >= settle_window_s]
    n = window_samples(t, window_s)
    return ErrorMetrics(
        mean_abs=running_sum(np.abs(e)) / len(e),
        rms=math.sqrt(running_sum(e * e) / len(e)),
        max_abs_after=float(np.max(np.abs(late))) if len(late) else None,
        settling_time_s=settling_time(t, e, ref),
        settling_time_robust_s=settling_time(t, moving_rms(e, n) if rms is None else rms, ref),
        mean_abs_steady=running_sum(np.abs(steady)) / len(steady) if len(steady) else None,
    )


def alarm_metrics(t: np.ndarray, err: np.ndarray, ref: np.ndarray, alarm: np.ndarray, t_fault: float | None = None,
                  window_s: float = SYNC_WINDOW_S, band: float = SYNC_BAND, rms: np.ndarray | None = None) -> dict:
    """How a twin's sync alarm (bool per sample) did against the truth (err = ref - y', m). In sync at a sample
    (by the truth): the 1 s trailing RMS of err within ``band`` |ref| (the robust settling rule).

    * ``alarms_raised``: rising edges over the run.
    * ``false_alarms``: edges raised while the twin had been in sync at every sample of the window before (the
      span the alarm's own test looks at: nothing in it justified an alarm); ``in_sync_hours``, the time during
      which an edge would have been false, and ``false_alarms_per_hour`` their ratio (None for no such time).
    * with a fault at ``t_fault`` (s): ``alarm_latency_s``, the first edge at or after it minus ``t_fault``
      (0 if the alarm was already up; None if none came); ``lost_sync_s``, when the twin first left sync after
      the fault (None: it never did); ``missed_alarm``, lost sync and no alarm.

    ``rms``: the moving RMS of err over ``window_s`` if already computed.
    """
    t = np.asarray(t, float)
    e = np.asarray(err, float)
    ref = np.asarray(ref, float)
    alarm = np.asarray(alarm, bool)
    edges = np.flatnonzero(alarm & ~np.concatenate([[False], alarm[:-1]]))
    Ts = float(t[1] - t[0]) if len(t) > 1 else 1.0
    n = window_samples(t, window_s)
    out_of_sync = (moving_rms(e, n) if rms is None else rms) > band * np.abs(ref)
    recent = np.concatenate([[0], np.cumsum(out_of_sync)])  # out-of-sync samples over the window up to each one
    idx = np.arange(1, len(t) + 1)
    quiet = (recent[idx] - recent[np.maximum(idx - n - 1, 0)] == 0) & (idx > n)  # in sync the whole window
    false = int(np.count_nonzero(quiet[edges]))
    hours = float(np.count_nonzero(quiet)) * Ts / 3600.0
    out: dict = {"alarms_raised": int(len(edges)), "false_alarms": false, "in_sync_hours": hours,
                 "false_alarms_per_hour": false / hours if hours > 0 else None}
    if t_fault is not None:
        after = t >= t_fault
        t_edge = t[edges]
        first = t_edge[t_edge >= t_fault]
        i_fault = int(np.argmax(after))
        up_at_fault = bool(after.any() and alarm[i_fault] and i_fault not in set(edges.tolist()))
        latency = 0.0 if up_at_fault else (float(first[0]) - float(t_fault) if len(first) else None)
        lost = np.flatnonzero(out_of_sync[after])
        lost_s = float(t[after][lost[0]]) - float(t_fault) if len(lost) else None
        out.update(alarm_latency_s=latency, lost_sync_s=lost_s, missed_alarm=lost_s is not None and latency is None)
    return out


def fault_metrics(t: np.ndarray, fault: np.ndarray, t_fault: float | None = None) -> dict:
    """How a twin's fault detector (bool per sample, :mod:`twinsync.monitor.fault`) did against the plant's fault
    onset ``t_fault`` (s; None: the run has no fault): ``detections``, its rising edges; ``false_detections``, those
    before the onset (all, without a fault), over ``fault_free_hours`` (the time before it), and their rate
    ``false_detections_per_hour``; with a fault, ``detection_latency_s``, the first edge at or after the onset minus
    the onset (0: the flag was already up; None: none came), and ``missed_detection``."""
    t, fault = np.asarray(t, float), np.asarray(fault, bool)
    edges = t[np.flatnonzero(fault & ~np.concatenate([[False], fault[:-1]]))]
    Ts = float(t[1] - t[0]) if len(t) > 1 else 1.0
    before = t < t_fault if t_fault is not None else np.ones(len(t), bool)
    hours = float(np.count_nonzero(before)) * Ts / 3600.0
    false = int(np.count_nonzero(edges < t_fault)) if t_fault is not None else len(edges)
    out: dict = {"detections": len(edges), "false_detections": false, "fault_free_hours": hours,
                 "false_detections_per_hour": false / hours if hours > 0 else None}
    if t_fault is not None:
        after = edges[edges >= t_fault]
        i_fault = int(np.argmax(~before)) if (~before).any() else None
        latency = 0.0 if i_fault is not None and i_fault > 0 and fault[i_fault - 1] and fault[i_fault] else (
            float(after[0]) - float(t_fault) if len(after) else None)
        out.update(detection_latency_s=latency, missed_detection=latency is None)
    return out


def score(t: np.ndarray, r_true: np.ndarray, y_meas: np.ndarray, y_twin: np.ndarray,
          fault_t: float | None = None, alarm: np.ndarray | None = None, fault: np.ndarray | None = None
          ) -> TwinMetrics:
    """The metrics of one twin against the true and the measured position (a
    :class:`~twinsync.scoring.forms.ScoreSeries`); with a fault at ``fault_t`` (s), also the time the twin took to
    re-sync after it; with the twin's ``alarm`` (bool per
    sample), how its sync alarm did (:func:`~twinsync.scoring.metrics.alarm_metrics`); with its fault detector's
    ``fault`` flag (bool per sample), how that did (:func:`fault_metrics`)."""
    e = np.asarray(r_true, float) - np.asarray(y_twin, float)
    rms = moving_rms(e, window_samples(t))  # the true error's 1 s moving RMS, shared by the rules that use it
    vs_true = error_metrics(t, r_true, y_twin, rms=rms)
    vs_meas = error_metrics(t, y_meas, y_twin)
    extra = {} if fault_t is None else {"resync_time_s": resync_time(t, e, r_true, fault_t, rms=rms)}
    if alarm is not None:
        extra.update(alarm_metrics(t, e, r_true, alarm, fault_t, rms=rms))
    if fault is not None:
        extra.update(fault_metrics(t, fault, fault_t))
    return TwinMetrics(
        mean_abs_error_true=vs_true.mean_abs, mean_abs_error_measured=vs_meas.mean_abs,
        rms_error_true=vs_true.rms, rms_error_measured=vs_meas.rms,
        max_abs_error_after_25s_true=vs_true.max_abs_after,
        settling_time_s=vs_true.settling_time_s, settling_time_robust_s=vs_true.settling_time_robust_s,
        settling_time_measured_s=vs_meas.settling_time_s,
        settling_time_robust_measured_s=vs_meas.settling_time_robust_s,
        mean_abs_error_true_steady=vs_true.mean_abs_steady,
        **extra,
    )


__all__ = ["ErrorMetrics", "SETTLE_WINDOW_S", "SYNC_BAND", "SYNC_WINDOW_S", "alarm_metrics", "error_metrics",
           "fault_metrics", "moving_rms", "resync_time", "running_sum", "score", "settling_time", "window_samples"]
