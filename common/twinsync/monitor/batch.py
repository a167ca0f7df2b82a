"""The sync test (:class:`twinsync.monitor.health.SyncMonitor`) over B runs whose packets arrive in order.

The monitor does not feed back into the twin, so it runs after the twins, over their whole outputs. With packets
in order (:mod:`twinsync.link.schedule`) the scalar monitor's running sums see, per tick, the residuals of the
packets arriving then in increasing sample order (a packet of the tick itself last, at the output), then the
expiry of the residuals a window behind the newest, oldest first: the same additions and subtractions here, per
run, in the same order (so the float sums are the same numbers). A packet older than the outputs kept (``keep``)
has no residual, as in the scalar monitor.

A form for speed only (the Monte Carlo's monitors), justified by bench/bench_forms.py: 0.25 ms a 10 s run in a batch
of 64 against 1.14 ms on a SyncMonitor per run (4.6x); the sums over the merged events (not a padded grid of slots
per tick) by bench/bench_montecarlo.py's vectorised runs per CPU-s, old and new alternated.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from twinsync.monitor.forms import stack_tests
from twinsync.monitor.health import SyncMonitor


@dataclass(frozen=True)
class MonitorOut:
    """Per run and tick (arrays (B, n)), or per twin at one tick ((B,): :class:`twinsync.twins.online.OnlineMonitor`):
    the test statistic and estimated sync error (NaN: cannot tell), and the alarm; a
    :class:`~twinsync.monitor.forms.HealthOut`."""

    health: np.ndarray
    sync_est: np.ndarray  # m
    alarm: np.ndarray  # bool


def monitor_batch(monitors: list[SyncMonitor], y: np.ndarray, y_twin: np.ndarray, arrival: np.ndarray
                  ) -> MonitorOut:
    """The monitor of each run (fresh ``monitors``, one per run: their constants are read, their state unused)
    over the twins' outputs ``y_twin`` (B, n), the measurements ``y`` (B, n) and each sample's arrival tick
    (B, n; -1: never) of in-order schedules."""
    b, n = y.shape
    n_window, min_n, keep, limit, r_var, band, z = stack_tests(monitors)
    res = np.minimum(np.maximum(y - y_twin, -limit[:, None]), limit[:, None])  # clipped residual per sample
    j_idx = np.arange(n)
    eligible = (arrival >= 0) & (j_idx[None, :] >= arrival - keep)  # the output of j is still kept on arrival
    lens = eligible.sum(axis=1)
    width = max(1, int(lens.max()))
    ej = np.zeros((b, width), dtype=np.int64)  # eligible samples, increasing (= arrival order)
    ea = np.full((b, width), n, dtype=np.int64)  # their arrival ticks (n: padding, never)
    for i in range(b):
        js = np.flatnonzero(eligible[i])
        ej[i, : len(js)] = js
        ea[i, : len(js)] = arrival[i, js]
    # each residual's expiry tick: the first tick, at or after its arrival, whose newest residual is a window
    # ahead of it (the newest residual per tick is known up front: the adds are in order)
    newest = np.full((b, n + 1), -1, dtype=np.int64)
    real = ea < n
    rr, cc = np.nonzero(real)  # row-major: per row increasing sample, so non-decreasing arrival
    cell = rr * (n + 1) + ea[rr, cc]
    top = np.append(cell[1:] != cell[:-1], True)[: cell.size]  # the last (largest) sample at its (run, tick)
    newest.ravel()[cell[top]] = ej[rr, cc][top]
    newest = np.maximum.accumulate(newest[:, :n], axis=1)
    ex = np.full((b, width), n, dtype=np.int64)
    for i in range(b):
        m = int(lens[i])
        ex[i, :m] = np.maximum(ea[i, :m], np.searchsorted(newest[i], ej[i, :m] + n_window, side="left"))
    # the running sums as one sequence of additions per run: its adds and expiries merged by tick, a tick's adds
    # (increasing sample) before its expiries (increasing sample); the padding (tick n) sorts last, never read
    rows = np.arange(b)[:, None]
    key = np.concatenate([2 * ea, 2 * ex + 1], axis=1)
    order = np.argsort(key, axis=1, kind="stable")  # stable: increasing sample among a tick's adds or expiries
    r_val, y_val = res[rows, ej], y_twin[rows, ej]
    adds, expiries = _per_tick(ea, n), _per_tick(ex, n)
    last = np.cumsum(adds + expiries, axis=1) - 1  # per tick, the index of its last event in order (-1: none yet)
    sum_r, sum_y = (np.where(last >= 0, np.take_along_axis(np.cumsum(np.concatenate([v, -v], axis=1)[rows, order],
                                                                     axis=1), np.maximum(last, 0), axis=1), 0.0)
                    for v in (r_val, y_val))  # cumsum: left to right, as the scalar sums; 0.0 before any event
    count = np.cumsum(adds - expiries, axis=1)  # integers: any order
    ticks = np.arange(n)[None, :]
    cannot = (count < min_n) | (newest <= ticks - keep)
    nn = np.maximum(count, 1)
    est = np.abs(sum_r / nn)
    bb = band[:, None] * np.abs(sum_y / nn)
    thr = bb + z[:, None] * np.sqrt(r_var[:, None] / nn)
    # the alarm latch: raised when est > thr, cleared when est <= b, else (or when it cannot tell) held
    event = np.where(cannot, -1, np.where(est > thr, 1, np.where(est <= bb, 0, -1)))
    last = np.where(event >= 0, ticks, -1)
    last = np.maximum.accumulate(last, axis=1)
    alarm = np.where(last >= 0, event[np.arange(b)[:, None], np.maximum(last, 0)] == 1, False)
    return MonitorOut(np.where(cannot, np.nan, est / thr), np.where(cannot, np.nan, est), alarm)


def _per_tick(tick: np.ndarray, n: int) -> np.ndarray:
    """(B, n): how many entries of each row fall on each tick (tick n: padding, not counted)."""
    b = tick.shape[0]
    flat = (tick + (n + 1) * np.arange(b)[:, None]).ravel()
    return np.bincount(flat, minlength=b * (n + 1)).reshape(b, n + 1)[:, :n]


__all__ = ["MonitorOut", "monitor_batch"]
