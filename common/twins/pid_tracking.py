"""Architecture III (``pid-tracking``): a PID drives the model so that y' tracks the received y; and III+
(``pid-feedforward``): the same PID as a correction on top of the received input, fed forward into the model.

III. The model is close to a double integrator y'' = K u with K its identified acceleration gain, so the PID
is written in acceleration units and divided by K::

    e_k   = y_rcv - y'_k                                   y_rcv: the newest received y (held on loss), m
    a_k   = kp e_k + ki sum(e) Ts + kd de/dt               m/s^2; de/dt through a filter of time constant tf
    u_k   = a_k / K + u0                                   rad, into the model

Gains kd = 3w, kp = 3w^2, ki = w^3 place the three closed-loop poles at s = -w; w = ``tracking_bandwidth``
(2.5 rad/s) trades the lag error in the transient (~ r''/w^2, under 2 cm at the plant's 0.1 m/s^2) against
the share of the 3.2 cm measurement noise that passes into y' (~ sqrt(w Ts)). tf = 1/(10 w).

III+. The same loop with the plant's own input fed forward (the newest received u, held on loss)::

    u_k   = u_rcv + a_k / K                                rad, into the model

The received u is the input that moved the plant from the received y on, so the model now reproduces the
plant's motion by itself and the PID only corrects what the model gets wrong: its state at the start, the
model's gain and operating-point errors (a few %), and the plant's process noise. The lag term r''/w^2 of III
is gone (r'' is fed forward), so the same trade-off (III's reasoning) now sets the model error that leaks
through, ~ dK/K r''/w^2 plus the velocity random walk, against the measurement noise that passes, ~ sqrt(w Ts):
the optimum of exactly this trade-off is the Kalman observer's bandwidth, (q / (r Ts^2))^(1/4) ~ 2.7 rad/s for
the paper's noise (:mod:`twinsync.twins.noise_model`), so III+ uses III's poles at -w with the same
``tracking_bandwidth`` (a sweep over w on the paper's scenario, seeds 0-9, has its minimum between 1.5 and
2.5 rad/s and is flat there: see the report of issue 8).

Both start like architecture I: ``honest`` -- nothing (output 0 m, the model idle) until the first packet,
whose y starts the model at rest there (x = [y, 0], e = 0: no kick); ``oracle`` -- the model starts at the
true r0 at tick 0, tracking r0 (and feeding forward u0) until the first packet (III: the behaviour before
issue 8). Every packet passes :class:`~twinsync.twins.gate.PacketGate`; refusals are counted in ``rejected``.
"""

from __future__ import annotations

from collections import Counter

from twinsync.impairment import Packet
from twinsync.twins import TwinContext, register
from twinsync.twins.gate import HeldSample, PacketGate
from twinsync.twins.model_state import ModelState


@register("pid-tracking")
class PidTrackingTwin:
    """Architecture III (module docstring); ``w`` (rad/s) overrides ``settings.tracking_bandwidth``."""

    feedforward = False

    def __init__(self, ctx: TwinContext, w: float | None = None):
        w = ctx.settings.tracking_bandwidth if w is None else float(w)
        self.w = w
        r0 = ctx.r0 if ctx.oracle else None
        self.model = ModelState(ctx.model, 0.0 if r0 is None else r0)
        self.Ts = ctx.model.Ts
        self.gain = ctx.model.acceleration_gain  # m/s^2 per rad
        self.kp, self.ki, self.kd = 3 * w * w, w**3, 3 * w
        self.tf = 1.0 / (10 * w)
        self.gate = PacketGate(ctx.settings.window)
        self.rejected: Counter[str] = self.gate.rejected
        self.held = HeldSample(self.gate)
        self.ref: float | None = r0  # newest received y (held on loss), m; None: none yet
        self.u_ff = self.model.u0  # newest received u (held on loss), rad; u0 (no input) until the first
        self.started = r0 is not None
        self.integral = 0.0
        self.d_state = 0.0
        self.e_prev = 0.0

    @property
    def newest(self) -> int:
        """Index of the newest received sample (-1: none yet)."""
        return self.held.k

    def receive(self, pkt: Packet) -> None:
        if self.held.receive(pkt):
            self.ref, self.u_ff = pkt.y, pkt.u
            if not self.started:
                self.model.start(pkt.y)
                self.started = True

    def step(self, k: int) -> float:
        self.gate.stepped(k)
        if not self.started:
            return 0.0
        y = self.model.y
        e = self.ref - y
        a = self.tf / (self.tf + self.Ts)
        self.d_state = a * self.d_state + (1.0 - a) * (e - self.e_prev) / self.Ts
        self.e_prev = e
        self.integral += e * self.Ts
        accel = self.kp * e + self.ki * self.integral + self.kd * self.d_state
        if self.feedforward:
            self.model.advance(self.u_ff + accel / self.gain)
        else:
            self.model.advance(accel / self.gain + self.model.u0)
        return y


@register("pid-feedforward")
class PidFeedforwardTwin(PidTrackingTwin):
    """Architecture III+ (module docstring): the received u fed forward, III's PID as the correction."""

    feedforward = True
