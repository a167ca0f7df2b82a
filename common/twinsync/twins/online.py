"""The honest Kalman twin (II) and its sync monitor over B instances, stepped tick by tick as packets arrive: the
fleet twin process's vectorised core (:mod:`twinsync.twins.batch` and :mod:`twinsync.monitor.batch` run whole
traces; this is the same arithmetic, online).

Covered: the ``online_twin`` path of :func:`twinsync.fastpath.fast_paths` -- architecture ``kalman`` with honest
knowledge, packets arriving in order (each plant's sample indices strictly increasing: the paper's link,
:mod:`twinsync.nodes.fleet_proxy_node`). Then the scalar twin folds every packet as it comes -- predictions across
the lost samples with the input held, then the update -- and never rewinds, and the monitor's window is a FIFO
(residuals added in increasing sample order, expired oldest first): the same additions and subtractions per
instance, in the same order, as :class:`twinsync.twins.kalman.KalmanTwin` on a :class:`twinsync.nodes.TwinNode`
with a :class:`twinsync.monitor.health.SyncMonitor` (tested, bit for bit).
A packet that is not in order (only a hostile sender makes one on such a link) is refused and counted in
``refused``: the scalar twin would rewind, which this core does not. A whole frame is checked first
(:meth:`OnlineKalmanFleet.frame_problem`): a packet outside the run's limits, an index not after its plant's newest
(a duplicate, a past one) or more than W beyond the newer of that and the twins' tick refuses the frame; nothing
changes.

A form for speed only (the fleet twin process, a sharded fleet's buckets), justified by bench/bench_forms.py: a fleet
of 200 in 0.174 ms a tick against 1.129 ms on a TwinNode per plant (6.5x; 32x at 1,000); taking a frame at once
against packet by packet: bench/bench_fleet_core.py.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from twinsync.limits import Limits, Refusal
from twinsync.monitor.batch import MonitorOut
from twinsync.monitor.forms import stack_tests
from twinsync.monitor.health import SyncMonitor
from twinsync.twins import PRIOR_VELOCITY_VAR
from twinsync.twins import linear2 as lin
from twinsync.twins.forms import stack_filters


@dataclass(frozen=True)
class TwinTicks:
    """Tick k of every instance: y'_k (m), the newest sample received (-1: none), health and sync estimate (NaN:
    cannot tell) and the alarm (a :class:`~twinsync.twins.forms.TwinTickOut`)."""

    k: int
    y: np.ndarray
    newest: np.ndarray
    health: np.ndarray
    sync_est: np.ndarray
    alarm: np.ndarray


class OnlineKalmanFleet:
    """B honest Kalman twins and their monitors (module docstring), a :class:`~twinsync.twins.forms.KalmanFilter`
    over B. ``receive(i, k, u, y)`` buffers plant i's packet; ``tick(k)`` folds what came and returns
    :class:`TwinTicks`."""

    def __init__(self, twins: list, monitors: list[SyncMonitor], limits: Limits | None = None) -> None:
        b = len(twins)
        self.b = b
        self.limits = limits if limits is not None else Limits()
        self.m, self.q, self.r, self.st, self.init_out = stack_filters(twins)
        self.u0 = np.array([t.u0 for t in twins])
        self.last = np.full(b, -1, dtype=np.int64)  # newest folded sample per twin
        self.u_hold = np.zeros(b)
        self.newest = np.full(b, -1, dtype=np.int64)  # newest received (buffered) sample
        self._pending: list[tuple[np.ndarray, ...]] = []  # frames taken, not yet folded: (plant, k, u, y)
        self.refused = 0
        self.mon = OnlineMonitor(monitors)

    def receive(self, i: int, k: int, u: float, y: float) -> None:
        """Plant i's packet (a duplicate or past one refused and counted)."""
        self.receive_frame(np.array([i], np.int64), np.array([k], np.int64), np.array([u], float),
                           np.array([y], float))

    def receive_frame(self, plant: np.ndarray, k: np.ndarray, u: np.ndarray, y: np.ndarray) -> None:
        """A frame's packets (columns, in arrival order: plant index, sample k, u rad, y m) taken at once, as
        :meth:`receive` packet by packet."""
        if not len(plant):
            return
        pl, kk = np.asarray(plant, np.int64), np.asarray(k, np.int64)
        u, y = np.asarray(u, np.float64), np.asarray(y, np.float64)
        if not (kk > self.newest[pl]).all() or not _increasing_per_plant(pl, kk):
            take = np.zeros(len(pl), bool)  # a duplicate or past packet among them: as one by one, as they came
            newest: dict[int, int] = {}
            for j, (i, k, was) in enumerate(zip(pl.tolist(), kk.tolist(), self.newest[pl].tolist(), strict=True)):
                if k > newest.get(i, was):
                    take[j], newest[i] = True, k
            self.refused += len(pl) - int(take.sum())
            pl, kk, u, y = pl[take], kk[take], u[take], y[take]
        if len(pl):
            self._take(pl, kk, u, y)

    def _take(self, pl: np.ndarray, kk: np.ndarray, u: np.ndarray, y: np.ndarray) -> None:
        np.maximum.at(self.newest, pl, kk)  # (a plant's k increase within the frame)
        self._pending.append((pl, kk, u, y))
        self.mon.observe_frame(pl, kk, y)

    def has_pending(self) -> bool:
        """Packets taken and not yet folded or added to a monitor (a state is taken at a tick boundary only; the
        samples of ticks to come, which a twin behind the wall clock holds, are part of the state)."""
        return bool(self._pending) or self.mon.has_pending()

    def frame_problem(self, plant, k, t, u, y) -> Refusal | None:
        """Why a frame's packets (columns: plant index, sample k, t s, u rad, y m) cannot all be genuine now, or
        None (module docstring); nothing changes."""
        if not len(plant):
            return None
        if (why := self.limits.columns(k, t, u, y)) is not None:
            return why
        pl = np.asarray(plant, dtype=np.int64)
        if pl.min() < 0 or pl.max() >= self.b:
            return Refusal("out-of-range", f"plant index beyond the fleet of {self.b}")
        kk = np.asarray(k, dtype=np.float64)  # (an index up to 2**63 - 1 compares as a float)
        newest = self.newest[pl]
        W = self.limits.window
        if (bad := kk <= newest).any():
            j = int(np.argmax(bad))
            code = "duplicate" if kk[j] == newest[j] else "too-old"
            return Refusal(code, f"plant {pl[j]}: sample k={int(k[j])} not after its newest {newest[j]}", int(k[j]))
        if (bad := kk > np.maximum(newest, self.mon.next_k) + W).any():
            j = int(np.argmax(bad))
            return Refusal("future", f"plant {pl[j]}: sample k={int(k[j])} beyond the window (newest {newest[j]}, "
                                     f"tick {self.mon.next_k}, W {W})", int(k[j]))
        if len(pl) > 1:  # a plant's packets within the frame: strictly increasing
            order = np.argsort(pl, kind="stable")
            same = pl[order][1:] == pl[order][:-1]
            if (bad := same & (kk[order][1:] <= kk[order][:-1])).any():
                j = int(order[1:][np.argmax(bad)])
                return Refusal("duplicate", f"plant {pl[j]}: sample k={int(k[j])} twice or out of order in a frame",
                               int(k[j]))
        return None

    def _fold(self) -> None:
        """Fold the frames taken: per round one packet per plant (its packets in arrival order), masked."""
        pl, kk_all, uu_all, yy_all = (np.concatenate(c) for c in zip(*self._pending, strict=True))
        self._pending.clear()
        m, q, r = self.m, self.q, self.r
        zeros, v0 = np.zeros(self.b), np.full(self.b, PRIOR_VELOCITY_VAR)
        for sel in _rounds(pl):
            idx = pl[sel]
            has = np.zeros(self.b, bool)
            has[idx] = True
            kk = np.full(self.b, -1, dtype=np.int64)
            kk[idx] = kk_all[sel]
            uu, yy = np.zeros(self.b), np.zeros(self.b)
            uu[idx], yy[idx] = uu_all[sel], yy_all[sel]
            start = has & (self.last < 0)
            fold = has & (self.last >= 0)
            st = self.st
            gaps = np.where(fold, kk - self.last, 0)
            pred = st
            for s in range(int(gaps.max()) if fold.any() else 0):
                go = gaps > s
                nxt = lin.predict(pred, self.u_hold - self.u0, m, q)
                pred = tuple(np.where(go, a, c) for a, c in zip(nxt, pred, strict=True))
            upd = lin.update(pred, yy, m, r)
            first = (yy, zeros, r, zeros, zeros, v0)  # x_0|0 = [y, 0], P_0|0 = diag(r, V0)
            self.st = tuple(np.where(fold, a, np.where(start, f, c)) for a, f, c in zip(upd, first, st, strict=True))
            self.last = np.where(has, kk, self.last)
            self.u_hold = np.where(has, uu, self.u_hold)

    def tick(self, k: int) -> TwinTicks:
        if self._pending:
            self._fold()
        y = np.where(self.last >= 0, lin.output(self.st[0], self.st[1], self.m), self.init_out)
        h = self.mon.output(k, y)
        return TwinTicks(k, y, self.newest.copy(), h.health, h.sync_est, h.alarm)


