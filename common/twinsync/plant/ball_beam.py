"""The physical twin: the nonlinear ball and beam of the paper's eqs. (10)-(11).

Equation of motion (the paper's eq. 10, CTMS parameters; r measured from the beam's pivot end, m)::

    0 = (J/R^2 + m) r'' + m g sin(alpha) - m r alpha'^2,      alpha = (d/L) theta

The input is the servo gear angle theta (rad), saturated; the output is the ball position r (m). The
state [r, r', theta_actual] is integrated with fixed-step RK4 at an internal step ``dt`` under a
zero-order hold of the command, and sampled every ``Ts``. With ``servo_tau > 0`` the gear follows the
command through a first-order lag, so alpha' != 0 and the centripetal term acts; with ``servo_tau == 0``
the gear angle equals the (held) command.

Once per sample, process noise N(0, q) is added to the ball velocity (m/s) and the measurement is the
true position plus N(0, r) (m). The beam spans 0 <= r <= L; a ball beyond either end (by more than its
radius) is counted and the first time recorded (the model keeps integrating as if the beam were longer, so
the run stays defined).

Speed (the numbers are those of :func:`rk4_step` to the bit, ``tests/test_plant_pinned.py``): ``step`` hoists
the constants out of the right-hand side and inlines it in the same operation order; under the ideal servo the gear
angle is held over the sample, so r'' is the same at every stage of every substep and RK4 reduces to a few
additions (while every intermediate stays finite: see :meth:`BallBeamPlant._ideal`). The noise is drawn a block at
a time (:class:`NormalStream`) when the plant owns its generator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from twinsync.config import FaultConfig, NoiseConfig, PlantConfig
from twinsync.plant.faults import FaultSchedule

State = tuple[float, float, float]  # (r m, r' m/s, theta rad)

NOISE_BLOCK = 256  # standard normals drawn at once by a plant that owns its generator (LocalLoop.of_run; ~8 kB)
_BIG = 1e150  # the ideal-servo shortcut holds while |r|, |r'| and |h r''| stay below this (see BallBeamPlant._ideal)


def ball_beam_rhs(x: State, theta_cmd: float, p: PlantConfig) -> State:
    """Time derivative of the state (r m, r' m/s, theta rad) under a held gear command (rad)."""
    r, rdot, theta = x
    if p.servo_tau > 0:
        theta_dot = (theta_cmd - theta) / p.servo_tau
    else:  # ideal servo: the gear angle is the held command
        theta, theta_dot = theta_cmd, 0.0
    alpha = p.d / p.L * theta
    alpha_dot = p.d / p.L * theta_dot
    rddot = (p.m * r * alpha_dot * alpha_dot - p.m * p.g * math.sin(alpha)) / (p.J / p.R**2 + p.m)
    return (rdot, rddot, theta_dot)


def rk4_step(x: State, theta_cmd: float, h: float, p: PlantConfig) -> State:
    """One classical Runge-Kutta step of ``h`` seconds of the ball-and-beam equations (plain floats: fast)."""
    f = ball_beam_rhs
    a1, b1, c1 = f(x, theta_cmd, p)
    a2, b2, c2 = f((x[0] + 0.5 * h * a1, x[1] + 0.5 * h * b1, x[2] + 0.5 * h * c1), theta_cmd, p)
    a3, b3, c3 = f((x[0] + 0.5 * h * a2, x[1] + 0.5 * h * b2, x[2] + 0.5 * h * c2), theta_cmd, p)
    a4, b4, c4 = f((x[0] + h * a3, x[1] + h * b3, x[2] + h * c3), theta_cmd, p)
    h6 = h / 6.0
    return (
        x[0] + h6 * (a1 + 2.0 * a2 + 2.0 * a3 + a4),
        x[1] + h6 * (b1 + 2.0 * b2 + 2.0 * b3 + b4),
        x[2] + h6 * (c1 + 2.0 * c2 + 2.0 * c3 + c4),
    )


@dataclass
class BeamEndReport:
    """Where the ball left the beam (0 <= r <= L)."""

    samples_off: int = 0  # samples with the true position beyond an end
    first_time_s: float | None = None  # first sample time off the beam, s

    def as_dict(self) -> dict:
        return {"samples_off_beam": self.samples_off, "first_off_beam_s": self.first_time_s}


class NormalStream:
    """Standard normal draws of one generator, ``next()`` one at a time: the same numbers, in the same order, as one
    ``rng.standard_normal()`` call each (``Generator.standard_normal(n)`` fills its array by the same per-draw
    routine). With ``block > 1`` they are drawn ``block`` at a time; :attr:`rng` then first puts the generator
    exactly where the single draws would have left it (back to the block's start, the used draws drawn again), so
    the generator must be reached through :attr:`rng` while the stream holds it."""

    def __init__(self, rng: np.random.Generator, block: int = 1):
        self._rng, self.block = rng, max(1, int(block))
        self._buf: list[float] = []
        self._used = 0
        self._start: dict | None = None  # the generator's state at the block's first draw

    def next(self) -> float:
        if self._used == len(self._buf):
            if self.block == 1:
                return float(self._rng.standard_normal())
            self._start = self._rng.bit_generator.state
            self._buf, self._used = self._rng.standard_normal(self.block).tolist(), 0
        self._used += 1
        return self._buf[self._used - 1]

    @property
    def rng(self) -> np.random.Generator:
        """The generator, in the state the draws so far leave it (the rest of the block dropped)."""
        if self._used < len(self._buf):
            self._rng.bit_generator.state = self._start
            if self._used:
                self._rng.standard_normal(self._used)
        self._buf, self._used = [], 0
        return self._rng


class BallBeamPlant:
    """One ball-and-beam instance, stepped one sample at a time.

    ``step(u)`` holds the command ``u`` (rad, saturated) for one sample period, integrates, adds the
    process noise and returns the noisy measurement of the position at the *next* sample instant.
    ``measure()`` returns the measurement of the current instant (drawn once per sample). ``noise_block`` > 1
    draws the noise in blocks (:class:`NormalStream`: the same numbers; reach the generator through :attr:`rng`).
    """

    def __init__(self, config: PlantConfig, noise: NoiseConfig, rng: np.random.Generator, r0: float = 0.0,
                 rdot0: float = 0.0, faults: tuple[FaultConfig, ...] = (), noise_block: int = 1):
        self.config = config
        self.noise = noise
        self.faults = FaultSchedule(faults)
        self._normals = NormalStream(rng, noise_block)
        self._sd_process = math.sqrt(noise.process_var) if noise.process_var > 0 else None  # m/s
        self._sd_measure = math.sqrt(noise.measurement_var) if noise.measurement_var > 0 else None  # m
        self._lim = config.theta_max
        self._lo, self._hi = -config.R, config.L + config.R  # on the beam: lo <= r <= hi
        self._set_physics(config)
        self.x: State = (float(r0), float(rdot0), 0.0)
        self.k = 0
        self.beam = BeamEndReport()
        self._y = self._draw_measurement()
        self._check_beam()

    def _set_physics(self, phys: PlantConfig) -> None:
        """The parameters the ball obeys now (a fault may change them) and the constants of its equation."""
        cfg = self.config
        self._physics = phys
        try:
            self._den: float | None = phys.J / phys.R**2 + phys.m
        except ZeroDivisionError:  # R**2 underflows: rk4_step itself raises it, at the first step
            self._den = None
        self._m, self._mg, self._dl, self._tau = phys.m, phys.m * phys.g, phys.d / phys.L, phys.servo_tau
        h = cfg.dt
        self._h, self._hh, self._h6, self._n = h, 0.5 * h, h / 6.0, cfg.substeps
        # the ideal-servo shortcut's bounds: n^2 h B and m n^2 h B stay far below the largest float
        self._shortcut = phys.servo_tau <= 0 and self._n <= 10**6 and h <= 1e100 and abs(phys.m) < 1e45

    @property
    def rng(self) -> np.random.Generator:
        """The plant's generator, in the state its draws so far leave it."""
        return self._normals.rng

    @property
    def position(self) -> float:
        """True ball position, m."""
        return float(self.x[0])

    @property
    def velocity(self) -> float:
        """True ball velocity, m/s."""
        return float(self.x[1])

    @property
    def t(self) -> float:
        return self.k * self.config.Ts

    def measure(self) -> float:
        """Measured position at the current sample (m): truth plus measurement noise."""
        return self._y

    def saturate(self, u: float) -> float:
        lim = self._lim
        return float(min(max(u, -lim), lim))

    def step(self, u: float) -> float:
        """Apply gear command ``u`` (rad) for one period; return the next measured position (m)."""
        faults = self.faults
        if faults.pending and faults.advance(self.k * self.config.Ts):
            self._set_physics(faults.params(self.config))
        lim = self._lim
        u = float(min(max(u, -lim), lim))
        if faults.active:
            u = faults.actuator(u, self.x[2])
        if self._den is None:
            r, v, th = self._reference(u)
        else:
            r, v, th = self._lagged(u) if self._tau > 0 else self._ideal(u)
        normal = self._normals.next
        if self._sd_process is not None:
            v = v + (0.0 + self._sd_process * normal())
        self.x = (r, v, th)
        self.k = k = self.k + 1
        sd = self._sd_measure  # _draw_measurement and _check_beam, inlined
        y = r + (0.0 + sd * normal() if sd is not None else 0.0)
        if faults.active:
            y = faults.measurement(y)
        self._y = y
        if not self._lo <= r <= self._hi:
            beam = self.beam
            beam.samples_off += 1
            if beam.first_time_s is None:
                beam.first_time_s = k * self.config.Ts
        return y

    def _ideal(self, u: float) -> State:
        """One sample under the ideal servo: :func:`rk4_step` ``substeps`` times, then the gear at ``u``.

        The gear angle is the held command, so alpha' = 0 and r'' = (m r 0 0 - m g sin(alpha)) / den at every
        stage: the first term is a signed zero while m r stays finite, and zero minus a non-zero S is -S exactly,
        so r'' is one number c and the stages reduce to the additions below (each rounded as in rk4_step). That
        holds while every stage's r and r' are finite: |r|, |r'|, |h c| < 1e150 with the bounds of
        :meth:`_set_physics`. Otherwise (and for S = 0, whose signed zero would matter) rk4_step itself runs."""
        r, v, _ = self.x
        s = self._mg * math.sin(self._dl * u)
        c = (0.0 - s) / self._den
        h = self._h
        hc = h * c
        if not (self._shortcut and s != 0.0 and -_BIG < hc < _BIG and -_BIG < r < _BIG and -_BIG < v < _BIG):
            return self._reference(u)
        h6 = self._h6
        hb = self._hh * c
        dv = h6 * (c + 2.0 * c + 2.0 * c + c)
        for _ in range(self._n):
            w = 2.0 * (v + hb)  # 2 a2 = 2 a3 (b2 = b1)
            r = r + h6 * (v + w + w + (v + hc))
            v = v + dv
        return (r, v, u)

    def _reference(self, u: float) -> State:
        """One sample by :func:`rk4_step` itself (what the fast paths reproduce)."""
        x, dt, phys = self.x, self._h, self._physics
        for _ in range(self._n):
            x = rk4_step(x, u, dt, phys)
        return x if self._tau > 0 else (x[0], x[1], u)

    def _lagged(self, u: float) -> State:
        """One sample under the servo lag: :func:`rk4_step` ``substeps`` times with ball_beam_rhs inlined (its
        constants hoisted, every operation in the same order)."""
        r, v, th = self.x
        m, mg, den, dl, tau = self._m, self._mg, self._den, self._dl, self._tau
        h, hh, h6, sin = self._h, self._hh, self._h6, math.sin
        for _ in range(self._n):
            t1 = (u - th) / tau
            d = dl * t1
            b1 = (m * r * d * d - mg * sin(dl * th)) / den
            r2, v2, th2 = r + hh * v, v + hh * b1, th + hh * t1
            t2 = (u - th2) / tau
            d = dl * t2
            b2 = (m * r2 * d * d - mg * sin(dl * th2)) / den
            r3, v3, th3 = r + hh * v2, v + hh * b2, th + hh * t2
            t3 = (u - th3) / tau
            d = dl * t3
            b3 = (m * r3 * d * d - mg * sin(dl * th3)) / den
            r4, v4, th4 = r + h * v3, v + h * b3, th + h * t3
            t4 = (u - th4) / tau
            d = dl * t4
            b4 = (m * r4 * d * d - mg * sin(dl * th4)) / den
            r, v, th = (r + h6 * (v + 2.0 * v2 + 2.0 * v3 + v4), v + h6 * (b1 + 2.0 * b2 + 2.0 * b3 + b4),
                        th + h6 * (t1 + 2.0 * t2 + 2.0 * t3 + t4))
        return (r, v, th)

    def _draw_measurement(self) -> float:
        sd = self._sd_measure
        y = self.x[0] + (0.0 + sd * self._normals.next() if sd is not None else 0.0)
        return self.faults.measurement(y) if self.faults.active else y

    @property
    def on_beam(self) -> bool:
        """The ball is on the beam: its centre within [-R, L + R] (the beam spans [0, L] inclusive; a ball whose
        centre is less than its own radius beyond an end still rests on it, so a ball starting at r0 = 0 that
        noise nudges by micrometres is not "off the beam")."""
        return self._lo <= self.x[0] <= self._hi

    def _check_beam(self) -> None:
        if not self._lo <= self.x[0] <= self._hi:
            self.beam.samples_off += 1
            if self.beam.first_time_s is None:
                self.beam.first_time_s = self.t


__all__ = ["BallBeamPlant", "BeamEndReport", "NOISE_BLOCK", "NormalStream", "State", "ball_beam_rhs", "rk4_step"]
