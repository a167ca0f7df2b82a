"""Architecture II: a Kalman observer on the identified model, fed with the received u and y.

The filter, in the model's physical basis x = [position m, velocity m/s] (``IdentifiedModel.physical``)::

    x_{k+1} = A x_k + B (u_k - u0) + G w_k,   G = [0, 1]^T,  w ~ N(0, q)     process noise on the velocity
    y_k     = C x_k + v_k,                                    v ~ N(0, r)     measurement noise

What it knows depends on ``settings.knowledge`` (:class:`~twinsync.twins.TwinContext`):

* ``honest``: q and r are derived from the identified noise model alone (:func:`noise_from_model`: the ARMAX C
  polynomial and innovations variance *are* a steady-state Kalman predictor; (q, r) is the pair whose DARE
  reproduces its gain K and its innovations variance S). The initial state is unknown: the prior is diffuse in
  position and broad in velocity, and the filter starts at the first sample it receives with the exact limit
  of a diffuse position prior after that sample's update::

      x_0|0 = [y_first, 0]                  (P11 -> infinity: the update takes the measurement whole)
      P_0|0 = diag(r, V0),  V0 = (1 m/s)^2  (PRIOR_VELOCITY_VAR; a drawn initial state's stated velocity
                                           variance where the scenario draws it: twinsync.twins.prior_velocity_var)

  V0: the twin does not know that the ball starts at rest, only that it is a ball on a beam: from rest at the
  full gear angle it reaches sqrt(2 |K| theta_max L) ~ 0.46 m/s over a 1 m beam, so 1 m/s is a prior that
  excludes no velocity the plant can have (~2 sigma beyond the fastest) and is otherwise uninformative; the
  data overrule it within a few tenths of a second (the velocity variance after n samples is ~ 12 r / (n^3
  Ts^2): 0.1 (m/s)^2 after 0.1 s). Its cost is measured: over the paper's scenario, seeds 0-9, the honest
  nowcast's mean |e| is 1.06x the bound against 1.04x for the oracle's prior at rest; a prior of (0.5 m/s)^2
  gains 0.3 %, one of (0.1 m/s)^2 1 % (knowing "at rest" is what closes the gap).

  Before its first packet the twin outputs the diffuse prior's mean, 0 m (it knows nothing of the plant yet), or
  a drawn initial state's stated mean position (``TwinContext.prior_r``).
* ``oracle``: Q = diag(0, noise.process_var), R = noise.measurement_var (the plant's true noise), prior
  x0 = [r0, 0], P0 = diag(measurement_var, 1e-4) at sample 0, predicted to the first received sample (with
  u = 0 rad, none received yet) and updated with it.

Packets are buffered by sample index and folded in sample order; a gap (a lost packet) is bridged predict-only
with the last received input held. Nothing that can still be used is thrown away: a packet that arrives late or
out of order (older than the newest folded sample, but within ``settings.window`` samples of the newest
accepted one: k > head - window) rewinds the filter to the posterior (x, P) of the folded sample before it --
kept in a ring over the window, plus the newest one before the window as an anchor -- and re-filters every
buffered sample after it, so the estimate is always that of a batch filter over the accepted packets sorted by
k (tested, exactly). Several late packets in one tick cost one re-filter; packets in order cost none.
Refused and counted in ``rejected`` (a Counter by reason; see :mod:`twinsync.twins.gate`): duplicates, packets
older than the window, packets from beyond the twin's own future, non-finite or absurd values. ``refiltered``
counts the samples folded again after a rewind.

``kalman`` outputs the estimate of the newest folded sample (the paper's observer, which lags by the network
delay); ``kalman-nowcast`` predicts that estimate forward to the twin's "now" k with the input held.
"""

from __future__ import annotations

import numpy as np

from twinsync.link.impairment import Packet
from twinsync.twins import TwinContext, register
from twinsync.twins import linear2 as lin
from twinsync.twins.noise_model import NoiseFit, noise_fit_of
from twinsync.twins.ring import PacketRing


