"""The architectures registered with ``batch`` (:mod:`twinsync.twins.names`: I, II, II-nowcast, III and III+) over
B runs whose packets arrive in order: :func:`batch_outputs`.

With packets in order (:mod:`twinsync.link.schedule`) every architecture takes every packet that reaches it, so its
state at tick k depends on the run's newest received sample ``newest[k]`` alone:

* I, III, III+ (hold the newest): per tick, the scalar ``step`` with the newest y (and u) received, stepped
  only where started (honest: from the first packet on, the model started at rest at its y).
* II: the Kalman twin folds each packet in sample order as it comes and never rewinds, so its posterior at
  sample j is that of a filter run over the sample indices -- at each j a prediction with the input held (but
  before the first sample), then the update if packet j is ever received -- and its output at tick k is the
  posterior at ``newest[k]``. The prediction beyond the last packet is computed and never read.
* II-nowcast: that posterior predicted to the tick, continuing from the previous tick's prediction while nothing
  new arrives (the scalar twin's cache: the same chain of operations).

Every expression is the scalar twin's (:mod:`twinsync.twins.linear2` for the model algebra), elementwise over
arrays of shape (B,); the per-run constants (model, gains, noise) are read off a scalar twin built per run.

A form for speed only (the Monte Carlo's twins), justified by bench/bench_forms.py, a 10 s run in a batch of 64 with
its monitor (:mod:`twinsync.monitor.batch`) against ``run_twin``: kalman 0.80 ms against 8.68 (11x), kalman-nowcast
1.30 against 10.27 (7.9x), controller-copy 0.66 against 6.98 (11x), pid-tracking 0.51 against 6.55 (13x),
pid-feedforward 0.50 against 6.68 (13x); the whole Monte Carlo: bench/bench_montecarlo.py, 289 runs/s vectorised
against 21 serial (300 runs of 50 s).
"""

from __future__ import annotations

import numpy as np

from twinsync.plant.batch import BatchPID
from twinsync.twins import PRIOR_VELOCITY_VAR, SetpointSchedule
from twinsync.twins import linear2 as lin
from twinsync.twins.controller_copy import ControllerCopyTwin
from twinsync.twins.forms import stack_filters
from twinsync.twins.kalman import KalmanTwin


def batch_outputs(twins: list, y: np.ndarray, u: np.ndarray, arrival: np.ndarray) -> np.ndarray:
    """y'_k (B, n) of B twins of one architecture (fresh scalar ``twins``, read for their constants) on the plant
    samples ``y``, ``u`` (B, n), from each sample's arrival tick (B, n; -1: never arrives)."""
    newest = newest_received(arrival)
    if isinstance(twins[0], KalmanTwin):
        return kalman_batch(twins, y, u, arrival, newest, nowcast=twins[0].nowcast)
    return hold_batch(twins, y, u, newest, first_received(arrival))