class OnlineMonitor:
    """:class:`SyncMonitor` over B instances whose packets come in order (module docstring); a
    :class:`~twinsync.monitor.forms.SyncTest` whose output is a :class:`~twinsync.monitor.batch.MonitorOut` of
    shape (B,)."""

    def __init__(self, monitors: list[SyncMonitor]) -> None:
        self.n_window, self.min_n, self.keep, self.limit, self.r_var, self.band, self.z = stack_tests(monitors)
        b = len(monitors)
        self.b = b
        self.cap = cap = 2 * self.n_window + self.keep + 8  # residuals in the window at most (FIFO ring)
        self.fk = np.zeros((b, cap), dtype=np.int64)
        self.fr, self.fy = np.zeros((b, cap)), np.zeros((b, cap))
        self.head = np.zeros(b, dtype=np.int64)  # oldest residual's slot
        self.count = np.zeros(b, dtype=np.int64)
        self.sum_r, self.sum_y = np.zeros(b), np.zeros(b)
        self.newest = np.full(b, -1, dtype=np.int64)
        self.alarm = np.zeros(b, bool)
        self.out = np.zeros((b, self.keep + 1))  # y'_k at k mod (keep + 1), for the last keep ticks
        self.next_k = 0
        self._adds: list[tuple[np.ndarray, ...]] = []  # (plant, k, y) of past samples observed this tick, in order
        self._ahead_k = np.full((b, self.keep + 1), -1, dtype=np.int64)  # a sample of a tick to come, at k mod keep+1
        self._ahead_y = np.zeros((b, self.keep + 1))
        self.rejected = 0

    def observe_frame(self, pl: np.ndarray, kk: np.ndarray, y: np.ndarray) -> None:
        """Samples received (plant, k, y m; each plant's k increasing): a past tick's residual is added at the next
        output, against the output kept; one of this tick or up to ``keep`` ahead waits for its tick; others are
        rejected (counted)."""
        nk, keep = self.next_k, self.keep
        ahead = (kk >= nk) & (kk <= nk + keep)
        past = (kk < nk) & (kk >= nk - keep)
        self.rejected += len(kk) - int(ahead.sum()) - int(past.sum())
        if ahead.any():
            slot = kk[ahead] % (keep + 1)
            self._ahead_k[pl[ahead], slot] = kk[ahead]
            self._ahead_y[pl[ahead], slot] = y[ahead]
        if past.any():
            self._adds.append((pl[past], kk[past], y[past]))

    def has_pending(self) -> bool:
        """Past samples not yet added (a sample of a tick to come waits in ``_ahead_*``: part of the state)."""
        return bool(self._adds)

    def _add_rounds(self, i: np.ndarray, kk_all: np.ndarray, res_all: np.ndarray, yt_all: np.ndarray) -> None:
        """Add (plant, k, residual, y') in order per plant: one masked vector add per round."""
        for sel in _rounds(i):
            idx = i[sel]
            kk, res, yt = kk_all[sel], res_all[sel], yt_all[sel]
            lim = self.limit[idx]
            rc = np.minimum(np.maximum(res, -lim), lim)
            slot = (self.head[idx] + self.count[idx]) % self.cap
            self.fk[idx, slot], self.fr[idx, slot], self.fy[idx, slot] = kk, rc, yt
            self.count[idx] += 1
            self.sum_r[idx] = self.sum_r[idx] + rc
            self.sum_y[idx] = self.sum_y[idx] + yt
            self.newest[idx] = np.maximum(self.newest[idx], kk)

    def output(self, k: int, y_twin: np.ndarray):
        keep = self.keep
        parts = []
        if self._adds:  # past samples: residuals against the outputs kept
            i, kp, y = (np.concatenate(c) for c in zip(*self._adds, strict=True))
            self._adds.clear()
            yt = self.out[i, kp % (keep + 1)]
            parts.append((i, kp, y - yt, yt))
        self.out[:, k % (keep + 1)] = y_twin
        self.next_k = k + 1
        slot = k % (keep + 1)
        if (now := self._ahead_k[:, slot] == k).any():  # samples of this tick: residuals against its output
            i = np.flatnonzero(now)
            y, yt = self._ahead_y[i, slot], y_twin[i]
            self._ahead_k[i, slot] = -1
            parts.append((i, np.full(len(i), k, dtype=np.int64), y - yt, yt))
        if parts:
            self._add_rounds(*(np.concatenate(c) for c in zip(*parts, strict=True)))
        oldest = self.newest - self.n_window
        idx = np.arange(self.b)
        while True:  # expire oldest first (again: only those whose oldest just expired)
            h = self.head[idx]
            go = (self.count[idx] > 0) & (self.fk[idx, h] <= oldest[idx])
            if not go.any():
                break
            idx, h = idx[go], h[go]
            self.sum_r[idx] = self.sum_r[idx] - self.fr[idx, h]
            self.sum_y[idx] = self.sum_y[idx] - self.fy[idx, h]
            self.head[idx] = (h + 1) % self.cap
            self.count[idx] -= 1
        n = self.count
        cannot = (n < self.min_n) | (self.newest <= k - keep)
        nn = np.maximum(n, 1)
        est = np.abs(self.sum_r / nn)
        bb = self.band * np.abs(self.sum_y / nn)
        thr = bb + self.z * np.sqrt(self.r_var / nn)
        self.alarm = np.where(cannot, self.alarm, np.where(est > thr, True, np.where(est <= bb, False, self.alarm)))
        return MonitorOut(np.where(cannot, np.nan, est / thr), np.where(cannot, np.nan, est), self.alarm.copy())


def _increasing_per_plant(pl: np.ndarray, kk: np.ndarray) -> bool:
    """Each plant's sample indices strictly increase through the frame."""
    if len(pl) < 2:
        return True
    order = np.argsort(pl, kind="stable")
    same = pl[order][1:] == pl[order][:-1]
    return not (same & (kk[order][1:] <= kk[order][:-1])).any()


def _rounds(pl: np.ndarray) -> list[np.ndarray]:
    """The entries (positions) of round j = each plant's j-th entry, in order, for j = 0, 1, ... (one per plant)."""
    n = len(pl)
    if n < 2 or np.bincount(pl).max() == 1:
        return [np.arange(n)]
    order = np.argsort(pl, kind="stable")
    sp = pl[order]
    pos = np.arange(n)
    first = np.maximum.accumulate(np.where(np.r_[True, sp[1:] != sp[:-1]], pos, 0))
    rank = pos - first
    return [order[rank == j] for j in range(int(rank.max()) + 1)]


__all__ = ["OnlineKalmanFleet", "OnlineMonitor", "TwinTicks"]
