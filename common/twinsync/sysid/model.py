"""The identified model as data: a 2nd-order discrete ARMAX model, its JSON file and its state-space forms.

    A(q) y_k = B(q) u_k + C(q) e_k,   A = 1 + a1 q^-1 + a2 q^-2,  B = b1 q^-1 + b2 q^-2,  C = 1 + c1 q^-1 + c2 q^-2

The state-space form uses the "physical" basis x = [position (m), velocity (m/s)]: x1 = C x,
x2 = (C A - C) x / Ts, which for a zero-order-hold double integrator is exactly [r, r']. Numpy only (no
scipy): reading a model or a log that holds one stays light; :mod:`twinsync.sysid.armax` finds models.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from twinsync.errors import require_extra

MODEL_FORMAT = "twinsync-model/1"
MAX_COEFFICIENT = 1e3  # |a|, |b|, |c|, |u0| and the noise variance of a real fit are far below this (a ~ (-2, 1))
MAX_MODEL_BYTES = 1024 * 1024  # a model file is under 2 kB: a larger one is not read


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
        """The model as a discrete ``control.StateSpace`` (physical basis): needs the [control] extra."""
        require_extra("control", "control", "IdentifiedModel.to_statespace")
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
        absurd = [f"{name}={v:g}" for name, v in (("a", max(map(abs, m.a))), ("b", max(map(abs, m.b))),
                                                    ("c", max(map(abs, m.c))), ("u0", abs(m.u0)))
                  if v > MAX_COEFFICIENT]
        if absurd or not 0 <= m.noise_var <= MAX_COEFFICIENT or m.Ts >= 3600:
            raise ValueError(f"model coefficients no ball-and-beam identification gives ({', '.join(absurd) or ''}"
                             f"{'' if 0 <= m.noise_var <= MAX_COEFFICIENT else f' noise_var={m.noise_var:g}'}"
                             f"{' Ts >= 3600 s' if m.Ts >= 3600 else ''}; each at most {MAX_COEFFICIENT:g})")
        return m

    @classmethod
    def load(cls, path: str | Path) -> IdentifiedModel:
        """Read a model file; ValueError with a one-line reason on a missing or corrupt file."""
        p = Path(path)
        if not p.is_file():
            raise ValueError(f"model file {p} not found")
        try:
            if p.stat().st_size > MAX_MODEL_BYTES:
                raise ValueError(f"model file {p} is {p.stat().st_size} bytes: at most {MAX_MODEL_BYTES} are read")
            d = json.loads(p.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ValueError(f"model file {p} is not valid JSON ({exc})") from None
        except RecursionError:
            raise ValueError(f"model file {p} nests arrays or objects too deeply") from None
        if not isinstance(d, dict):
            raise ValueError(f"model file {p} does not hold a JSON object")
        try:
            return cls.from_dict(d)
        except ValueError as exc:
            raise ValueError(f"model file {p}: {exc}") from None


__all__ = ["IdentifiedModel", "MAX_COEFFICIENT", "MODEL_FORMAT"]
