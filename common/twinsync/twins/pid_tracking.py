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
model's gain and operating-point errors (a few %), and the plant's process noise. Tuning by III's reasoning --
the error that leaks through against the measurement noise that passes -- with the lag term r''/w^2 gone (r''
is fed forward), the error left is an observer's: for the loop e -> PID -> 1/s^2 with poles at -w (kd = 3w,
kp = 3w^2, ki = w^3), the plant's velocity random walk (intensity q / Ts, (m/s^2)^2 s) reaches y' through
s / (s + w)^3 and the measurement noise (intensity r Ts, m^2 s) through T(s) = (kd s^2 + kp s + ki) / (s + w)^3::

    var_process = (q / Ts) * integral |jw' / (jw' + w)^3|^2 dw' / 2 pi = (q / Ts) / (16 w^3)
    var_noise   = (r Ts)   * integral |T(jw')|^2 dw' / 2 pi           = (r Ts) 33 w / 16
    d(var_process + var_noise) / dw = 0   =>   w = (q / (11 r Ts^2))^(1/4)

(the Kalman observer of the same plant, a Butterworth pair, sits at (q / (r Ts^2))^(1/4) ~ 2.7 rad/s; this
three-pole loop with its integrator passes more noise per rad/s of bandwidth, so its optimum lies 11^(1/4) ~
1.8x lower). q and r are the honest twin's (:func:`~twinsync.twins.noise_model.noise_from_model`: the
identified noise model) or, oracle, the plant's: w ~ 1.46 rad/s for the paper's noise (5e-6, 1e-3); III+ does
not read ``tracking_bandwidth`` (III's setting). A sweep over w on the paper's scenario (seeds 0-9, mean
|e| against the truth) agrees: 1.0 -> 6.9 mm, 1.5 -> 6.4 mm, 2.0 -> 6.7 mm, 2.5 -> 7.4 mm, 3.0 -> 8.1 mm.
A residual gain error dK/K of the model, a step of plant acceleration r'' through s / (s + w)^3, peaks at
0.27 dK/K r'' / w^2 (~0.6 mm for 5 % of 0.1 m/s^2 at 1.46 rad/s).

Both start like architecture I: ``honest`` -- nothing (output 0 m, the model idle) until the first packet,
whose y starts the model at rest there (x = [y, 0], e = 0: no kick); ``oracle`` -- the model starts at the
true r0 at tick 0, tracking r0 (and feeding forward u0) until the first packet. Every packet passes
:class:`~twinsync.twins.gate.PacketGate`; refusals are counted in ``rejected``.
"""

from __future__ import annotations

from collections import Counter

from twinsync.link.impairment import Packet
from twinsync.twins import TwinContext, register
from twinsync.twins.gate import HeldSample, PacketGate
from twinsync.twins.linear2 import ModelState
from twinsync.twins.noise_model import noise_fit_of

# The III+ bandwidth is kept within [W_MIN, W_MAX_TS / Ts] whatever the noise model says: slower than 0.1 rad/s
# (a 10 s time constant) the twin would not correct its start within a run; faster than 0.1 / Ts the discrete
# loop (and its derivative filter, 1/(10 w) < Ts) no longer behaves as its continuous design.
W_MIN = 0.1  # rad/s
W_MAX_TS = 0.1  # w Ts at most


@register("pid-tracking")
class PidTrackingTwin:
    """Architecture III (module docstring); ``w`` (rad/s) overrides ``settings.tracking_bandwidth``."""

    feedforward = False

    def __init__(self, ctx: TwinContext, w: float | None = None):
        w = self.bandwidth(ctx) if w is None else float(w)
        self.w = w  # closed-loop bandwidth, rad/s (three poles at -w)
        r0 = ctx.r0 if ctx.oracle else None
        self.model = ModelState(ctx.model, 0.0 if r0 is None else r0)
        self.before = ctx.prior_r  # the output before the first packet, m
        self.Ts = ctx.model.Ts
        self.gain = ctx.model.acceleration_gain  # m/s^2 per rad
        self.kp, self.ki, self.kd = 3 * w * w, w**3, 3 * w
        self.tf = 1.0 / (10 * w)
        self.gate = PacketGate(ctx.settings.window, ctx.limits)
        self.rejected: Counter[str] = self.gate.rejected
        self.held = HeldSample(self.gate)
        self.ref: float | None = r0  # newest received y (held on loss), m; None: none yet
        self.u_ff = self.model.u0  # newest received u (held on loss), rad; u0 (no input) until the first
        self.started = r0 is not None
        self.integral = 0.0
        self.d_state = 0.0
        self.e_prev = 0.0

    @staticmethod
    def bandwidth(ctx: TwinContext) -> float:
        """III: ``settings.tracking_bandwidth`` (rad/s)."""
        return ctx.settings.tracking_bandwidth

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
            return self.before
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

    @staticmethod
    def bandwidth(ctx: TwinContext) -> float:
        """III+: w = (q / (11 r Ts^2))^(1/4) rad/s (module docstring), q and r as the knowledge level allows."""
        if ctx.oracle:
            assert ctx.noise is not None  # TwinContext guarantees it for oracle
            q, r = ctx.noise.process_var, ctx.noise.measurement_var
        else:
            fit = noise_fit_of(ctx)
            q, r = fit.q, fit.r
        return feedforward_bandwidth(q, r, ctx.model.Ts)


def feedforward_bandwidth(q: float, r: float, Ts: float) -> float:
    """The III+ loop's bandwidth (rad/s) minimising process-noise leak plus measurement-noise pass-through:
    w = (q / (11 r Ts^2))^(1/4) for velocity noise q ((m/s)^2 per sample), measurement noise r (m^2), Ts (s),
    kept within [W_MIN, W_MAX_TS / Ts]."""
    if not (q >= 0 and r > 0):
        raise ValueError(f"the III+ bandwidth needs q >= 0 and r > 0 (got q {q}, r {r})")
    w = (q / (11.0 * r * Ts * Ts)) ** 0.25
    return min(max(w, W_MIN), W_MAX_TS / Ts)


__all__ = ["PidFeedforwardTwin", "PidTrackingTwin", "W_MAX_TS", "W_MIN", "feedforward_bandwidth"]
