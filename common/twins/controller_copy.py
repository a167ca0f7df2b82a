"""Architecture I: the model driven by an exact copy of the plant's controller, fed with the received y."""

from __future__ import annotations

from twinsync.controller import make_controller
from twinsync.impairment import Packet
from twinsync.twins import TwinContext, register
from twinsync.twins.model_state import ModelState


@register("controller-copy")
class ControllerCopyTwin:
    def __init__(self, ctx: TwinContext):
        self.ctx = ctx
        self.model = ModelState(ctx.model, ctx.scenario.r0)
        self.pid = make_controller(ctx.controller, ctx.controller_plant)
        self.y_fb = ctx.scenario.r0  # newest received measurement (held on loss), m
        self.newest = -1

    def receive(self, pkt: Packet) -> None:
        if pkt.k > self.newest:
            self.newest, self.y_fb = pkt.k, pkt.y

    def step(self, k: int) -> float:
        y = self.model.y
        u = self.pid.step(self.ctx.scenario.setpoint(k * self.ctx.model.Ts), self.y_fb)
        self.model.advance(u)
        return y
