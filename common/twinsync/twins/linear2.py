"""The two-state linear algebra of the model twins, written out elementwise.

Every function here takes Python floats (one twin) or numpy arrays of shape (B,) (a batch of independent twins,
:mod:`twinsync.batch`) and uses only ``+ - * /`` in a fixed order, so both give bit-identical IEEE results: no
BLAS, no fused multiply-add, no reordering of sums (``a @ x`` on a 2 x 2 matrix goes through BLAS, whose kernels
may fuse and so round differently from the same sum written out).

The model, in the physical basis x = [position m, velocity m/s]
(:meth:`~twinsync.sysid.model.IdentifiedModel.physical`)::

    x_{k+1} = A x_k + B du_k,     y_k = C x_k          du = u - u0, rad

The Kalman filter (Q = diag(0, q), R = r; the update in Joseph form, as filterpy's ``KalmanFilter``)::

    predict:  x = A x + B du,            P = A P A' + Q
    update:   s = C P C' + r,  K = P C' / s,  x = x + K (z - C x),  P = (I - K C) P (I - K C)' + K r K'
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from twinsync.sysid.model import IdentifiedModel

#: A state component or covariance entry: a float, or an array of shape (B,) in a batch.
Num = Any


@dataclass(frozen=True)
class Coeffs:
    """A, B, C of the model in the physical basis (floats, or arrays of shape (B,) for a batch) and u0 (rad)."""

    a00: Num
    a01: Num
    a10: Num
    a11: Num
    b0: Num
    b1: Num
    c0: Num
    c1: Num
    u0: Num

    @classmethod
    def of(cls, model: IdentifiedModel) -> Coeffs:
        A, B, C = model.physical()
        return cls(float(A[0, 0]), float(A[0, 1]), float(A[1, 0]), float(A[1, 1]), float(B[0, 0]), float(B[1, 0]),
                   float(C[0, 0]), float(C[0, 1]), float(model.u0))

    def floats(self) -> tuple[float, ...]:
        """(a00, a01, a10, a11, b0, b1, c0, c1): the coefficients of one twin, for :func:`predict_update`."""
        return (self.a00, self.a01, self.a10, self.a11, self.b0, self.b1, self.c0, self.c1)

    @classmethod
    def stack(cls, coeffs: list[Coeffs]) -> Coeffs:
        """The coefficients of B models as arrays of shape (B,)."""
        names = cls.__dataclass_fields__
        return cls(**{n: np.array([getattr(c, n) for c in coeffs], dtype=float) for n in names})


def output(x0: Num, x1: Num, m: Coeffs) -> Num:
    """y = C x, m."""
    return m.c0 * x0 + m.c1 * x1


def advance(x0: Num, x1: Num, du: Num, m: Coeffs) -> tuple[Num, Num]:
    """x_{k+1} = A x_k + B du (du = u - u0, rad)."""
    return m.a00 * x0 + m.a01 * x1 + m.b0 * du, m.a10 * x0 + m.a11 * x1 + m.b1 * du


#: A filter's state: (x0, x1, p00, p01, p10, p11).
State = tuple[Num, Num, Num, Num, Num, Num]


def predict(s: State, du: Num, m: Coeffs, q: Num) -> State:
    """One Kalman prediction with input du (rad): x = A x + B du, P = A P A' + diag(0, q)."""
    x0, x1, p00, p01, p10, p11 = s
    n0, n1 = advance(x0, x1, du, m)
    f00 = m.a00 * p00 + m.a01 * p10  # A P
    f01 = m.a00 * p01 + m.a01 * p11
    f10 = m.a10 * p00 + m.a11 * p10
    f11 = m.a10 * p01 + m.a11 * p11
    return (n0, n1, f00 * m.a00 + f01 * m.a01, f00 * m.a10 + f01 * m.a11,
            f10 * m.a00 + f11 * m.a01, f10 * m.a10 + f11 * m.a11 + q)


def update(s: State, z: Num, m: Coeffs, r: Num) -> State:
    """One Kalman update with the measurement z (m), Joseph form."""
    return _update(s, z, m.c0, m.c1, r)


def _update(s: State, z: Num, c0: Num, c1: Num, r: Num) -> State:
    """:func:`update` with C = [c0, c1]."""
    x0, x1, p00, p01, p10, p11 = s
    inn = z - (c0 * x0 + c1 * x1)
    h0 = p00 * c0 + p01 * c1  # P C'
    h1 = p10 * c0 + p11 * c1
    sv = (c0 * h0 + c1 * h1) + r  # C P C' + r
    k0 = h0 / sv
    k1 = h1 / sv
    g00 = 1.0 - k0 * c0  # I - K C
    g01 = -(k0 * c1)
    g10 = -(k1 * c0)
    g11 = 1.0 - k1 * c1
    n00 = g00 * p00 + g01 * p10
    n01 = g00 * p01 + g01 * p11
    n10 = g10 * p00 + g11 * p10
    n11 = g10 * p01 + g11 * p11
    kr0 = k0 * r
    kr1 = k1 * r
    return (x0 + k0 * inn, x1 + k1 * inn, n00 * g00 + n01 * g01 + kr0 * k0, n00 * g10 + n01 * g11 + kr0 * k1,
            n10 * g00 + n11 * g01 + kr1 * k0, n10 * g10 + n11 * g11 + kr1 * k1)


