"""Architecture I: the model driven by an exact copy of the plant's controller, fed with the received y.

The copy is the paper's design: the local controller's structure and gains (``ctx.controller``) at the plant's
sampling, saturation and gain sign (``ctx.controller_plant``), on the scenario's setpoint schedule
(``ctx.setpoints``), fed the newest received y (held on loss); its output drives the identified model.

Start: ``honest`` -- the twin does not know where the ball starts. Until the first packet arrives it outputs
0 m and runs neither the model nor the controller (a controller fed no measurement would only wind up); the
first received y starts the model at rest there (x = [y, 0]) and the controller from then on. ``oracle`` --
the model starts at the plant's true r0 at tick 0 and the controller is fed r0 until the first packet.
"""

from __future__ import annotations

from collections import Counter

from twinsync.link.impairment import Packet
from twinsync.plant.controller import make_controller
from twinsync.twins import TwinContext, register
from twinsync.twins.gate import HeldSample, PacketGate
from twinsync.twins.linear2 import ModelState


@register("controller-copy")
class ControllerCopyTwin:
    """Architecture I (module docstring). ``rejected`` counts refused packets by reason."""

    def __init__(self, ctx: TwinContext):
        self.setpoints = ctx.setpoints
        self.Ts = ctx.model.Ts
        self.gate = PacketGate(ctx.settings.window, ctx.limits)
        self.rejected: Counter[str] = self.gate.rejected
        self.held = HeldSample(self.gate)
        self.pid = make_controller(ctx.controller, ctx.controller_plant)
        r0 = ctx.r0 if ctx.oracle else None
        self.model = ModelState(ctx.model, 0.0 if r0 is None else r0)
        self.before = ctx.prior_r  # the output before the first packet, m
        self.y_fb: float | None = r0  # newest received measurement (held on loss), m; None: none yet
        self.started = r0 is not None

    @property
    def newest(self) -> int:
        """Index of the newest received sample (-1: none yet)."""
        return self.held.k

    def receive(self, pkt: Packet) -> None:
        if self.held.receive(pkt):
            self.y_fb = pkt.y
            if not self.started:
                self.model.start(pkt.y)
                self.started = True

    def step(self, k: int) -> float:
        self.gate.stepped(k)
        if not self.started:
            return self.before
        y = self.model.y
        u = self.pid.step(self.setpoints.setpoint(k * self.Ts), self.y_fb)
        self.model.advance(u)
        return y


__all__ = ["ControllerCopyTwin"]
