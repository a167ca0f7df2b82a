"""The identified model as a steppable state (physical basis [position m, velocity m/s])."""

from __future__ import annotations

import numpy as np

from twinsync.model import IdentifiedModel


class ModelState:
    """x_{k+1} = A x_k + B (u_k - u0), y_k = C x_k, from an identified model; starts at rest at ``r0`` (m)."""

    def __init__(self, model: IdentifiedModel, r0: float = 0.0):
        A, B, C = model.physical()
        self.A, self.B, self.C = A, B[:, 0], C[0]
        self.u0 = model.u0
        self.x = np.array([r0, 0.0])

    @property
    def y(self) -> float:
        """The model's output C x, m."""
        return float(self.C @ self.x)

    def start(self, r: float) -> None:
        """Put the model at rest at position ``r`` (m): x = [r, 0] (C = [1, 0] in this basis, so y = r)."""
        self.x = np.array([r, 0.0])

    def advance(self, u: float) -> None:
        """One sample with input ``u`` (rad, absolute: the model's operating point u0 is subtracted)."""
        self.x = self.A @ self.x + self.B * (u - self.u0)