def predict_update(s: State, steps: int, du: float, z: float, c: tuple[float, ...], q: float, r: float) -> State:
    """One twin on floats: ``steps`` (>= 1) :func:`predict` with the input du (rad), then :func:`update` with z (m),
    with the coefficients ``c`` = :meth:`Coeffs.floats` (:func:`predict_steps`, then the update)."""
    return _update(predict_steps(s, steps, du, c, q), z, c[6], c[7], r)


def predict_steps(s: State, steps: int, du: float, c: tuple[float, ...], q: float) -> State:
    """``steps`` :func:`predict` on floats with the input du (rad) and the coefficients ``c`` =
    :meth:`Coeffs.floats`: written out (the same operations in the same order as :func:`predict`: the same numbers),
    without its calls and attribute lookups."""
    a00, a01, a10, a11, b0, b1, _, _ = c
    x0, x1, p00, p01, p10, p11 = s
    for _ in range(steps):
        x0, x1 = a00 * x0 + a01 * x1 + b0 * du, a10 * x0 + a11 * x1 + b1 * du
        f00 = a00 * p00 + a01 * p10
        f01 = a00 * p01 + a01 * p11
        f10 = a10 * p00 + a11 * p10
        f11 = a10 * p01 + a11 * p11
        p00, p01, p10, p11 = (f00 * a00 + f01 * a01, f00 * a10 + f01 * a11,
                              f10 * a00 + f11 * a01, f10 * a10 + f11 * a11 + q)
    return (x0, x1, p00, p01, p10, p11)


class Kalman2:
    """One two-state Kalman filter on floats with a filterpy-like view (``x`` (2, 1), ``P``, ``Q``, ``R``,
    ``predict(u=)``, ``update(z)``); the arithmetic is :func:`predict` / :func:`update`."""

    def __init__(self, m: Coeffs, q: float, r: float, x: np.ndarray, P: np.ndarray) -> None:
        self.m, self.q, self.r = m, float(q), float(r)
        self.s: State = (0.0,) * 6
        self.x, self.P = x, P

    @property
    def x(self) -> np.ndarray:
        return np.array([[self.s[0]], [self.s[1]]])

    @x.setter
    def x(self, x: np.ndarray) -> None:
        x = np.asarray(x, dtype=float).reshape(2)
        self.s = (float(x[0]), float(x[1]), *self.s[2:])

    @property
    def P(self) -> np.ndarray:
        return np.array([[self.s[2], self.s[3]], [self.s[4], self.s[5]]])

    @P.setter
    def P(self, P: np.ndarray) -> None:
        P = np.asarray(P, dtype=float)
        self.s = (*self.s[:2], float(P[0, 0]), float(P[0, 1]), float(P[1, 0]), float(P[1, 1]))

    @property
    def Q(self) -> np.ndarray:
        return np.diag([0.0, self.q])

    @property
    def R(self) -> np.ndarray:
        return np.array([[self.r]])

    def predict(self, u: Any = 0.0) -> None:
        """Predict with the input ``u`` (rad, relative to u0; a float or filterpy's [[u]])."""
        self.s = predict(self.s, float(np.asarray(u).reshape(-1)[0]), self.m, self.q)

    def update(self, z: Any) -> None:
        """Update with the measurement ``z`` (m; a float or filterpy's [[z]])."""
        self.s = update(self.s, float(np.asarray(z).reshape(-1)[0]), self.m, self.r)


class ModelState:
    """x_{k+1} = A x_k + B (u_k - u0), y_k = C x_k, from an identified model; starts at rest at ``r0`` (m).
    The state is two floats, ``x0`` and ``x1``; the arithmetic is this module's (written out)."""

    def __init__(self, model: IdentifiedModel, r0: float = 0.0):
        self.m = Coeffs.of(model)
        self.u0 = model.u0
        self.x0, self.x1 = float(r0), 0.0

    @property
    def x(self) -> np.ndarray:
        """The state [position m, velocity m/s]."""
        return np.array([self.x0, self.x1])

    @property
    def y(self) -> float:
        """The model's output C x, m."""
        return output(self.x0, self.x1, self.m)

    def start(self, r: float) -> None:
        """Put the model at rest at position ``r`` (m): x = [r, 0] (C = [1, 0] in this basis, so y = r)."""
        self.x0, self.x1 = float(r), 0.0

    def advance(self, u: float) -> None:
        """One sample with input ``u`` (rad, absolute: the model's operating point u0 is subtracted)."""
        self.x0, self.x1 = advance(self.x0, self.x1, u - self.u0, self.m)



__all__ = ["Coeffs", "Kalman2", "ModelState", "Num", "State", "advance", "output", "predict", "predict_steps",
           "predict_update", "update"]
