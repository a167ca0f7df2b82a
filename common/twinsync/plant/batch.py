"""B local loops at once (plant + local PID), one per seed: :func:`twinsync.plant.loop.simulate` over a batch.

Mirrors :class:`twinsync.plant.loop.LocalLoop` and :class:`twinsync.plant.ball_beam.BallBeamPlant` expression by
expression on arrays of shape (B,); each plant's noise comes from its own seeded generator (``rng_for(seed,
"plant")``), drawn up front in the scalar order (the first measurement, then per sample the velocity noise and
the next measurement): ``rng.normal(0, s)`` is ``0 + s * standard_normal()``, draw for draw.

Covered: the runs that :func:`twinsync.fastpath.fast_paths` gives the ``plant`` path (the ideal servo, no plant
faults, no dither, the ``pid`` controller); the same scenario, plant, noise and controller for every run of a batch
(seeds differ). Anything else runs the scalar loop.

A form for speed only (the Monte Carlo's plants), justified by bench/bench_forms.py: 0.92 ms a 10 s run in a batch of
64 against 2.76 ms on the scalar loop (3.0x; 7.3x in a batch of 256).
"""

from __future__ import annotations

import math

import numpy as np

from twinsync.config import RunConfig
from twinsync.fastpath import fast_paths
from twinsync.plant.loop import LocalLoop, PlantTrace, beam_report, simulate
from twinsync.seeds import rng_for

#: Fewer plants than this run the scalar loop: a numpy step costs about as much for 1 plant as for 100, ~7x a
#: scalar step (measured: 0.35 s a scalar 50 s run, 2.5 s a batch of 1 or 20).
MIN_BATCH = 8


def plant_key(cfg: RunConfig) -> str:
    """What a batch must share: everything of the local loop but the seed."""
    return cfg.digest("scenario", "plant", "noise", "controller", "faults")


class BatchPID:
    """:class:`twinsync.plant.controller.PID` over B instances (arrays of shape (B,)); ``step(setpoint, y, active)``
    advances the instances in ``active`` (a bool mask; all if None) and returns the saturated commands."""

    def __init__(self, config, Ts: float, u_max: float, sign: float, b: int) -> None:
        self.c = config
        self.Ts, self.u_max, self.sign = Ts, u_max, sign
        self.integral = np.zeros(b)
        self.d_state = np.zeros(b)
        self.y_prev = np.zeros(b)
        self.has_prev = np.zeros(b, bool)

    def step(self, setpoint, y: np.ndarray, active: np.ndarray | None = None) -> np.ndarray:
        c, Ts = self.c, self.Ts
        e = setpoint - y
        y_prev = np.where(self.has_prev, self.y_prev, y)
        a = c.tf / (c.tf + Ts)
        d_state = a * self.d_state - (1.0 - a) * (y - y_prev) / Ts
        v = c.kp * e + c.ki * self.integral + c.kd * d_state
        u = self.sign * v
        u_sat = np.minimum(np.maximum(u, -self.u_max), self.u_max)
        saturated = u_sat != u
        grow = ~saturated | (e * v < 0)
        integral = np.where(grow, self.integral + e * Ts, self.integral)
        if active is None:
            self.d_state, self.y_prev, self.integral = d_state, y, integral
            self.has_prev[:] = True
        else:
            self.d_state = np.where(active, d_state, self.d_state)
            self.y_prev = np.where(active, y, self.y_prev)
            self.integral = np.where(active, integral, self.integral)
            self.has_prev |= active
        return u_sat


def simulate_batch(cfgs: list[RunConfig], min_batch: int | None = None) -> list[PlantTrace]:
    """The plant trace of each run (as ``simulate(LocalLoop.of_run(cfg), cfg.n_samples)``), vectorised over the
    runs the batch covers (module docstring) and share a :func:`plant_key` (at least ``min_batch`` of them, default
    :data:`MIN_BATCH`), the scalar loop for the others."""
    out: list[PlantTrace | None] = [None] * len(cfgs)
    groups: dict[str, list[int]] = {}
    for i, cfg in enumerate(cfgs):
        if fast_paths(cfg).plant is None:
            groups.setdefault(plant_key(cfg), []).append(i)
        else:
            out[i] = simulate(LocalLoop.of_run(cfg), cfg.n_samples)
    for idx in groups.values():
        if len(idx) < (MIN_BATCH if min_batch is None else min_batch):  # the scalar loop is faster (same numbers)
            for i in idx:
                out[i] = simulate(LocalLoop.of_run(cfgs[i]), cfgs[i].n_samples)
            continue
        for i, trace in zip(idx, _simulate_group([cfgs[i] for i in idx]), strict=True):
            out[i] = trace
    return out  # type: ignore[return-value]


