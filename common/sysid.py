"""System identification: a 2nd-order discrete LTI model from recorded (u, measured y) only.

Plain least-squares ARX is badly biased here: the 3.2 cm measurement noise swamps an input effect of
~1e-5 m per sample, and in closed loop the input is correlated with the noise. We fit an ARMAX model by the
prediction-error method (PEM), which is consistent in closed loop when the noise model is flexible enough::

    A(q) y_k = B(q) u_k + C(q) e_k,   A = 1 + a1 q^-1 + a2 q^-2,  B = b1 q^-1 + b2 q^-2,  C = 1 + c1 q^-1 + c2 q^-2

For the ball and beam (a double integrator, velocity random walk, white position noise) this structure is
exact: it is the innovations form of the steady-state Kalman filter. The fit starts from a Hannan-Rissanen
estimate (a long ARX gives the innovations, then one linear regression gives A, B, C) and refines by
minimising sum(eps_k^2), eps = (A y - B u) / C, with scipy's Levenberg-Marquardt.

The model's state-space form uses the "physical" basis x = [position (m), velocity (m/s)]:
x1 = C x, x2 = (C A - C) x / Ts, which for a zero-order-hold double integrator is exactly [r, r'].
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy import optimize, signal

MODEL_FORMAT = "twinsync-model/1"


@dataclass(frozen=True)
class IdentifiedModel:
    """A discrete 2nd-order ARMAX model, Ts seconds per sample; y in m, u in rad (about ``u0``)."""

    Ts: float
    a: tuple[float, float]  # A(q) = 1 + a1 q^-1 + a2 q^-2
    b: tuple[float, float]  # B(q) = b1 q^-1 + b2 q^-2 (one sample of input delay)
    c: tuple[float, float]  # C(q) = 1 + c1 q^-1 + c2 q^-2
    noise_var: float  # innovations variance, m^2
    u0: float = 0.0  # input operating point the model is incremental about, rad
    method: str = "armax-pem"
    n_samples: int = 0

    # ---- state space -------------------------------------------------------------------------------
    def canonical(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Observer-canonical (A, B, C) of B/A."""
        a1, a2 = self.a
        b1, b2 = self.b
        A = np.array([[-a1, 1.0], [-a2, 0.0]])
        B = np.array([[b1], [b2]])
        C = np.array([[1.0, 0.0]])
        return A, B, C

    def physical(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(A, B, C) in the basis [position m, velocity m/s]; C = [1, 0]."""
        A, B, C = self.canonical()
        T = np.vstack([C, (C @ A - C) / self.Ts])
        Ti = np.linalg.inv(T)
        return T @ A @ Ti, T @ B, C @ Ti

    def to_statespace(self):
        """The model as a discrete ``control.StateSpace`` (physical basis)."""
        import control

        A, B, C = self.physical()
        return control.ss(A, B, C, np.zeros((1, 1)), self.Ts)

    @property
    def acceleration_gain(self) -> float:
        """Velocity change per sample per rad, over Ts: the linearised r'' per rad of gear angle (m/s^2/rad)."""
        _, B, _ = self.physical()
        return float(B[1, 0] / self.Ts)

    @property
    def poles(self) -> np.ndarray:
        return np.roots([1.0, *self.a])

    # ---- files ---------------------------------------------------------------------------------------
    def to_json(self) -> str:
        d = asdict(self)
        d["format"] = MODEL_FORMAT
        d["acceleration_gain"] = self.acceleration_gain
        return json.dumps(d, indent=2)

    def save(self, path: str | Path) -> None:
        Path(path).write_text(self.to_json() + "\n")

    @classmethod
    def from_dict(cls, d: dict) -> IdentifiedModel:
        if d.get("format") != MODEL_FORMAT:
            raise ValueError(f"not a twinsync model (format {d.get('format')!r}, expected {MODEL_FORMAT!r})")
        try:
            m = cls(
                Ts=float(d["Ts"]),
                a=(float(d["a"][0]), float(d["a"][1])),
                b=(float(d["b"][0]), float(d["b"][1])),
                c=(float(d["c"][0]), float(d["c"][1])),
                noise_var=float(d["noise_var"]),
                u0=float(d.get("u0", 0.0)),
                method=str(d.get("method", "armax-pem")),
                n_samples=int(d.get("n_samples", 0)),
            )
        except (KeyError, IndexError, TypeError, ValueError) as exc:
            raise ValueError(f"bad model field: {exc!r}") from None
        vals = [m.Ts, *m.a, *m.b, *m.c, m.noise_var, m.u0]
        if not all(math.isfinite(v) for v in vals) or m.Ts <= 0:
            raise ValueError("model has non-finite coefficients or Ts <= 0")
        return m

    @classmethod
    def load(cls, path: str | Path) -> IdentifiedModel:
        """Read a model file; ValueError with a one-line reason on a missing or corrupt file."""
        p = Path(path)
        if not p.is_file():
            raise ValueError(f"model file {p} not found")
        try:
            d = json.loads(p.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ValueError(f"model file {p} is not valid JSON ({exc})") from None
        if not isinstance(d, dict):
            raise ValueError(f"model file {p} does not hold a JSON object")
        try:
            return cls.from_dict(d)
        except ValueError as exc:
            raise ValueError(f"model file {p}: {exc}") from None


# ---- estimation ------------------------------------------------------------------------------------
def _stabilise(poly: np.ndarray) -> np.ndarray:
    """Reflect roots outside the unit circle inside (keeps 1/C a stable filter)."""
    roots = np.roots(poly)
    out = np.where(np.abs(roots) >= 1.0, 0.999 / np.conj(roots), roots)
    return np.real(np.poly(out))


def _residuals(theta: np.ndarray, y: np.ndarray, u: np.ndarray, u_scale: float) -> np.ndarray:
    a1, a2, b1, b2, c1, c2 = theta
    ay = signal.lfilter([1.0, a1, a2], [1.0], y)
    bu = signal.lfilter([0.0, b1 / u_scale, b2 / u_scale], [1.0], u)
    return signal.lfilter([1.0], [1.0, c1, c2], ay - bu)


def _hannan_rissanen(y: np.ndarray, u: np.ndarray, order: int) -> np.ndarray:
    """Initial ARMAX(2,2,2) estimate: long-ARX innovations, then one linear regression."""
    n = len(y)
    rows = np.arange(order, n)
    phi = np.column_stack([-y[rows - i] for i in range(1, order + 1)] + [u[rows - i] for i in range(1, order + 1)])
    coef, *_ = np.linalg.lstsq(phi, y[rows], rcond=None)
    e = np.zeros(n)
    e[rows] = y[rows] - phi @ coef
    rows2 = np.arange(order + 2, n)
    phi2 = np.column_stack([-y[rows2 - 1], -y[rows2 - 2], u[rows2 - 1], u[rows2 - 2], e[rows2 - 1], e[rows2 - 2]])
    theta, *_ = np.linalg.lstsq(phi2, y[rows2] - e[rows2], rcond=None)
    theta[4:] = _stabilise(np.r_[1.0, theta[4:]])[1:]
    return theta


def fit_armax(u: np.ndarray, y: np.ndarray, Ts: float, hr_orders: tuple[int, ...] = (40, 80)) -> IdentifiedModel:
    """PEM fit of an ARMAX(2,2,2) model to input ``u`` (rad) and measured output ``y`` (m)."""
    u = np.asarray(u, dtype=float)
    y = np.asarray(y, dtype=float)
    if u.shape != y.shape or u.ndim != 1:
        raise ValueError("u and y must be 1-D arrays of the same length")
    need = 20 * max(hr_orders)
    if len(y) < need:
        raise ValueError(f"too few samples to identify ({len(y)}; need >= {need})")
    if not (np.all(np.isfinite(u)) and np.all(np.isfinite(y))):
        raise ValueError("u and y must be finite")
    # remove the operating point so the model is incremental around it
    y0 = y - y.mean()
    u_scale = 1.0 / max(np.std(u), 1e-12)
    us = (u - u.mean()) * u_scale

    def fun(th: np.ndarray) -> np.ndarray:
        c = _stabilise(np.r_[1.0, th[4:]])[1:]
        return _residuals(np.r_[th[:4], c], y0, us, 1.0)

    # PEM is non-convex: refine from several Hannan-Rissanen starts and keep the lowest cost
    fits = [
        optimize.least_squares(fun, _hannan_rissanen(y0, us, order), method="lm", x_scale="jac", max_nfev=400)
        for order in hr_orders
    ]
    th = min(fits, key=lambda s: s.cost).x
    c = _stabilise(np.r_[1.0, th[4:]])[1:]
    eps = _residuals(np.r_[th[:4], c], y0, us, 1.0)
    skip = min(len(eps) // 10, 500)
    return IdentifiedModel(
        Ts=Ts,
        a=(float(th[0]), float(th[1])),
        b=(float(th[2] * u_scale), float(th[3] * u_scale)),
        c=(float(c[0]), float(c[1])),
        noise_var=float(np.var(eps[skip:])),
        u0=float(u.mean()),
        n_samples=len(y),
    )
