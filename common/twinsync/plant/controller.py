"""The plant's local controller: a discrete PID on the measured position (or a PD on a filtered one).

Sign convention: the ball-and-beam gain is negative (a positive gear angle rolls the ball towards r = 0),
so the gear command is ``theta = sign * (P + I + D)`` with ``sign`` the sign of the plant's gain (-1 here).

* P and I act on the error e = r_set - y (m); D acts on -y (derivative on measurement, no setpoint kick),
  through a first-order filter of time constant ``tf`` (s), discretised by backward Euler.
* Anti-windup by conditional integration: the integrator does not grow while the output is saturated in
  the direction the error would push it.

Default gains (see docs/science.md, "The local controller"): the linearised loop is K/s^2 with K = 0.21 m/s^2/rad, so a
PD gives s^2 + K kd s + K kp; kp = 1.0 rad/m, kd = 3.5 rad s/m put the poles at wn ~ 0.46 rad/s,
zeta ~ 0.80. The derivative filter tf = 0.7 s keeps the 3.2 cm measurement noise to ~0.16 rad of gear
angle (kd sigma / tf), so after the first transient the 0.5 rad saturation is hit ~2 % of the time
(a sweep over kd and tf traded this against overshoot and tracking error). A small ki removes offsets
from model error and the ramp's velocity error without much overshoot.
"""

from __future__ import annotations

import math
from typing import Protocol

from twinsync.config import ControllerConfig, PlantConfig


class Controller(Protocol):
    """A local controller: ``step(setpoint m, measured y m) -> gear command rad`` once per sample."""

    saturated: bool

    def step(self, setpoint: float, y: float) -> float: ...


class PID:
    """One PID instance (structure ``pid``); ``step(setpoint, y)`` returns the saturated gear command (rad).

    ``Ts`` sample period (s), ``u_max`` output saturation (rad), ``sign`` of the plant gain (theta = sign v).
    """

    def __init__(self, config: ControllerConfig, Ts: float, u_max: float, sign: float = -1.0):
        self.c = config
        self.Ts, self.u_max, self.sign = Ts, u_max, sign
        self.integral = 0.0
        self.d_state = 0.0
        self.y_prev: float | None = None
        self.saturated = False
        # per-sample constants, hoisted (the same values step() would compute each time)
        self._a = config.tf / (config.tf + Ts)
        self._b = 1.0 - self._a
        self._kp, self._ki, self._kd = config.kp, config.ki, config.kd

    def step(self, setpoint: float, y: float) -> float:
        Ts = self.Ts
        e = setpoint - y
        y_prev = self.y_prev
        if y_prev is None:
            y_prev = y
        d_state = self._a * self.d_state - self._b * (y - y_prev) / Ts  # filtered -dy/dt, backward Euler
        self.d_state = d_state
        self.y_prev = y
        v = self._kp * e + self._ki * self.integral + self._kd * d_state
        u = self.sign * v
        lim = self.u_max
        u_sat = min(max(u, -lim), lim)
        self.saturated = saturated = u_sat != u
        # conditional integration: only integrate when not saturated or when it unwinds
        if not saturated or (e * v < 0):
            self.integral += e * Ts
        return u_sat


class FilteredPD:
    """A PD on a low-passed measurement (structure ``pd-filtered``, e.g. CTMS's Kp = Kd = 10 design)::

        y_f[k] = a y_f[k-1] + (1 - a) y[k],   a = tau / (tau + Ts)      (first-order low-pass, backward Euler)
        v = kp (r_set - y_f) - kd (y_f[k] - y_f[k-1]) / Ts,   theta = sign v, saturated at +-u_max
    """

    def __init__(self, config: ControllerConfig, Ts: float, u_max: float, sign: float = -1.0):
        self.c = config
        self.Ts, self.u_max, self.sign = Ts, u_max, sign
        self.y_f: float | None = None
        self.saturated = False
        self._a = config.filter_tau / (config.filter_tau + Ts)  # hoisted (the value step() would compute)
        self._b = 1.0 - self._a

    def step(self, setpoint: float, y: float) -> float:
        c, Ts = self.c, self.Ts
        y_prev = self.y_f
        if y_prev is None:
            y_prev = y
        y_f = self._a * y_prev + self._b * y
        v = c.kp * (setpoint - y_f) - c.kd * (y_f - y_prev) / Ts
        self.y_f = y_f
        u = self.sign * v
        u_sat = min(max(u, -self.u_max), self.u_max)
        self.saturated = u_sat != u
        return u_sat


STRUCTURES = {"pid": PID, "pd-filtered": FilteredPD}


def make_controller(config: ControllerConfig, plant: PlantConfig) -> Controller:
    """The controller of ``config.structure`` for a plant: its Ts, saturation and the sign of its gain."""
    sign = math.copysign(1.0, plant.acceleration_gain)
    return STRUCTURES[config.structure](config, plant.Ts, plant.theta_max, sign)


__all__ = ["Controller", "FilteredPD", "PID", "STRUCTURES", "make_controller"]
