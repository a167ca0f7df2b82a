"""The honest Kalman twin (II) and its sync monitor over B instances, stepped tick by tick as packets arrive: the
fleet twin process's vectorised core (:mod:`twinsync.batch.twins` and :mod:`twinsync.batch.health` run whole
traces; this is the same arithmetic, online).

Covered (:func:`covered`): architecture ``kalman`` with honest knowledge, packets arriving in order (each plant's
sample indices strictly increasing: the paper's link, :mod:`twinsync.nodes.fleet_proxy_node`). Then the scalar twin
folds every packet as it comes -- predictions across the lost samples with the input held, then the update -- and
never rewinds, and the monitor's window is a FIFO (residuals added in increasing sample order, expired oldest
first): the same additions and subtractions per instance, in the same order, as :class:`twinsync.twins.kalman.
KalmanTwin` on a :class:`twinsync.nodes.TwinNode` with a :class:`twinsync.health.SyncMonitor` (tested, bit for bit).
A packet that is not in order (only a hostile sender makes one on such a link) is refused and counted in
``refused``: the scalar twin would rewind, which this core does not. A whole frame is checked first
(:meth:`OnlineKalmanFleet.frame_problem`): a packet outside the run's limits, an index not after its plant's newest
(a duplicate, a past one) or more than W beyond the newer of that and the twins' tick refuses the frame; nothing
changes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from twinsync.health import SyncMonitor
from twinsync.limits import Limits, Refusal
from twinsync.twins import linear2 as lin
from twinsync.twins.kalman import PRIOR_VELOCITY_VAR


def covered(arch: str, knowledge: str) -> bool:
    return arch == "kalman" and knowledge == "honest"


@dataclass(frozen=True)
class TwinTicks:
    """Tick k of every instance: y'_k (m), the newest sample received (-1: none), health and sync estimate (NaN:
    cannot tell) and the alarm."""

    k: int
    y: np.ndarray
    newest: np.ndarray
    health: np.ndarray
    sync_est: np.ndarray
    alarm: np.ndarray


class OnlineKalmanFleet:
    """B honest Kalman twins and their monitors (module docstring). ``receive(i, k, u, y)`` buffers plant i's
    packet; ``tick(k)`` folds what came and returns :class:`TwinTicks`."""

    def __init__(self, twins: list, monitors: list[SyncMonitor], limits: Limits | None = None) -> None:
        b = len(twins)
        self.b = b
        self.limits = limits if limits is not None else Limits()
        self.m = lin.Coeffs.stack([t.m for t in twins])
        self.q = np.array([t.q for t in twins])
        self.r = np.array([t.r for t in twins])
        x0 = np.array([t.x0[0, 0] for t in twins])
        x1 = np.array([t.x0[1, 0] for t in twins])
        P0 = np.array([t.P0 for t in twins])
        self.st = (x0, x1, P0[:, 0, 0], P0[:, 0, 1], P0[:, 1, 0], P0[:, 1, 1])
        self.init_out = lin.output(x0, x1, self.m)
        self.u0 = np.array([t.u0 for t in twins])
        self.last = np.full(b, -1, dtype=np.int64)  # newest folded sample per twin
        self.u_hold = np.zeros(b)
        self.newest = np.full(b, -1, dtype=np.int64)  # newest received (buffered) sample
        self._pending: list[list[tuple[int, float, float]]] = [[] for _ in range(b)]
        self.refused = 0
        self.mon = _OnlineMonitor(monitors)

    def receive(self, i: int, k: int, u: float, y: float) -> None:
        if k <= self.newest[i]:
            self.refused += 1
            return
        self.newest[i] = k
        self._pending[i].append((k, u, y))
        self.mon.observe(i, k, y)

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
        pend = self._pending
        rounds = max(len(p) for p in pend)
        m, q, r = self.m, self.q, self.r
        zeros, v0 = np.zeros(self.b), np.full(self.b, PRIOR_VELOCITY_VAR)
        for j in range(rounds):
            has = np.array([len(p) > j for p in pend])
            kk = np.array([p[j][0] if len(p) > j else -1 for p in pend], dtype=np.int64)
            uu = np.array([p[j][1] if len(p) > j else 0.0 for p in pend])
            yy = np.array([p[j][2] if len(p) > j else 0.0 for p in pend])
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
        for p in pend:
            p.clear()

    def tick(self, k: int) -> TwinTicks:
        if any(self._pending):
            self._fold()
        y = np.where(self.last >= 0, lin.output(self.st[0], self.st[1], self.m), self.init_out)
        health, est, alarm = self.mon.output(k, y)
        return TwinTicks(k, y, self.newest.copy(), health, est, alarm)


class _OnlineMonitor:
    """:class:`SyncMonitor` over B instances whose packets come in order (module docstring)."""

    def __init__(self, monitors: list[SyncMonitor]) -> None:
        m0 = monitors[0]
        self.n_window, self.min_n, self.keep = m0.n_window, m0.min_n, m0.keep
        if any((m.n_window, m.min_n, m.keep) != (self.n_window, self.min_n, self.keep) for m in monitors):
            raise ValueError("an online monitor needs one window, minimum and keep")
        b = len(monitors)
        self.b = b
        self.limit = np.array([m.limit for m in monitors])
        self.r_var = np.array([m.r_var for m in monitors])
        self.band = np.array([m.band for m in monitors])
        self.z = np.array([m.z for m in monitors])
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
        self._adds: list[tuple[int, int, float]] = []  # (plant, k, y) observed this tick, in arrival order
        self._pending: list[dict[int, float]] = [{} for _ in range(b)]
        self.rejected = 0

    def observe(self, i: int, k: int, y: float) -> None:
        if k >= self.next_k:
            if k > self.next_k + self.keep:
                self.rejected += 1
            else:
                self._pending[i][k] = y
        elif k >= self.next_k - self.keep:
            self._adds.append((i, k, y))
        else:
            self.rejected += 1

    def _add_rounds(self, items: list[tuple[int, int, float, float]]) -> None:
        """Add (plant, k, residual, y') in order per plant: one masked vector add per round."""
        per: list[list[tuple[int, float, float]]] = [[] for _ in range(self.b)]
        for i, k, res, yt in items:
            per[i].append((k, res, yt))
        for j in range(max((len(p) for p in per), default=0)):
            has = np.array([len(p) > j for p in per])
            idx = np.flatnonzero(has)
            kk = np.array([per[i][j][0] for i in idx], dtype=np.int64)
            res = np.array([per[i][j][1] for i in idx])
            yt = np.array([per[i][j][2] for i in idx])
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
        items = []
        for i, kp, y in self._adds:  # past samples: residuals against the outputs kept
            yt = float(self.out[i, kp % (keep + 1)])
            items.append((i, kp, y - yt, yt))
        self._adds.clear()
        self.out[:, k % (keep + 1)] = y_twin
        self.next_k = k + 1
        yl = y_twin.tolist()
        for i, pend in enumerate(self._pending):
            if pend and (y := pend.pop(k, None)) is not None:
                items.append((i, k, y - yl[i], yl[i]))
        if items:
            self._add_rounds(items)
        oldest = self.newest - self.n_window
        rows = np.arange(self.b)
        while True:  # expire oldest first
            go = (self.count > 0) & (self.fk[rows, self.head] <= oldest)
            if not go.any():
                break
            h = self.head
            self.sum_r = np.where(go, self.sum_r - self.fr[rows, h], self.sum_r)
            self.sum_y = np.where(go, self.sum_y - self.fy[rows, h], self.sum_y)
            self.head = np.where(go, (h + 1) % self.cap, h)
            self.count = np.where(go, self.count - 1, self.count)
        n = self.count
        cannot = (n < self.min_n) | (self.newest <= k - keep)
        nn = np.maximum(n, 1)
        est = np.abs(self.sum_r / nn)
        bb = self.band * np.abs(self.sum_y / nn)
        thr = bb + self.z * np.sqrt(self.r_var / nn)
        self.alarm = np.where(cannot, self.alarm, np.where(est > thr, True, np.where(est <= bb, False, self.alarm)))
        return np.where(cannot, np.nan, est / thr), np.where(cannot, np.nan, est), self.alarm.copy()
