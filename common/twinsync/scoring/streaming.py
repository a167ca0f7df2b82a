"""Streaming scoring: the metrics of :mod:`twinsync.scoring.metrics` (and the plant and link figures of a run's result)
from one aligned sample at a time, in k order, with O(1) state -- running sums, a few times and flags, and one
trailing window of n + 1 running sums for the 1 s moving RMS (n samples of ``SYNC_WINDOW_S``).

The numbers are those of the batch functions bit for bit: every sum is the same left-to-right float sum (the
batch takes ``np.cumsum``), and every rule is a comparison of the same floats (tests/test_scoring.py checks
random and real series, sample by sample, against :func:`twinsync.scoring.metrics.score`).
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from twinsync.scoring.metrics import SETTLE_WINDOW_S, SYNC_BAND, SYNC_WINDOW_S
from twinsync.scoring.result import LinkPeriod, TwinMetrics


class Settling:
    """The paper's settling rule over a stream of (t, v, ref): the first time after which |v| <= band |ref| for
    good; None if it was outside the band at a sample of the final ``final_window_s`` (s) or never had a sample
    (:func:`twinsync.scoring.metrics.settling_time`)."""

    __slots__ = ("band", "final_window_s", "first_t", "last_t", "out_t", "after_out_t", "_prev_out")

    def __init__(self, band: float = SYNC_BAND, final_window_s: float = SYNC_WINDOW_S) -> None:
        self.band, self.final_window_s = band, final_window_s
        self.first_t: float | None = None  # s, the first sample's time
        self.last_t = 0.0  # s, the newest sample's time
        self.out_t: float | None = None  # s, the last sample outside the band
        self.after_out_t: float | None = None  # s, the sample right after it
        self._prev_out = False

    def add(self, t: float, v: float, ref: float) -> bool:
        """Take one sample; whether it is outside the band."""
        if self.first_t is None:
            self.first_t = t
        if self._prev_out:
            self.after_out_t = t
        out = abs(v) > self.band * abs(ref)
        if out:
            self.out_t = t
        self._prev_out = out
        self.last_t = t
        return out

    def add_many(self, t: np.ndarray, v: np.ndarray, ref: np.ndarray) -> None:
        """:meth:`add` of each sample in turn (float64 arrays)."""
        if not len(t):
            return
        if self.first_t is None:
            self.first_t = float(t[0])
        out = np.abs(v) > self.band * np.abs(ref)
        after = np.flatnonzero(out[:-1])  # a sample right after one outside: the next one's time
        if len(after):
            self.after_out_t = float(t[after[-1] + 1])
        elif self._prev_out:
            self.after_out_t = float(t[0])
        outs = np.flatnonzero(out)
        if len(outs):
            self.out_t = float(t[outs[-1]])
        self._prev_out = bool(out[-1])
        self.last_t = float(t[-1])

    def value(self) -> float | None:
        if self.first_t is None:
            return None
        if self.out_t is None:
            return float(self.first_t)
        if self.out_t > self.last_t - self.final_window_s:
            return None
        return float(self.after_out_t)


class MovingRms:
    """Trailing moving RMS over the last n samples (fewer at the start): the running sum of x^2 and the n + 1
    newest values of it (:func:`twinsync.scoring.metrics.moving_rms`). ``n`` may be set after the first sample (a
    series' window comes from its first period): one sample's RMS does not depend on it."""

    __slots__ = ("_sums", "_total", "_count", "n")

    def __init__(self, n: int | None = None) -> None:
        self.n = n
        self._sums: deque[float] = deque([0.0], maxlen=None if n is None else n + 1)
        self._total = 0.0
        self._count = 0

    def set_window(self, n: int) -> None:
        self.n = n
        self._sums = deque(self._sums, maxlen=n + 1)

    def add(self, x: float) -> float:
        """Take one value; the RMS of the window ending at it."""
        self._total += x * x
        self._sums.append(self._total)
        self._count += 1
        span = self._count if self.n is None else min(self._count, self.n)
        return math.sqrt((self._total - self._sums[0]) / span)

    def add_many(self, x: np.ndarray) -> np.ndarray:
        """:meth:`add` of each value in turn (a float64 array, the window set); the RMS of each window."""
        n, m = self.n, len(x)
        if not m:
            return np.empty(0)
        held = np.fromiter(self._sums, float, len(self._sums))
        totals = np.cumsum(np.concatenate(([self._total], x * x)))[1:]  # left to right, as += does
        both = np.concatenate((held, totals))
        i = np.arange(m)
        first = np.maximum(0, len(held) + i - n)  # the oldest running sum the window holds after each
        span = np.minimum(self._count + 1 + i, n)
        rms = np.sqrt((totals - both[first]) / span)
        self._total = float(totals[-1])
        self._count += m
        self._sums = deque(both[-(n + 1):].tolist(), maxlen=n + 1)
        return rms


@dataclass
class ErrorStream:
    """:class:`twinsync.scoring.metrics.ErrorMetrics` of e = ref - twin, one sample at a time (t must be fed with the
    RMS window set once the second sample is in: :class:`TwinScore` does)."""

    after_s: float = 25.0
    n: int = 0
    sum_abs: float = 0.0  # m, left to right
    sum_sq: float = 0.0  # m^2, left to right
    max_after: float | None = None  # m
    settle_window_s: float = SETTLE_WINDOW_S  # s, the steady sums take the samples at t >= it
    n_steady: int = 0
    sum_abs_steady: float = 0.0  # m, left to right
    settling: Settling = field(default_factory=Settling)
    robust: Settling = field(default_factory=Settling)
    rms: MovingRms = field(default_factory=MovingRms)

    def add(self, t: float, ref: float, twin: float) -> tuple[float, float]:
        """Take one sample; (e, the moving RMS of e up to it)."""
        e = ref - twin
        a = abs(e)
        self.n += 1
        self.sum_abs += a
        self.sum_sq += e * e
        if t >= self.after_s and (self.max_after is None or a > self.max_after):
            self.max_after = a
        if t >= self.settle_window_s:
            self.n_steady += 1
            self.sum_abs_steady += a
        self.settling.add(t, e, ref)
        m = self.rms.add(e)
        self.robust.add(t, m, ref)
        return e, m

    def add_many(self, t: np.ndarray, ref: np.ndarray, twin: np.ndarray) -> np.ndarray:
        """:meth:`add` of each sample in turn (float64 arrays, the RMS window set); the moving RMS of e at each."""
        e = ref - twin
        a = np.abs(e)
        self.n += len(e)
        self.sum_abs = float(np.cumsum(np.concatenate(([self.sum_abs], a)))[-1])  # left to right, as += does
        self.sum_sq = float(np.cumsum(np.concatenate(([self.sum_sq], e * e)))[-1])
        late = a[t >= self.after_s]
        if len(late) and (self.max_after is None or late.max() > self.max_after):
            self.max_after = float(late.max())
        steady = a[t >= self.settle_window_s]
        if len(steady):
            self.n_steady += len(steady)
            self.sum_abs_steady = float(np.cumsum(np.concatenate(([self.sum_abs_steady], steady)))[-1])
        self.settling.add_many(t, e, ref)
        m = self.rms.add_many(e)
        self.robust.add_many(t, m, ref)
        return m

    def metrics(self) -> dict:
        """mean_abs, rms, max_abs_after, settling_time_s, settling_time_robust_s, mean_abs_steady (as
        ErrorMetrics.as_dict)."""
        if not self.n:
            raise ValueError("no aligned samples to score")
        return {"mean_abs": self.sum_abs / self.n, "rms": math.sqrt(self.sum_sq / self.n),
                "max_abs_after": self.max_after, "settling_time_s": self.settling.value(),
                "settling_time_robust_s": self.robust.value(),
                "mean_abs_steady": self.sum_abs_steady / self.n_steady if self.n_steady else None}


class AlarmStream:
    """:func:`twinsync.scoring.metrics.alarm_metrics` one sample at a time: rising edges, edges raised while the twin
    had been in sync over the whole window before (a run of n + 1 samples in sync), the time in such quiet, and
    with a fault the alarm latency and when sync was lost."""

    def __init__(self, t_fault: float | None, band: float = SYNC_BAND) -> None:
        self.t_fault, self.band = t_fault, band
        self.n: int | None = None  # the RMS window, samples
        self.prev = False
        self.edges = self.false = self.quiet = 0
        self.in_sync_run = 0  # samples in sync up to the newest
        self.seen_fault = False
        self.up_at_fault = False
        self.edge_after_t: float | None = None  # s, the first edge at or after the fault
        self.lost_t: float | None = None  # s, the first sample out of sync at or after the fault

    def add(self, t: float, rms: float, ref: float, alarm: bool) -> None:
        edge = alarm and not self.prev
        self.prev = alarm
        out = rms > self.band * abs(ref)
        self.in_sync_run = 0 if out else self.in_sync_run + 1
        quiet = self.n is not None and self.in_sync_run >= self.n + 1
        self.edges += edge
        self.quiet += quiet
        self.false += edge and quiet
        if self.t_fault is not None and t >= self.t_fault:
            if not self.seen_fault:
                self.seen_fault, self.up_at_fault = True, alarm and not edge
            if edge and self.edge_after_t is None:
                self.edge_after_t = t
            if out and self.lost_t is None:
                self.lost_t = t

    def add_many(self, t: np.ndarray, rms: np.ndarray, ref: np.ndarray, alarm: np.ndarray) -> None:
        """:meth:`add` of each sample in turn (float64 arrays, ``alarm`` bool)."""
        m = len(t)
        if not m:
            return
        prev = np.concatenate(([self.prev], alarm[:-1]))
        edge = alarm & ~prev
        self.prev = bool(alarm[-1])
        out = rms > self.band * np.abs(ref)
        i = np.arange(m)
        last_out = np.maximum.accumulate(np.where(out, i, -1))
        run = np.where(last_out >= 0, i - last_out, self.in_sync_run + 1 + i)
        quiet = run >= self.n + 1 if self.n is not None else np.zeros(m, bool)
        self.in_sync_run = int(run[-1])
        self.edges += int(np.count_nonzero(edge))
        self.quiet += int(np.count_nonzero(quiet))
        self.false += int(np.count_nonzero(edge & quiet))
        if self.t_fault is not None:
            after = t >= self.t_fault
            if after.any():
                if not self.seen_fault:
                    j = int(np.argmax(after))
                    self.seen_fault, self.up_at_fault = True, bool(alarm[j] and not edge[j])
                if self.edge_after_t is None and (edge & after).any():
                    self.edge_after_t = float(t[np.argmax(edge & after)])
                if self.lost_t is None and (out & after).any():
                    self.lost_t = float(t[np.argmax(out & after)])

    def metrics(self, Ts: float) -> dict:
        hours = float(self.quiet) * Ts / 3600.0
        out: dict = {"alarms_raised": self.edges, "false_alarms": self.false, "in_sync_hours": hours,
                     "false_alarms_per_hour": self.false / hours if hours > 0 else None}
        if self.t_fault is not None:
            t_fault = float(self.t_fault)
            latency = 0.0 if self.up_at_fault else (
                float(self.edge_after_t) - t_fault if self.edge_after_t is not None else None)
            lost_s = float(self.lost_t) - t_fault if self.lost_t is not None else None
            out.update(alarm_latency_s=latency, lost_sync_s=lost_s, missed_alarm=lost_s is not None and latency is None)
        return out


class FaultStream:
    """:func:`twinsync.scoring.metrics.fault_metrics` one sample at a time: the detector's rising edges, those before
    the fault's onset, the samples before it, the first edge at or after it and whether the flag was up at it."""

    def __init__(self, t_fault: float | None) -> None:
        self.t_fault = t_fault
        self.prev = False
        self.edges = self.false = self.before = 0
        self.seen_fault = self.up_at_fault = False
        self.edge_after_t: float | None = None  # s

    def add(self, t: float, fault: bool) -> None:
        edge = fault and not self.prev
        self.edges += edge
        if self.t_fault is None or t < self.t_fault:
            self.before += 1
            self.false += edge
        else:
            if not self.seen_fault:
                self.seen_fault, self.up_at_fault = True, self.prev and fault
            if edge and self.edge_after_t is None:
                self.edge_after_t = t
        self.prev = fault

    def add_many(self, t: np.ndarray, fault: np.ndarray) -> None:
        """:meth:`add` of each sample in turn (float64 ``t``, bool ``fault``)."""
        if not len(t):
            return
        prev = np.concatenate(([self.prev], fault[:-1]))
        edge = fault & ~prev
        before = t < self.t_fault if self.t_fault is not None else np.ones(len(t), bool)
        self.edges += int(np.count_nonzero(edge))
        self.before += int(np.count_nonzero(before))
        self.false += int(np.count_nonzero(edge & before))
        if not before.all():
            j = int(np.argmax(~before))
            if not self.seen_fault:
                self.seen_fault, self.up_at_fault = True, bool(prev[j] and fault[j])
            if self.edge_after_t is None and (edge & ~before).any():
                self.edge_after_t = float(t[np.argmax(edge & ~before)])
        self.prev = bool(fault[-1])

    def metrics(self, Ts: float) -> dict:
        hours = float(self.before) * Ts / 3600.0
        out: dict = {"detections": self.edges, "false_detections": self.false, "fault_free_hours": hours,
                     "false_detections_per_hour": self.false / hours if hours > 0 else None}
        if self.t_fault is not None:
            latency = 0.0 if self.up_at_fault else (
                float(self.edge_after_t) - float(self.t_fault) if self.edge_after_t is not None else None)
            out.update(detection_latency_s=latency, missed_detection=latency is None)
        return out


class TwinScore:
    """One twin's metrics against the true and the measured position, one aligned sample at a time in k order:
    the metrics of :func:`twinsync.scoring.metrics.score` (with ``fault_t``, the re-sync time; with ``alarm``, the alarm
    metrics; with ``detector``, the fault detector's); a :class:`~twinsync.scoring.forms.TwinScoring`. ``add_many``
    is for speed only (the evaluator's lockstep batches), justified by bench/bench_forms.py: a run scored in batches
    of 256 at 0.61 us a sample against 1.61 us one by one (RunScore, 2.6x)."""

    def __init__(self, fault_t: float | None = None, alarm: bool = True, window_s: float = SYNC_WINDOW_S,
                 detector: bool = False) -> None:
        self.fault_t, self.window_s = fault_t, window_s
        self.true, self.meas = ErrorStream(), ErrorStream()
        self.resync = Settling()
        self.alarm = AlarmStream(fault_t) if alarm else None
        self.fault = FaultStream(fault_t) if detector else None  # with the fault detector's flags
        self.t0: float | None = None
        self.Ts = 1.0  # s, the series' first period (t[1] - t[0]); 1.0 for one sample

    def add(self, t: float, r: float, y: float, y_twin: float, alarm: bool = False, fault: bool = False) -> None:
        if self.t0 is None:
            self.t0 = t
        elif self.true.n == 1:  # the second sample: the series' period, and the RMS window from it
            self.Ts = float(t - self.t0)
            n = max(1, round(self.window_s / self.Ts))
            for s in (self.true.rms, self.meas.rms):
                s.set_window(n)
            if self.alarm is not None:
                self.alarm.n = n
        _, rms = self.true.add(t, r, y_twin)
        self.meas.add(t, y, y_twin)
        if self.fault_t is not None and t >= self.fault_t:
            self.resync.add(t, rms, r)
        if self.alarm is not None:
            self.alarm.add(t, rms, r, alarm)
        if self.fault is not None:
            self.fault.add(t, fault)

    def add_many(self, t: np.ndarray, r: np.ndarray, y: np.ndarray, y_twin: np.ndarray, alarm: np.ndarray,
                 fault: np.ndarray | None = None) -> None:
        """:meth:`add` of each sample in turn (float64 arrays, ``alarm`` and ``fault`` bool; the first two samples
        taken)."""
        rms = self.true.add_many(t, r, y_twin)
        self.meas.add_many(t, y, y_twin)
        if self.fault_t is not None:
            after = t >= self.fault_t
            self.resync.add_many(t[after], rms[after], r[after])
        if self.alarm is not None:
            self.alarm.add_many(t, rms, r, alarm)
        if self.fault is not None:
            self.fault.add_many(t, np.zeros(len(t), bool) if fault is None else fault)

    def metrics(self) -> TwinMetrics:
        vs_true, vs_meas = self.true.metrics(), self.meas.metrics()
        extra: dict = {}
        if self.fault_t is not None:
            settled = self.resync.value()
            extra["resync_time_s"] = None if settled is None else settled - float(self.fault_t)
        if self.alarm is not None:
            extra.update(self.alarm.metrics(self.Ts))
        if self.fault is not None:
            extra.update(self.fault.metrics(self.Ts))
        return TwinMetrics(
            mean_abs_error_true=vs_true["mean_abs"], mean_abs_error_measured=vs_meas["mean_abs"],
            rms_error_true=vs_true["rms"], rms_error_measured=vs_meas["rms"],
            max_abs_error_after_25s_true=vs_true["max_abs_after"],
            settling_time_s=vs_true["settling_time_s"], settling_time_robust_s=vs_true["settling_time_robust_s"],
            settling_time_measured_s=vs_meas["settling_time_s"],
            settling_time_robust_measured_s=vs_meas["settling_time_robust_s"],
            mean_abs_error_true_steady=vs_true["mean_abs_steady"],
            **extra,
        )


@dataclass
class _Period:
    k0: int
    label: str
    n: int = 0
    sum_abs: float = 0.0
    sum_sq: float = 0.0


# samples a link change may come after the twin's output passed its first sample: the proxy's messages reach the
# evaluator on their own connection, which in lockstep can lag the twin's by what the socket buffers hold (a
# change 1,024 samples late was seen under load); 8,192 pending (k, e) pairs are well under a megabyte
LINK_CHANGE_LAG = 8192


class LinkPeriods:
    """:func:`twinsync.logs.run_log.link_periods` one sample at a time: per profile span (from its first sample k0),
    the samples scored in it and running sums of |e| and e^2. A sample is counted into its span ``delay`` samples
    after it was scored (kept meanwhile), so a change may come that late -- a proxy behind the plant names a k0
    the twin's output has passed -- (:meth:`accepts`); a later change for the same k0 replaces the earlier one.
    State: one span per change and ``delay`` samples, nothing that grows with the run."""

    def __init__(self, Ts: float, delay: int = LINK_CHANGE_LAG) -> None:
        self.Ts, self.delay = Ts, delay
        self._starts: list[int] = []
        self._spans: list[_Period] = []
        self._pending: deque[tuple[int, float]] = deque()  # (round(t / Ts), e) scored, not counted yet
        self.counted_k: int | None = None  # the newest round(t / Ts) counted into a span

    def accepts(self, k0: int) -> bool:
        """Whether a change from sample k0 on can still be taken: no sample at or after k0 was counted yet."""
        return self.counted_k is None or k0 > self.counted_k

    def change(self, k0: int, label: str) -> None:
        i = bisect.bisect_left(self._starts, k0)
        if i < len(self._starts) and self._starts[i] == k0:
            self._spans[i].label = label
        else:
            self._starts.insert(i, k0)
            self._spans.insert(i, _Period(k0, label))

    def add(self, t: float, e: float) -> None:
        self._pending.append((round(t / self.Ts), e))
        if len(self._pending) > self.delay:
            self._count(*self._pending.popleft())

    def add_many(self, t: np.ndarray, e: np.ndarray) -> None:
        """:meth:`add` of each sample in turn (float64 arrays)."""
        pending = self._pending
        pending.extend(zip(np.rint(t / self.Ts).astype(np.int64).tolist(), e.tolist(), strict=True))
        if len(pending) > self.delay:
            self._count_many([pending.popleft() for _ in range(len(pending) - self.delay)])

    def _count_many(self, entries: list[tuple[int, float]]) -> None:
        """:meth:`_count` of each (k, e) in turn."""
        if not entries:
            return
        ks = np.array([k for k, _ in entries], dtype=np.int64)
        es = np.array([e for _, e in entries], dtype=float)
        top = int(ks.max())
        self.counted_k = top if self.counted_k is None else max(self.counted_k, top)
        span = np.searchsorted(np.array(self._starts, dtype=np.int64), ks, side="right") - 1
        for i in sorted(set(span[span >= 0].tolist())):  # (np.unique's first call imports numpy.ma: 13 ms)
            sel = es[span == i]
            p = self._spans[i]
            p.n += len(sel)
            p.sum_abs = float(np.cumsum(np.concatenate(([p.sum_abs], np.abs(sel))))[-1])  # left to right
            p.sum_sq = float(np.cumsum(np.concatenate(([p.sum_sq], sel * sel)))[-1])

    def _count(self, k: int, e: float) -> None:
        self.counted_k = k if self.counted_k is None else max(self.counted_k, k)
        i = bisect.bisect_right(self._starts, k) - 1
        if i >= 0:
            p = self._spans[i]
            p.n += 1
            p.sum_abs += abs(e)
            p.sum_sq += e * e

    def periods(self) -> list[LinkPeriod]:
        """Every span's figures (the run is over: the samples kept are counted first)."""
        self._count_many(list(self._pending))
        self._pending.clear()
        return [LinkPeriod(from_k=p.k0, from_s=p.k0 * self.Ts, network=p.label, samples=p.n,
                           mean_abs_error_true=p.sum_abs / p.n if p.n else None,
                           rms_error_true=math.sqrt(p.sum_sq / p.n) if p.n else None) for p in self._spans]


@dataclass(frozen=True)
class Scored:
    """What a run's result takes from its aligned samples (:func:`twinsync.logs.run_log.result_of`)."""

    samples: int
    saturation_fraction: float
    beam: dict
    metrics: TwinMetrics  # the twin's, as :func:`twinsync.scoring.metrics.score` gives them
    link_periods: list[LinkPeriod]


class RunScore:
    """A whole run's scoring, one aligned sample (truth + twin output) at a time in k order: the twin's metrics,
    the plant's saturation fraction and beam report, and the link periods -- what the batch
    :func:`twinsync.logs.run_log.run_result` computes from arrays, bit for bit."""

    def __init__(self, Ts: float, theta_max: float, fault_t: float | None = None, alarm: bool = True,
                 detector: bool = False) -> None:
        self.theta_max = theta_max
        self.twin = TwinScore(fault_t, alarm, detector=detector)
        self.links = LinkPeriods(Ts)
        self.samples = self.saturated = self.off_beam = 0
        self.first_off_beam_s: float | None = None

    def add(self, t: float, r: float, y: float, u: float, off_beam: bool, y_twin: float, alarm: bool,
            fault: bool = False) -> None:
        self.samples += 1
        self.saturated += abs(u) >= self.theta_max
        if off_beam:
            self.off_beam += 1
            if self.first_off_beam_s is None:
                self.first_off_beam_s = float(t)
        self.twin.add(t, r, y, y_twin, alarm, fault)
        self.links.add(t, r - y_twin)

    def add_many(self, t: list, r: list, y: list, u: list, off_beam: list, y_twin: list, alarm: list,
                 fault: list | None = None) -> None:
        """:meth:`add` of each aligned sample in turn (lists, in k order): the same state, bit for bit (every sum
        the same left-to-right float sum, numpy's cumsum; every rule the same comparison of the same floats)."""
        w = 0
        while w < len(t) and self.twin.true.n < 2:  # the first two samples set the series' period and window
            self.add(t[w], r[w], y[w], u[w], off_beam[w], y_twin[w], alarm[w], bool(fault and fault[w]))
            w += 1
        if w == len(t):
            return
        T, R, Y, U, YT = (np.array(c[w:], dtype=float) for c in (t, r, y, u, y_twin))
        off = np.array(off_beam[w:], dtype=bool)
        self.samples += len(T)
        self.saturated += int(np.count_nonzero(np.abs(U) >= self.theta_max))
        if off.any():
            self.off_beam += int(np.count_nonzero(off))
            if self.first_off_beam_s is None:
                self.first_off_beam_s = float(T[np.argmax(off)])
        self.twin.add_many(T, R, Y, YT, np.array(alarm[w:], dtype=bool),
                           None if fault is None else np.array(fault[w:], dtype=bool))
        self.links.add_many(T, R - YT)

    def scored(self) -> Scored:
        """The run's figures so far; ValueError without a sample."""
        return Scored(self.samples, self.saturated / self.samples if self.samples else 0.0,
                      {"samples_off_beam": self.off_beam, "first_off_beam_s": self.first_off_beam_s},
                      self.twin.metrics(), self.links.periods())


__all__ = ["AlarmStream", "ErrorStream", "FaultStream", "LINK_CHANGE_LAG", "LinkPeriods", "MovingRms", "RunScore",
           "Scored", "Settling", "TwinScore"]
