"""The identified model as a steppable state (physical basis [position m, velocity m/s])."""

from __future__ import annotations

import numpy as np

from twinsync.sysid.model import IdentifiedModel
from twinsync.twins import linear2 as lin


class ModelState:
    """x_{k+1} = A x_k + B (u_k - u0), y_k = C x_k, from an identified model; starts at rest at ``r0`` (m).
    The state is two floats, ``x0`` and ``x1``; the arithmetic is :mod:`twinsync.twins.linear2` (written out)."""

    def __init__(self, model: IdentifiedModel, r0: float = 0.0):
        self.m = lin.Coeffs.of(model)
        self.u0 = model.u0
        self.x0, self.x1 = float(r0), 0.0

    @property
    def x(self) -> np.ndarray:
        """The state [position m, velocity m/s]."""
        return np.array([self.x0, self.x1])

    @property
    def y(self) -> float:
        """The model's output C x, m."""
        return lin.output(self.x0, self.x1, self.m)

    def start(self, r: float) -> None:
        """Put the model at rest at position ``r`` (m): x = [r, 0] (C = [1, 0] in this basis, so y = r)."""
        self.x0, self.x1 = float(r), 0.0

    def advance(self, u: float) -> None:
        """One sample with input ``u`` (rad, absolute: the model's operating point u0 is subtracted)."""
        self.x0, self.x1 = lin.advance(self.x0, self.x1, u - self.u0, self.m)


__all__ = ["ModelState"]
