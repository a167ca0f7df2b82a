"""The physical twin: the nonlinear ball and beam of the paper's eqs. (10)-(11).

Equation of motion (the paper's eq. 10, CTMS parameters; r measured from the beam's pivot end, m)::

    0 = (J/R^2 + m) r'' + m g sin(alpha) - m r alpha'^2,      alpha = (d/L) theta

The input is the servo gear angle theta (rad), saturated; the output is the ball position r (m). The
state [r, r', theta_actual] is integrated with fixed-step RK4 at an internal step ``dt`` under a
zero-order hold of the command, and sampled every ``Ts``. With ``servo_tau > 0`` the gear follows the
command through a first-order lag, so alpha' != 0 and the centripetal term acts; with ``servo_tau == 0``
the gear angle equals the (held) command.

Once per sample, process noise N(0, q) is added to the ball velocity (m/s) and the measurement is the
true position plus N(0, r) (m). The beam spans 0 <= r <= L; a ball beyond either end is counted and the
first time recorded (the model keeps integrating as if the beam were longer, so the run stays defined).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class BallBeamParams:
    """Physical parameters (SI units), defaults from the CTMS ball-and-beam page."""

    m: float = 0.111  # ball mass, kg
    R: float = 0.015  # ball radius, m
    d: float = 0.03  # lever arm offset, m
    g: float = 9.8  # gravity, m/s^2
    L: float = 1.0  # beam length, m
    J: float = 9.99e-6  # ball moment of inertia, kg m^2
    theta_max: float = 0.5  # gear angle saturation, rad
    servo_tau: float = 0.0  # servo first-order lag, s (0: none)

    @property
    def acceleration_gain(self) -> float:
        """Linearised r'' per rad of gear angle (m/s^2/rad): -m g d / (L (J/R^2 + m)) ~ -0.21."""
        return -self.m * self.g * self.d / (self.L * (self.J / self.R**2 + self.m))


@dataclass(frozen=True)
class PlantConfig:
    """Sampling, integration and noise settings."""

    params: BallBeamParams = field(default_factory=BallBeamParams)
    Ts: float = 0.01  # sample period, s
    dt: float = 0.001  # internal RK4 step, s
    process_var: float = 5e-6  # variance of the velocity noise added once per sample, (m/s)^2
    measurement_var: float = 1e-3  # variance of the position measurement noise, m^2

    def __post_init__(self) -> None:
        if self.Ts <= 0 or self.dt <= 0:
            raise ValueError(f"Ts and dt must be positive (got Ts={self.Ts}, dt={self.dt})")
        n = round(self.Ts / self.dt)
        if n < 1 or abs(n * self.dt - self.Ts) > 1e-9 * self.Ts:
            raise ValueError(f"Ts={self.Ts} s must be a whole multiple of dt={self.dt} s")
        if self.process_var < 0 or self.measurement_var < 0:
            raise ValueError("noise variances must be >= 0")

    @property
    def substeps(self) -> int:
        return round(self.Ts / self.dt)


State = tuple[float, float, float]  # (r m, r' m/s, theta rad)


def ball_beam_rhs(x: State, theta_cmd: float, p: BallBeamParams) -> State:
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


def rk4_step(x: State, theta_cmd: float, h: float, p: BallBeamParams) -> State:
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

    def __init__(self, config: PlantConfig, rng: np.random.Generator, r0: float = 0.0, rdot0: float = 0.0):
        self.config = config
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
        lim = self.config.params.theta_max
        return float(min(max(u, -lim), lim))

    def step(self, u: float) -> float:
        """Apply gear command ``u`` (rad) for one period; return the next measured position (m)."""
        cfg = self.config
        u = self.saturate(u)
        x = self.x
        for _ in range(cfg.substeps):
            x = rk4_step(x, u, cfg.dt, cfg.params)
        if cfg.params.servo_tau <= 0:
            x = (x[0], x[1], u)
        if cfg.process_var > 0:
            x = (x[0], x[1] + float(self.rng.normal(0.0, math.sqrt(cfg.process_var))), x[2])
        self.x = x
        self.k += 1
        self._y = self._draw_measurement()
        self._check_beam()
        return self._y

    def _draw_measurement(self) -> float:
        var = self.config.measurement_var
        return float(self.x[0] + (self.rng.normal(0.0, math.sqrt(var)) if var > 0 else 0.0))

    def _check_beam(self) -> None:
        if not 0.0 <= self.x[0] <= self.config.params.L:
            self.beam.samples_off += 1
            if self.beam.first_time_s is None:
                self.beam.first_time_s = self.t
