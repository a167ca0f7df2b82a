"""Architecture III: a PID drives the model so that y' tracks the received y.

Tuning: the model is close to a double integrator y'' = K u with K its identified acceleration gain, so the
PID is written in acceleration units and divided by K. Gains kd = 3w, kp = 3w^2, ki = w^3 place the three
closed-loop poles at s = -w; w = 2.5 rad/s trades the lag error in the transient (~ r''/w^2, under 2 cm at
the plant's 0.1 m/s^2) against the share of the 3.2 cm measurement noise that passes into y' (~ sqrt(w Ts)).
The derivative uses a first-order filter of time constant 1/(10 w). On loss the reference is held.
"""

from __future__ import annotations

from twinsync.impairment import Packet
from twinsync.twins import TwinContext, register
from twinsync.twins.model_state import ModelState


@register("pid-tracking")
class PidTrackingTwin:
    def __init__(self, ctx: TwinContext):
        w = ctx.settings.tracking_bandwidth
        self.model = ModelState(ctx.model, ctx.scenario.r0)
        self.Ts = ctx.model.Ts
        self.gain = ctx.model.acceleration_gain
        self.kp, self.ki, self.kd = 3 * w * w, w**3, 3 * w
        self.tf = 1.0 / (10 * w)
        self.ref = ctx.scenario.r0  # newest received y (held on loss), m
        self.newest = -1
        self.integral = 0.0
        self.d_state = 0.0
        self.e_prev = 0.0

    def receive(self, pkt: Packet) -> None:
        if pkt.k > self.newest:
            self.newest, self.ref = pkt.k, pkt.y

    def step(self, k: int) -> float:
        y = self.model.y
        e = self.ref - y
        a = self.tf / (self.tf + self.Ts)
        self.d_state = a * self.d_state + (1.0 - a) * (e - self.e_prev) / self.Ts
        self.e_prev = e
        self.integral += e * self.Ts
        accel = self.kp * e + self.ki * self.integral + self.kd * self.d_state
        self.model.advance(accel / self.gain + self.model.u0)
        return y
