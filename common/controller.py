"""The plant's local controller: a discrete PID on the measured position.

Sign convention: the ball-and-beam gain is negative (a positive gear angle rolls the ball towards r = 0),
so the gear command is ``theta = -sign * (P + I + D)`` with ``sign = +1`` for the paper's plant.

* P and I act on the error e = r_set - y (m); D acts on -y (derivative on measurement, no setpoint kick),
  through a first-order filter of time constant ``tf`` (s), discretised by backward Euler.
* Anti-windup by conditional integration: the integrator does not grow while the output is saturated in
  the direction the error would push it.

Default gains (see README "Local controller"): the linearised loop is K/s^2 with K = 0.21 m/s^2/rad, so a
PD gives s^2 + K kd s + K kp; kp = 1.0 rad/m, kd = 3.5 rad s/m put the poles at wn ~ 0.46 rad/s,
zeta ~ 0.80. The derivative filter tf = 0.7 s keeps the 3.2 cm measurement noise to ~0.16 rad of gear
angle (kd sigma / tf), so after the first transient the 0.5 rad saturation is hit ~2 % of the time
(a sweep over kd and tf traded this against overshoot and tracking error). A small ki removes offsets
from model error and the ramp's velocity error without much overshoot.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class PIDConfig:
    """Gains in rad per m of error (kp), rad/(m s) (ki), rad s/m (kd); tf derivative filter (s)."""

    kp: float = 1.0
    ki: float = 0.02
    kd: float = 3.5
    tf: float = 0.7
    Ts: float = 0.01
    u_max: float = 0.5  # output saturation, rad
    sign: float = -1.0  # plant gain sign: theta = sign * (P + I + D)


class PID:
    """One controller instance; ``step(setpoint, y)`` returns the saturated gear command (rad)."""

    def __init__(self, config: PIDConfig):
        self.c = config
        self.integral = 0.0
        self.d_state = 0.0
        self.y_prev: float | None = None
        self.saturated = False

    def step(self, setpoint: float, y: float) -> float:
        c = self.c
        e = setpoint - y
        if self.y_prev is None:
            self.y_prev = y
        a = c.tf / (c.tf + c.Ts)
        self.d_state = a * self.d_state - (1.0 - a) * (y - self.y_prev) / c.Ts
        self.y_prev = y
        v = c.kp * e + c.ki * self.integral + c.kd * self.d_state
        u = c.sign * v
        u_sat = min(max(u, -c.u_max), c.u_max)
        self.saturated = u_sat != u
        # conditional integration: only integrate when not saturated or when it unwinds
        if not self.saturated or (e * v < 0):
            self.integral += e * c.Ts
        return u_sat