def _simulate_group(cfgs: list[RunConfig]) -> list[PlantTrace]:
    cfg = cfgs[0]
    p, noise, sc = cfg.plant, cfg.noise, cfg.scenario
    n, b, Ts = cfg.n_samples, len(cfgs), p.Ts
    mv, pv = noise.measurement_var, noise.process_var
    per_step = (pv > 0) + (mv > 0)
    z = np.empty((b, (mv > 0) + n * per_step))
    for i, c in enumerate(cfgs):  # each plant's own generator, in the scalar draw order
        z[i] = rng_for(c.seed, "plant").standard_normal(z.shape[1])
    sm, sp = (math.sqrt(mv) if mv > 0 else 0.0), (math.sqrt(pv) if pv > 0 else 0.0)
    col = 0
    from twinsync.plant.controller import make_controller

    ref = make_controller(cfg.controller, p)  # the scalar controller's constants (sign, saturation)
    pid = BatchPID(cfg.controller, ref.Ts, ref.u_max, ref.sign, b)
    r = np.full(b, float(sc.r0))
    rdot = np.zeros(b)
    if mv > 0:
        y = r + (0.0 + sm * z[:, col])
        col += 1
    else:
        y = r + 0.0
    T, U, Y, R, RD, SP, SAT = (np.empty((b, n)) for _ in range(7))
    lim = p.theta_max
    h = p.dt
    h6 = h / 6.0
    k_alpha = p.d / p.L
    den = p.J / p.R**2 + p.m
    mg = p.m * p.g
    for k in range(n):
        t = k * Ts
        setpoint = sc.setpoint(t)
        u = pid.step(setpoint, y)
        u_applied = np.minimum(np.maximum(u + 0.0, -lim), lim)
        T[:, k], U[:, k], Y[:, k], R[:, k], RD[:, k], SP[:, k] = t, u_applied, y, r, rdot, setpoint
        SAT[:, k] = np.abs(u_applied) >= lim
        uu = np.minimum(np.maximum(u_applied, -lim), lim)  # BallBeamPlant.step saturates again
        alpha = k_alpha * uu
        # ball_beam_rhs under the ideal servo: r'' = (m r alpha'^2 - m g sin(alpha)) / den with alpha' = 0, so the
        # first term is a signed zero and r'' is the same at every stage of every substep (a signed zero changes no
        # value here); rk4_step then reduces to the expressions below, each rounded as in the scalar step
        bq = (0.0 - mg * np.sin(alpha)) / den
        hb, fb = 0.5 * h * bq, h * bq
        dv = h6 * (bq + 2.0 * bq + 2.0 * bq + bq)
        for _ in range(p.substeps):
            v2 = rdot + hb  # = v3 (b2 = b1)
            r = r + h6 * (rdot + 2.0 * v2 + 2.0 * v2 + (rdot + fb))
            rdot = rdot + dv
        if pv > 0:
            rdot = rdot + (0.0 + sp * z[:, col])
            col += 1
        if mv > 0:
            y = r + (0.0 + sm * z[:, col])
            col += 1
        else:
            y = r + 0.0
    off = (R < -p.R) | (R > p.L + p.R)
    return [PlantTrace(t=T[i], u=U[i], y=Y[i], r=R[i], rdot=RD[i], setpoint=SP[i], saturated=SAT[i].astype(bool),
                       off_beam=off[i], beam=beam_report(T[i], off[i])) for i in range(b)]


__all__ = ["BatchPID", "MIN_BATCH", "plant_key", "simulate_batch"]