@register("kalman")
class KalmanTwin:
    """Architecture II (see the module docstring), the reference :class:`~twinsync.twins.forms.KalmanFilter`. ``kf``
    is the filter (a filterpy-like view of
    :class:`~twinsync.twins.linear2.Kalman2`, its arithmetic written out on floats); ``noise_fit`` the derived
    (q, r) (honest; None for oracle; the argument gives it if already known); ``rejected`` the refusals by reason;
    ``refiltered`` the re-folded samples."""

    nowcast = False

    def __init__(self, ctx: TwinContext, noise_fit: NoiseFit | None = None):
        A, B, C = ctx.model.physical()
        self.oracle = ctx.oracle
        self.noise_fit: NoiseFit | None = None
        if ctx.oracle:
            assert ctx.noise is not None and ctx.r0 is not None  # TwinContext guarantees both for oracle
            q, r = ctx.noise.process_var, ctx.noise.measurement_var
            x0, P0 = np.array([[ctx.r0], [0.0]]), np.diag([r, ctx.velocity_var])
        else:
            self.noise_fit = noise_fit if noise_fit is not None else noise_fit_of(ctx)
            q, r = self.noise_fit.q, self.noise_fit.r
            # diffuse: x0 = [prior_r, 0] is only the output before the first packet; _start takes the first sample
            x0, P0 = np.array([[ctx.prior_r], [0.0]]), np.diag([r, ctx.velocity_var])
        self.m = lin.Coeffs.of(ctx.model)
        self._c = self.m.floats()
        self.kf = lin.Kalman2(self.m, q, r, x0.copy(), P0.copy())  # floats, written out (twinsync.twins.linear2)
        self.q, self.r = float(q), float(r)
        self.x0, self.P0 = x0, P0
        self.u0 = ctx.model.u0
        self.ring = PacketRing(ctx.settings.window, ctx.limits)  # the buffered packets and posteriors (state: (x, P))
        self._now: tuple[int, int, tuple[float, float]] | None = None  # (epoch, k, x predicted to k)

    # the ring's figures, read by tests and studies
    rejected = property(lambda self: self.ring.rejected)
    refiltered = property(lambda self: self.ring.refiltered)
    packets = property(lambda self: self.ring.packets)
    posts = property(lambda self: self.ring.posts)
    newest = property(lambda self: self.ring.newest)

    # ---- packets -----------------------------------------------------------------------------------------
    def receive(self, pkt: Packet) -> None:
        """Buffer a delivered packet for the next step (or count and drop it: see the module docstring)."""
        self.ring.receive(pkt)

    # ---- filtering ---------------------------------------------------------------------------------------
    def _start(self, pkt: Packet) -> None:
        """The first sample: the prior at sample 0 predicted to it (the input taken as 0 rad until one is received)
        and updated with it (oracle), or the diffuse prior's limit (honest)."""
        kf, m = self.kf, self.m
        if self.oracle:  # the prior is at sample 0: predicted to the first sample with no input received yet
            kf.x, kf.P = self.x0.copy(), self.P0.copy()
            st = kf.s
            for _ in range(pkt.k):
                st = lin.predict(st, 0.0 - self.u0, m, self.q)
            kf.s = lin.update(st, pkt.y, m, self.r)
        else:
            kf.x = np.array([[pkt.y], [0.0]])  # x_0|0 = [y, 0]
            kf.P = self.P0.copy()  # P_0|0 = diag(r, V0)

    def _fold(self) -> None:
        """Fold every buffered sample from the oldest unfolded one on, in sample order (rewinding if needed)."""
        ring, kf = self.ring, self.kf
        plan = ring.plan()
        if plan is None:
            return
        if plan.resume is not None:  # a late packet: back to the posterior before it
            kf.s = plan.resume
        c, q, r, u0 = self._c, self.q, self.r, self.u0
        fold, packets = lin.predict_update, ring.packets
        last, u_hold = plan.last, plan.u_hold
        for k in plan.todo:
            pkt = packets[k]
            if last is None:
                self._start(pkt)
            else:  # k - last - 1 lost samples, then this one: predict with u held, then update
                kf.s = fold(kf.s, k - last, u_hold - u0, pkt.y, c, q, r)
            ring.keep(k, kf.s, pkt.u)
            last, u_hold = k, pkt.u
        ring.done(plan)

    # ---- output ------------------------------------------------------------------------------------------
    def step(self, k: int) -> float:
        """Fold what arrived and return y'_k (m): the newest estimate, or (nowcast) its prediction to k."""
        ring = self.ring
        gate = ring.gate
        if k + 1 > gate.k_next:  # gate.stepped(k), inline
            gate.k_next = k + 1
        if ring.pending:
            self._fold()
        m = self.m
        if not (self.nowcast and ring.newest >= 0):
            s, c = self.kf.s, self._c
            return c[6] * s[0] + c[7] * s[1]  # lin.output: y = C x
        cached = self._now
        if cached is not None and cached[0] == ring.epoch and ring.newest <= cached[1] <= k:
            _, kc, x = cached  # nothing new since: go on from the last nowcast
        else:
            kc, x = ring.newest, self.kf.s[:2]
        du = ring.u_last - self.u0
        for _ in range(k - kc):
            x = lin.advance(x[0], x[1], du, m)
        self._now = (ring.epoch, max(k, kc), x)
        return lin.output(x[0], x[1], m)


@register("kalman-nowcast")
class KalmanNowcastTwin(KalmanTwin):
    nowcast = True


__all__ = ["KalmanNowcastTwin", "KalmanTwin"]
