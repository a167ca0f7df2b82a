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
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from twinsync.config import FaultConfig, NoiseConfig, PlantConfig
from twinsync.faults import FaultSchedule

State = tuple[float, float, float]  # (r m, r' m/s, theta rad)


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


class BallBeamPlant:
    """One ball-and-beam instance, stepped one sample at a time.

    ``step(u)`` holds the command ``u`` (rad, saturated) for one sample period, integrates, adds the
    process noise and returns the noisy measurement of the position at the *next* sample instant.
    ``measure()`` returns the measurement of the current instant (drawn once per sample).
    """

    def __init__(self, config: PlantConfig, noise: NoiseConfig, rng: np.random.Generator, r0: float = 0.0,
                 rdot0: float = 0.0, faults: tuple[FaultConfig, ...] = ()):
        self.config = config
        self.noise = noise
        self.faults = FaultSchedule(faults)
        self._physics = config  # the parameters the ball obeys now (a fault may change them)
        self.rng = rng
        self.x: State = (float(r0), float(rdot0), 0.0)
        self.k = 0
        self.beam = BeamEndReport()
        self._y = self._draw_measurement()
        self._check_beam()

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
        lim = self.config.theta_max
        return float(min(max(u, -lim), lim))

    def step(self, u: float) -> float:
        """Apply gear command ``u`` (rad) for one period; return the next measured position (m)."""
        cfg = self.config
        if self.faults.advance(self.t):
            self._physics = self.faults.params(cfg)
        u = self.faults.actuator(self.saturate(u), self.x[2]) if self.faults.active else self.saturate(u)
        x = self.x
        phys = self._physics
        for _ in range(cfg.substeps):
            x = rk4_step(x, u, cfg.dt, phys)
        if cfg.servo_tau <= 0:
            x = (x[0], x[1], u)
        if self.noise.process_var > 0:
            x = (x[0], x[1] + float(self.rng.normal(0.0, math.sqrt(self.noise.process_var))), x[2])
        self.x = x
        self.k += 1
        self._y = self._draw_measurement()
        self._check_beam()
        return self._y

    def _draw_measurement(self) -> float:
        var = self.noise.measurement_var
        y = float(self.x[0] + (self.rng.normal(0.0, math.sqrt(var)) if var > 0 else 0.0))
        return self.faults.measurement(y) if self.faults.active else y

    @property
    def on_beam(self) -> bool:
        """The ball is on the beam: its centre within [-R, L + R] (the beam spans [0, L] inclusive; a ball whose
        centre is less than its own radius beyond an end still rests on it, so a ball starting at r0 = 0 that
        noise nudges by micrometres is not "off the beam")."""
        c = self.config
        return -c.R <= self.x[0] <= c.L + c.R

    def _check_beam(self) -> None:
        if not self.on_beam:
            self.beam.samples_off += 1
            if self.beam.first_time_s is None:
                self.beam.first_time_s = self.t