def _gather(a: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """a[b, idx[b]] per run (idx clipped to 0 where negative)."""
    return a[np.arange(a.shape[0]), np.maximum(idx, 0)]


def newest_received(arrival: np.ndarray) -> np.ndarray:
    """Per run and tick, the newest sample received by then (-1: none), from each sample's arrival tick."""
    b, n = arrival.shape
    out = np.full((b, n + 1), -1, dtype=np.int64)
    rows, js = np.nonzero(arrival >= 0)
    np.maximum.at(out, (rows, arrival[rows, js]), js)
    return np.maximum.accumulate(out[:, :n], axis=1)


def first_received(arrival: np.ndarray) -> np.ndarray:
    """Per run, the first sample received (-1: none): in order, the one that starts a twin."""
    got = arrival >= 0
    return np.where(got.any(axis=1), got.argmax(axis=1), -1)


def kalman_batch(twins: list, y: np.ndarray, u: np.ndarray, arrival: np.ndarray, newest: np.ndarray,
                 nowcast: bool) -> np.ndarray:
    """y'_k (B, n) of B Kalman twins (fresh scalar ``twins``, read for their constants)."""
    b, n = y.shape
    oracle = twins[0].oracle
    if any(t.oracle != oracle for t in twins):
        raise ValueError("a Kalman batch needs one knowledge level")
    m, q, r, init, init_out = stack_filters(twins)  # init_out: before the first packet, C x of the prior
    st = init
    started = np.zeros(b, bool)
    all_started = False
    u_hold = np.zeros(b)
    post0, post1 = np.empty((b, n)), np.empty((b, n))
    rec_all = arrival >= 0
    zeros, v0 = np.zeros(b), np.full(b, PRIOR_VELOCITY_VAR)
    for j in range(n):
        rec = rec_all[:, j]
        yj = y[:, j]
        if oracle:
            pred = st if j == 0 else lin.predict(st, u_hold - m.u0, m, q)
            upd = lin.update(pred, yj, m, r)
            st = tuple(np.where(rec, a, c) for a, c in zip(upd, pred, strict=True))
        elif all_started:
            pred = lin.predict(st, u_hold - m.u0, m, q)
            upd = lin.update(pred, yj, m, r)
            st = tuple(np.where(rec, a, c) for a, c in zip(upd, pred, strict=True))
        else:
            pred = lin.predict(st, u_hold - m.u0, m, q)
            upd = lin.update(pred, yj, m, r)
            start = (yj, zeros, r, zeros, zeros, v0)
            st = tuple(np.where(started, np.where(rec, a, c), np.where(rec, s0, s)) for a, c, s0, s
                       in zip(upd, pred, start, st, strict=True))
        started |= rec
        all_started = all_started or bool(started.all())
        u_hold = np.where(rec, u[:, j], u_hold)
        post0[:, j], post1[:, j] = st[0], st[1]
    have = newest >= 0
    if not nowcast:
        out = lin.output(post0, post1, lin.Coeffs(*(np.asarray(v)[:, None] for v in (
            m.a00, m.a01, m.a10, m.a11, m.b0, m.b1, m.c0, m.c1, m.u0))))
        return np.where(have, out[np.arange(b)[:, None], np.maximum(newest, 0)], init_out[:, None])
    y_out = np.empty((b, n))
    xn0, xn1 = np.zeros(b), np.zeros(b)
    kc = np.full(b, -1, dtype=np.int64)
    prev = np.full(b, -1, dtype=np.int64)
    for k in range(n):
        nk = newest[:, k]
        new = nk != prev  # a fold this tick (in order: the newest moved)
        prev = nk
        xn0 = np.where(new, _gather(post0, nk), xn0)
        xn1 = np.where(new, _gather(post1, nk), xn1)
        kc = np.where(new, nk, kc)
        steps = np.where(nk >= 0, k - kc, 0)
        du = _gather(u, nk) - m.u0
        for s in range(int(steps.max())):
            go = steps > s
            a0, a1 = lin.advance(xn0, xn1, du, m)
            xn0, xn1 = np.where(go, a0, xn0), np.where(go, a1, xn1)
        kc = np.where(nk >= 0, k, kc)
        y_out[:, k] = np.where(nk >= 0, lin.output(xn0, xn1, m), init_out)
    return y_out


def hold_batch(twins: list, y: np.ndarray, u: np.ndarray, newest: np.ndarray, first: np.ndarray,
               setpoints: SetpointSchedule | None = None) -> np.ndarray:
    """y'_k (B, n) of B hold-the-newest twins (I, III or III+; fresh scalar ``twins`` of one architecture)."""
    b, n = y.shape
    t0 = twins[0]
    name = t0.name
    if any(t.name != name or t.started != t0.started for t in twins):
        raise ValueError("a hold batch needs one architecture and one knowledge level")
    m = lin.Coeffs.stack([t.model.m for t in twins])
    Ts = t0.Ts
    oracle = t0.started  # oracle twins start at r0 at tick 0
    r0 = np.array([t.model.x0 for t in twins])
    x0, x1 = r0.copy(), np.zeros(b)
    y_first = _gather(y, first)
    rows = np.arange(b)
    out = np.empty((b, n))
    started = np.full(b, oracle)
    copy = isinstance(t0, ControllerCopyTwin)
    if copy:
        c = twins[0]
        pid = BatchPID(c.pid.c, c.pid.Ts, c.pid.u_max, c.pid.sign, b)
        sched = setpoints if setpoints is not None else c.setpoints
    else:
        kp = np.array([t.kp for t in twins])
        ki = np.array([t.ki for t in twins])
        kd = np.array([t.kd for t in twins])
        tf = np.array([t.tf for t in twins])
        gain = np.array([t.gain for t in twins])
        ff = t0.feedforward
        integral, d_state, e_prev = np.zeros(b), np.zeros(b), np.zeros(b)
    for k in range(n):
        nk = newest[:, k]
        have = nk >= 0
        if not oracle:
            fresh = have & ~started
            x0 = np.where(fresh, y_first, x0)
            x1 = np.where(fresh, 0.0, x1)
            started = have
        idx = np.maximum(nk, 0)
        y_fb = np.where(have, y[rows, idx], r0)  # newest received y (oracle: r0 until the first)
        y_m = lin.output(x0, x1, m)
        if copy:
            cmd = pid.step(sched.setpoint(k * Ts), y_fb, started)
        else:
            e = y_fb - y_m
            a = tf / (tf + Ts)
            d_new = a * d_state + (1.0 - a) * (e - e_prev) / Ts
            i_new = integral + e * Ts
            accel = kp * e + ki * i_new + kd * d_new
            u_ff = np.where(have, u[rows, idx], m.u0)
            cmd = u_ff + accel / gain if ff else accel / gain + m.u0
            d_state = np.where(started, d_new, d_state)
            e_prev = np.where(started, e, e_prev)
            integral = np.where(started, i_new, integral)
        a0, a1 = lin.advance(x0, x1, cmd - m.u0, m)
        x0, x1 = np.where(started, a0, x0), np.where(started, a1, x1)
        out[:, k] = np.where(started, y_m, 0.0)
    return out


__all__ = ["batch_outputs", "first_received", "hold_batch", "kalman_batch", "newest_received"]
