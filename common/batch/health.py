"""The sync test (:class:`twinsync.health.SyncMonitor`) over B runs whose packets arrive in order.

The monitor does not feed back into the twin, so it runs after the twins, over their whole outputs. With packets
in order (:mod:`twinsync.batch.link`) the scalar monitor's running sums see, per tick, the residuals of the
packets arriving then in increasing sample order (a packet of the tick itself last, at the output), then the
expiry of the residuals a window behind the newest, oldest first: the same additions and subtractions here, per
run, in the same order (so the float sums are the same numbers). A packet older than the outputs kept (``keep``)
has no residual, as in the scalar monitor.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from twinsync.health import SyncMonitor


@dataclass(frozen=True)
class MonitorOut:
    """Per run and tick: the test statistic and estimated sync error (NaN: cannot tell), and the alarm."""

    health: np.ndarray  # (B, n)
    sync_est: np.ndarray  # (B, n), m
    alarm: np.ndarray  # (B, n) bool


def monitor_batch(monitors: list[SyncMonitor], y: np.ndarray, y_twin: np.ndarray, arrival: np.ndarray
                  ) -> MonitorOut:
    """The monitor of each run (fresh ``monitors``, one per run: their constants are read, their state unused)
    over the twins' outputs ``y_twin`` (B, n), the measurements ``y`` (B, n) and each sample's arrival tick
    (B, n; -1: never) of in-order schedules."""
    b, n = y.shape
    m0 = monitors[0]
    n_window, min_n, keep = m0.n_window, m0.min_n, m0.keep
    if any((m.n_window, m.min_n, m.keep) != (n_window, min_n, keep) for m in monitors):
        raise ValueError("a monitor batch needs one window, minimum and keep")
    limit = np.array([m.limit for m in monitors])
    r_var = np.array([m.r_var for m in monitors])
    band = np.array([m.band for m in monitors])
    z = np.array([m.z for m in monitors])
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
    per_tick = np.zeros((b, n + 1), dtype=np.int64)
    np.add.at(per_tick, (np.repeat(np.arange(b), width), ea.ravel()), 1)
    max_adds = per_tick[:, :n].max(axis=0)
    rows = np.arange(b)
    pa = np.zeros(b, dtype=np.int64)  # next to add
    pe = np.zeros(b, dtype=np.int64)  # next to expire
    count = np.zeros(b, dtype=np.int64)
    sum_r = np.zeros(b)
    sum_y = np.zeros(b)
    newest = np.full(b, -1, dtype=np.int64)
    alarm = np.zeros(b, bool)
    H = np.full((b, n), np.nan)
    E = np.full((b, n), np.nan)
    A = np.zeros((b, n), bool)
    last = width - 1
    for k in range(n):
        for _ in range(int(max_adds[k])):
            pac = np.minimum(pa, last)
            add = ea[rows, pac] == k
            j = ej[rows, pac]
            sum_r = np.where(add, sum_r + res[rows, j], sum_r)
            sum_y = np.where(add, sum_y + y_twin[rows, j], sum_y)
            newest = np.where(add, j, newest)
            count += add
            pa += add
        oldest = newest - n_window
        while True:
            pec = np.minimum(pe, last)
            j = ej[rows, pec]
            gone = (pe < pa) & (j <= oldest)
            if not gone.any():
                break
            sum_r = np.where(gone, sum_r - res[rows, j], sum_r)
            sum_y = np.where(gone, sum_y - y_twin[rows, j], sum_y)
            count -= gone
            pe += gone
        cannot = (count < min_n) | (newest <= k - keep)
        nn = np.maximum(count, 1)
        est = np.abs(sum_r / nn)
        bb = band * np.abs(sum_y / nn)
        thr = bb + z * np.sqrt(r_var / nn)
        alarm = np.where(cannot, alarm, np.where(est > thr, True, np.where(est <= bb, False, alarm)))
        H[:, k] = np.where(cannot, np.nan, est / thr)
        E[:, k] = np.where(cannot, np.nan, est)
        A[:, k] = alarm
    return MonitorOut(H, E, A)
