"""Architecture II with the plant's input predicted: ``kalman-input-nowcast``, the Kalman observer whose predictions
across lost samples and across the network delay drive the model with a copy of the local controller run on the
twin's own estimate, instead of holding the last received input.

The cloud knows the local controller's structure and gains (architecture I copies them: ``ctx.controller`` at the
plant's sampling, saturation and gain sign, on the scenario's setpoint schedule). The plant's command after sample
j is u_j = ctrl(r_set(j Ts), y_j) on its measurement; where y_j has not arrived (lost, or not yet: the delay), its
conditional mean given what arrived is the filter's prediction C x_j|j-1 (the sensor noise is zero-mean), so the
copy is stepped on that. At every received sample the copy is stepped on the received y -- exactly what the
plant's controller saw -- and the received u re-anchors it: ``offset`` = u_j - copy's u_j (0 while the copy is in
step; after a gap, what the copy's state has drifted by), added to the copy's commands until the next received
sample, clipped to the saturation. Everything else is :class:`~twinsync.twins.kalman.KalmanTwin`'s (the honest or
oracle filter and start, the packet ring, rewinds of late packets: the copy's state and offset are part of the
state kept per folded sample, so a re-filter replays them too). The output is the estimate predicted to the twin's
"now" k, as ``kalman-nowcast``'s, with these inputs.

Measured in docs/science.md ("A twin that predicts the input"): it matters where gaps are long (outages,
bursts), since a held input is wrong by the controller's whole response over the gap.
"""

from __future__ import annotations

import copy

from twinsync.plant.controller import Controller, make_controller
from twinsync.twins import TwinContext, register
from twinsync.twins import linear2 as lin
from twinsync.twins.kalman import KalmanTwin
from twinsync.twins.noise_model import NoiseFit


@register("kalman-input-nowcast")
class KalmanInputNowcastTwin(KalmanTwin):
    """II with the input predicted by a controller copy (module docstring). The ring's state per folded sample is
    ``(filter state, controller copy after that sample, offset rad)``."""

    nowcast = True

    def __init__(self, ctx: TwinContext, noise_fit: NoiseFit | None = None):
        super().__init__(ctx, noise_fit)
        self.setpoints = ctx.setpoints
        self.Ts = ctx.model.Ts
        self.u_max = ctx.controller_plant.theta_max  # rad: the plant's saturation, which the copy's commands keep
        self._fresh: Controller = make_controller(ctx.controller, ctx.controller_plant)
        self._ctrl: Controller = copy.copy(self._fresh)  # the copy after the newest folded sample
        self._offset = 0.0  # rad: received u - copy's u at the newest folded sample
        self._cast: tuple[int, int, tuple[float, float], Controller, float] | None = None  # (epoch, k, x, copy, u)

    def _command(self, ctrl: Controller, j: int, y: float, offset: float) -> float:
        """The copy's command after sample j (rad), stepped on y (m), re-anchored by ``offset`` and saturated."""
        u = ctrl.step(self.setpoints.setpoint(j * self.Ts), y) + offset
        return min(max(u, -self.u_max), self.u_max)

    def _fold(self) -> None:
        """Fold every buffered sample from the oldest unfolded one on (rewinding if needed): across each gap
        predict with the copy's commands, then update; step the copy on each received y."""
        ring, kf, m, q, r, u0 = self.ring, self.kf, self.m, self.q, self.r, self.u0
        plan = ring.plan()
        if plan is None:
            return
        if plan.resume is not None:  # a late packet: back to the state kept with the sample before it
            s, kept, offset = plan.resume
            ctrl = copy.copy(kept)
        else:
            s, ctrl, offset = kf.s, self._ctrl, self._offset
        packets, last, u = ring.packets, plan.last, plan.u_hold
        for k in plan.todo:
            pkt = packets[k]
            if last is None:
                self._start(pkt)
                s, ctrl = kf.s, copy.copy(self._fresh)
            else:
                for j in range(last + 1, k):  # lost samples: predict, then the copy's command on the prediction
                    s = lin.predict(s, u - u0, m, q)
                    u = self._command(ctrl, j, lin.output(s[0], s[1], m), offset)
                s = lin.update(lin.predict(s, u - u0, m, q), pkt.y, m, r)
            offset = pkt.u - ctrl.step(self.setpoints.setpoint(k * self.Ts), pkt.y)
            ring.keep(k, (s, copy.copy(ctrl), offset), pkt.u)
            last, u = k, pkt.u
        kf.s, self._ctrl, self._offset = s, ctrl, offset
        ring.done(plan)

    def step(self, k: int) -> float:
        """Fold what arrived and return y'_k (m): the newest estimate predicted to k with the copy's commands."""
        ring = self.ring
        ring.gate.stepped(k)
        if ring.pending:
            self._fold()
        m = self.m
        if ring.newest < 0:
            return lin.output(self.kf.s[0], self.kf.s[1], m)
        cached = self._cast
        if cached is not None and cached[0] == ring.epoch and cached[1] <= k:
            _, j, x, ctrl, u = cached  # nothing new since: go on from the last prediction
        else:
            j, x, ctrl, u = ring.newest, self.kf.s[:2], copy.copy(self._ctrl), ring.u_last
        while j < k:  # u is the command after sample j
            x = lin.advance(x[0], x[1], u - self.u0, m)
            j += 1
            u = self._command(ctrl, j, lin.output(x[0], x[1], m), self._offset)
        self._cast = (ring.epoch, j, x, ctrl, u)
        return lin.output(x[0], x[1], m)


__all__ = ["KalmanInputNowcastTwin"]
