"""B local loops stepped together, one sample at a time: :class:`twinsync.plant.loop.LocalLoop` over a batch, for
a fleet's plant process (:mod:`twinsync.plant.batch` runs whole traces; this is the same computation, steppable).

:class:`BatchLoop` mirrors :func:`twinsync.plant.batch._simulate_group` expression by expression (so each plant's
numbers are its scalar loop's, bit for bit); each plant's noise comes from its own generator, drawn ahead in chunks
of :data:`CHUNK` samples in the scalar order (:class:`~twinsync.draws.ChunkedDraws`). :class:`FleetLoop` steps
a fleet: the plants the batch covers (the ``plant`` path of :func:`twinsync.fastpath.fast_paths`) grouped by
:func:`~twinsync.plant.batch.plant_key`, any other plant on its own scalar loop. Both are a
:class:`~twinsync.plant.forms.PlantLoop`.

Forms for speed only (the fleet plant process), justified by bench/bench_forms.py: a fleet of 200 in 0.079 ms a tick
against 0.468 ms on a LocalLoop per plant (6.0x; 26x at 1,000).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from twinsync.config import RunConfig
from twinsync.draws import ChunkedDraws
from twinsync.fastpath import fast_paths
from twinsync.plant.batch import BatchPID, plant_key
from twinsync.plant.loop import LocalLoop
from twinsync.seeds import rng_for

CHUNK = 1000  # samples of noise drawn ahead per plant (memory per plant: CHUNK * 2 * 8 bytes)


@dataclass
class LoopStep:
    """Sample k of every plant (arrays of shape (B,), SI units as :class:`twinsync.plant.loop.PlantSample`; a
    :class:`~twinsync.plant.forms.PlantStep`)."""

    k: int
    t: float
    u: np.ndarray
    y: np.ndarray
    r: np.ndarray
    rdot: np.ndarray
    setpoint: np.ndarray
    off_beam: np.ndarray


class BatchLoop:
    """B local loops of one :func:`plant_key` (seeds differ), stepped together."""

    def __init__(self, cfgs: list[RunConfig]) -> None:
        from twinsync.plant.controller import make_controller

        cfg = cfgs[0]
        if fast_paths(cfgs).plant is not None or any(plant_key(c) != plant_key(cfg) for c in cfgs):
            raise ValueError("a batch loop needs batchable plants of one plant key")
        p, noise = cfg.plant, cfg.noise
        self.p, self.sc, self.Ts, self.b = p, cfg.scenario, p.Ts, len(cfgs)
        mv, pv = noise.measurement_var, noise.process_var
        self._mv, self._pv = mv > 0, pv > 0
        self._per_step = int(self._mv) + int(self._pv)
        self._sm, self._sp = (math.sqrt(mv) if mv > 0 else 0.0), (math.sqrt(pv) if pv > 0 else 0.0)
        self._normals = ChunkedDraws([rng_for(c.seed, "plant") for c in cfgs], max(1, CHUNK * self._per_step),
                                     np.random.Generator.standard_normal)
        ref = make_controller(cfg.controller, p)
        self.pid = BatchPID(cfg.controller, ref.Ts, ref.u_max, ref.sign, self.b)
        self.r = np.full(self.b, float(self.sc.r0))
        self.rdot = np.zeros(self.b)
        self.k = 0
        self.y = self.r + (0.0 + self._sm * self._draw()) if self._mv else self.r + 0.0
        h = p.dt
        self._h, self._h6 = h, h / 6.0
        self._k_alpha = p.d / p.L
        self._den = p.J / p.R**2 + p.m
        self._mg = p.m * p.g

    def _draw(self) -> np.ndarray:
        """The next standard normal of every plant (each its own generator, in the scalar order)."""
        return self._normals.next()

    def step(self) -> LoopStep:
        p, Ts = self.p, self.Ts
        k = self.k
        t = k * Ts
        setpoint = self.sc.setpoint(t)
        y, r, rdot = self.y, self.r, self.rdot
        u = self.pid.step(setpoint, y)
        lim = p.theta_max
        u_applied = np.minimum(np.maximum(u + 0.0, -lim), lim)
        out = LoopStep(k, t, u_applied, y, r, rdot, np.full(self.b, setpoint), (r < -p.R) | (r > p.L + p.R))
        uu = np.minimum(np.maximum(u_applied, -lim), lim)
        alpha = self._k_alpha * uu
        bq = (0.0 - self._mg * np.sin(alpha)) / self._den  # see batch.plant._simulate_group
        h, h6 = self._h, self._h6
        hb, fb = 0.5 * h * bq, h * bq
        dv = h6 * (bq + 2.0 * bq + 2.0 * bq + bq)
        for _ in range(p.substeps):
            v2 = rdot + hb
            r = r + h6 * (rdot + 2.0 * v2 + 2.0 * v2 + (rdot + fb))
            rdot = rdot + dv
        if self._pv:
            rdot = rdot + (0.0 + self._sp * self._draw())
        y = r + (0.0 + self._sm * self._draw()) if self._mv else r + 0.0
        self.y, self.r, self.rdot = y, r, rdot
        self.k += 1
        return out


class FleetLoop:
    """Every plant of a fleet, stepped together (module docstring); ``step()`` gives :class:`LoopStep` over the
    fleet, in the fleet's plant order."""

    def __init__(self, cfgs: list[RunConfig], min_batch: int = 1) -> None:
        self.n = len(cfgs)
        groups: dict[str, list[int]] = {}
        self.scalar: list[tuple[int, LocalLoop]] = []
        for i, c in enumerate(cfgs):
            if fast_paths(c).plant is None:
                groups.setdefault(plant_key(c), []).append(i)
            else:
                self.scalar.append((i, LocalLoop.of_run(c)))
        self.batches: list[tuple[np.ndarray, BatchLoop]] = []
        for idx in groups.values():
            if len(idx) < min_batch:
                self.scalar.extend((i, LocalLoop.of_run(cfgs[i])) for i in idx)
            else:
                self.batches.append((np.array(idx), BatchLoop([cfgs[i] for i in idx])))
        self.Ts = cfgs[0].plant.Ts
        self.k = 0
        self.off_count = np.zeros(self.n, dtype=np.int64)
        self.first_off = np.full(self.n, np.nan)

    def step(self) -> LoopStep:
        if len(self.batches) == 1 and not self.scalar and len(self.batches[0][0]) == self.n:
            s = self.batches[0][1].step()  # the common case: one batch in fleet order
            if not np.array_equal(self.batches[0][0], np.arange(self.n)):
                s = _reorder(s, self.batches[0][0], self.n)
        else:
            s = LoopStep(self.k, self.k * self.Ts, *(np.empty(self.n) for _ in range(5)), np.empty(self.n, bool))
            for idx, b in self.batches:
                g = b.step()
                for f in ("u", "y", "r", "rdot", "setpoint", "off_beam"):
                    getattr(s, f)[idx] = getattr(g, f)
            for i, loop in self.scalar:
                x = loop.step()
                s.u[i], s.y[i], s.r[i], s.rdot[i], s.setpoint[i], s.off_beam[i] = (x.u, x.y, x.r, x.rdot, x.setpoint,
                                                                                   x.off_beam)
        new = s.off_beam & (self.off_count == 0)
        self.first_off[new] = s.t
        self.off_count += s.off_beam
        self.k += 1
        return s

    def beam(self, i: int) -> dict:
        """Plant i's beam-end report so far (:func:`twinsync.plant.loop.beam_report`'s fields)."""
        c = int(self.off_count[i])
        return {"samples_off_beam": c, "first_off_beam_s": float(self.first_off[i]) if c else None}


def _reorder(s: LoopStep, idx: np.ndarray, n: int) -> LoopStep:
    out = LoopStep(s.k, s.t, *(np.empty(n) for _ in range(5)), np.empty(n, bool))
    for f in ("u", "y", "r", "rdot", "setpoint", "off_beam"):
        getattr(out, f)[idx] = getattr(s, f)
    return out


__all__ = ["BatchLoop", "CHUNK", "FleetLoop", "LoopStep"]
