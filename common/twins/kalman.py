"""Architecture II: a Kalman observer (filterpy) on the identified model, fed with the received u and y.

Q and R come from the paper's covariances: process noise 5e-6 (m/s)^2 per sample on the velocity state
(G = [0, 1]^T in the model's physical basis), measurement noise 1e-3 m^2. Packets are filtered in sample
order; a gap (lost packet) is bridged predict-only with the last received input held. ``kalman`` outputs
the estimate of the newest received sample (the paper's observer, which lags by the network delay);
``kalman-nowcast`` predicts that estimate forward to the twin's "now" k with the input held.
"""

from __future__ import annotations

import numpy as np
from filterpy.kalman import KalmanFilter

from twinsync.impairment import Packet
from twinsync.twins import TwinContext, register


@register("kalman")
class KalmanTwin:
    nowcast = False

    def __init__(self, ctx: TwinContext):
        A, B, C = ctx.model.physical()
        kf = KalmanFilter(dim_x=2, dim_z=1, dim_u=1)
        kf.F, kf.B, kf.H = A, B, C
        kf.Q = np.diag([0.0, ctx.noise.process_var])
        kf.R = np.array([[ctx.noise.measurement_var]])
        kf.x = np.array([[ctx.scenario.r0], [0.0]])
        kf.P = np.diag([ctx.noise.measurement_var, 1e-4])
        self.kf = kf
        self.u0 = ctx.model.u0
        self.pending: dict[int, Packet] = {}
        self.newest = -1  # index of the newest sample folded into the estimate
        self.u_last = 0.0  # input applied after the newest folded sample, rad
        self.A, self.B, self.C = A, B[:, 0], C[0]

    def receive(self, pkt: Packet) -> None:
        if pkt.k > self.newest:
            self.pending[pkt.k] = pkt

    def _fold(self) -> None:
        kf = self.kf
        for k in sorted(self.pending):
            pkt = self.pending.pop(k)
            for _ in range(k - self.newest - 1):  # lost samples: predict only
                kf.predict(u=np.array([[self.u_last - self.u0]]))
            if self.newest >= 0:
                kf.predict(u=np.array([[self.u_last - self.u0]]))
            kf.update(np.array([[pkt.y]]))
            self.newest, self.u_last = k, pkt.u

    def step(self, k: int) -> float:
        self._fold()
        x = self.kf.x[:, 0]
        if self.nowcast and self.newest >= 0:
            for _ in range(k - self.newest):
                x = self.A @ x + self.B * (self.u_last - self.u0)
        return float(self.C @ x)


@register("kalman-nowcast")
class KalmanNowcastTwin(KalmanTwin):
    nowcast = True
