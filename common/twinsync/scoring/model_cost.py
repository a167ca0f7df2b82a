"""What an identified model's parameter uncertainty costs the twin: its expected sync error against the fit's own.

A fit determines its six parameters theta = (a1, a2, b1, b2, c1, c2) up to the covariance of the prediction-error
method, Sigma = sigma^2 (J'J)^-1 at the fit or its least-informative noise model
(:func:`twinsync.sysid.armax.parameter_covariance`). A cloud knows the fit and its data, never the plant: what it
believes is the fit, and what it cannot rule out is any theta ~ N(theta^, Sigma).
The cost is the bound (b2) of a twin built on such a theta, taken on the loop the fit believes in::

    truth   the fit's own model (physical basis) with the (q, r) of its noise model (noise_from_model), closed by
            the local controller (linearised, the sign of the fit's gain)
    twin    a Kalman predictor designed on theta_j = theta^ + L z_j (L L' = Sigma, z_j ~ N(0, I)) and the (q, r)
            of theta_j's own noise model, as the honest twins build theirs
    cost    mean_j (E|e|_j / E|e|_0) - 1, E|e|_0 the twin built on the fit itself (the fit's own figure, the
            smallest: the Kalman predictor of the truth); E|e|_j over the identification's setpoints (a model's
            poles off z = 1 bias the twin in proportion to the setpoint)

at the run's uplink delay, without loss (loss raises both figures alike). Both models are taken about u = 0 (the
fit's u0 is the data's mean input, not one of the six parameters). A draw whose twin has no stationary error on
the fit's loop costs infinity. The draws ``z_j`` come from a generator the caller seeds (the run seed's stream
``identify-cost``), so the cost is reproducible.

The standard error shrinks as 1/sqrt(N) with the experiment's length, so an experiment of length T' would give
Sigma T / T': :attr:`ModelCost.duration_needed_s` is a T' whose cost lies within 1 % below the limit (searched in
log T, the same draws scaled by sqrt(T / T')).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace

import numpy as np

from twinsync.config import ControllerConfig
from twinsync.scoring.bound import gaussian_mean_abs, linear_controller_for, mismatched
from twinsync.sysid.model import IdentifiedModel

DEFAULT_DRAWS = 32  # models drawn from the fit's distribution (the mean's Monte Carlo error: ~20 % of the cost)
DEFAULT_LIMIT = 0.10  # the cost allowed, as a fraction of the fit's own figure
_LONGEST = 1000.0  # the needed duration is searched up to this many times the experiment's length
_SECANT_STEPS = 12  # at most this many costs computed in the search (2-4 in practice)


@dataclass(frozen=True)
class ModelCost:
    """The expected cost of a fit's parameter uncertainty to its twin (module doc)."""

    fraction: float  # mean over the draws of the twin's E|e| over the fit's own, minus 1 (inf: a draw unstable)
    fraction_se: float  # its Monte Carlo standard error over the draws
    worst_fraction: float  # the largest of the draws
    limit: float  # the fraction allowed
    draws: int
    unstable: int  # draws whose twin has no stationary error on the fit's loop
    delay_samples: int  # the uplink delay the twin predicts across, samples
    mean_abs: float  # m, the fit's own figure: E|e| of the twin built on the fit, on the fit's loop
    gain_rel_se: float  # the fit's acceleration-gain standard error over |gain| (from the same covariance)
    duration_s: float | None  # s, the experiment the fit came from (None: unknown)
    duration_needed_s: float | None  # s, the shortest experiment whose cost would be within the limit (None: the
    # fit is within it, its length is unknown, or no experiment up to 1000x as long would do)

    @property
    def ok(self) -> bool:
        return self.fraction <= self.limit

    def summary(self) -> str:
        """One line: the cost against its limit (and, beyond it, the experiment that would do)."""
        cost = "an unstable twin" if math.isinf(self.fraction) else f"{self.fraction:.1%} (+-{self.fraction_se:.1%})"
        out = (f"the fit's uncertainty (gain standard error {self.gain_rel_se:.0%}) would cost the twin {cost} of its "
               f"sync error over {self.draws} models drawn from the fit (allowed <= {self.limit:.0%})")
        if not self.ok:
            if self.duration_needed_s is not None:
                out += f"; an experiment of >= {math.ceil(self.duration_needed_s):d} s would do"
            elif self.duration_s is not None:
                out += f"; no experiment up to {_LONGEST * self.duration_s:g} s would do"
        return out

    def as_dict(self) -> dict:
        """JSON-ready (infinity as None)."""
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in asdict(self).items()}


def _theta(model: IdentifiedModel) -> np.ndarray:
    return np.r_[model.a, model.b, model.c]


def _with_theta(model: IdentifiedModel, th: np.ndarray) -> IdentifiedModel:
    return replace(model, a=(float(th[0]), float(th[1])), b=(float(th[2]), float(th[3])),
                   c=(float(th[4]), float(th[5])), u0=0.0)


class _Costs:
    """The twin's figure of drawn models on the fit's loop (the truth, the controller, the base figure fixed)."""

    def __init__(self, model: IdentifiedModel, controller: ControllerConfig, D: int, setpoints: np.ndarray):
        from twinsync.twins.noise_model import noise_from_model  # scipy.optimize: only when a cost is computed

        self.noise_of = noise_from_model
        self.fit = replace(model, u0=0.0)
        self.truth = self.fit.physical()
        self.lc = linear_controller_for(controller, model.Ts, math.copysign(1.0, model.acceleration_gain))
        nf = noise_from_model(self.fit)
        self.q, self.r = nf.q, nf.r
        self.D = D
        self.sp = setpoints
        self.base = self.figure(self.fit)

    def figure(self, m: IdentifiedModel) -> float:
        """E|e| (m) of the twin built on ``m`` on the fit's loop, averaged over the setpoints (inf: unstable)."""
        try:
            nf = self.noise_of(m)
            mm = mismatched(self.truth, m, self.lc, self.q, self.r, nf.q, nf.r, self.D)
        except (ValueError, np.linalg.LinAlgError):
            return math.inf
        if mm is None:
            return math.inf
        s, mu0, mu1, _ = mm
        return float(np.mean(gaussian_mean_abs(mu0 + mu1 * self.sp, s)))

    def fractions(self, steps: np.ndarray) -> np.ndarray:
        """The cost of each draw: the fit's parameters moved by the rows of ``steps`` (inf for every draw if the twin
        built on the fit itself has no stationary error)."""
        if not math.isfinite(self.base):
            return np.full(len(steps), math.inf)
        th = _theta(self.fit)
        return np.array([self.figure(_with_theta(self.fit, th + d)) / self.base - 1.0 for d in steps])


def model_cost(model: IdentifiedModel, cov: np.ndarray, controller: ControllerConfig, delay_samples: int,
               rng: np.random.Generator, *, setpoints: float | Sequence[float] = 0.0, limit: float = DEFAULT_LIMIT,
               draws: int = DEFAULT_DRAWS, duration_s: float | None = None) -> ModelCost:
    """The cost (module doc) of ``model``'s uncertainty ``cov`` (6 x 6, of a1, a2, b1, b2, c1, c2; b in m/rad) to a
    twin predicting across ``delay_samples`` behind the local ``controller``, at the ``setpoints`` (m); ``rng``
    draws the models; ``duration_s`` (the experiment's length, s) lets it say how long one would do."""
    cov = np.asarray(cov, float)
    w, V = np.linalg.eigh(0.5 * (cov + cov.T))
    L = V * np.sqrt(np.clip(w, 0.0, None))  # L L' = cov (a negative eigenvalue of rounding counts as 0)
    z = rng.standard_normal((draws, 6))
    steps = z @ L.T
    costs = _Costs(model, controller, int(delay_samples), np.atleast_1d(np.asarray(setpoints, float)))
    f = costs.fractions(steps)
    unstable = int(np.sum(~np.isfinite(f)))
    mean = float(np.mean(f)) if not unstable else math.inf
    se = float(np.std(f, ddof=1) / math.sqrt(draws)) if not unstable and draws > 1 else math.inf
    g, gain = model.acceleration_gain, _gain_gradient(model)
    gain_se = math.sqrt(max(float(gain @ cov @ gain), 0.0))
    needed = None
    if mean > limit and duration_s is not None:
        needed = _duration_needed(costs, steps, duration_s, mean, limit)
    return ModelCost(fraction=mean, fraction_se=se, worst_fraction=float(np.max(f)), limit=float(limit), draws=draws,
                     unstable=unstable, delay_samples=int(delay_samples), mean_abs=costs.base,
                     gain_rel_se=gain_se / abs(g) if g else math.inf, duration_s=duration_s,
                     duration_needed_s=needed)


def _gain_gradient(model: IdentifiedModel) -> np.ndarray:
    """d(acceleration gain)/d(a1, a2, b1, b2, c1, c2): the gain is (b2 - (1 + a1) b1) / Ts^2."""
    (a1, _), (b1, _) = model.a, model.b
    return np.array([-b1, 0.0, -(1.0 + a1), 1.0, 0.0, 0.0]) / model.Ts**2


def _duration_needed(costs: _Costs, steps: np.ndarray, T: float, cost: float, limit: float) -> float | None:
    """The shortest experiment T' (s) whose draws (``steps`` scaled by sqrt(T / T')) cost <= ``limit`` on average
    (``cost`` at T), within 1 % of the limit: the secant in (log T', log cost) (the cost falls about as 1/T', second
    order in the parameters' error), kept within the bracket of the lengths tried; None if 1000 T does not do."""

    def log_cost(log_t: float) -> float:
        c = float(np.mean(costs.fractions(steps * math.sqrt(T / math.exp(log_t)))))
        return math.log(c) if c > 0 else -math.inf

    target = math.log(limit)
    lo, hi = math.log(T), math.log(_LONGEST * T)  # cost(lo) > limit >= cost(hi)
    c_lo, c_hi = math.log(cost) if math.isfinite(cost) else math.inf, log_cost(hi)
    if c_hi > target:
        return None
    for _ in range(_SECANT_STEPS):
        if c_hi >= target + math.log(0.99):  # within 1 % below the limit
            break
        if math.isfinite(c_lo) and math.isfinite(c_hi):
            x = lo + (target - c_lo) * (hi - lo) / (c_hi - c_lo)
            x = min(max(x, lo + 0.05 * (hi - lo)), hi - 0.05 * (hi - lo))  # a step inside the bracket
        else:
            x = 0.5 * (lo + hi)
        c = log_cost(x)
        lo, hi, c_lo, c_hi = (lo, x, c_lo, c) if c <= target else (x, hi, c, c_hi)
    return math.exp(hi)


__all__ = ["DEFAULT_DRAWS", "DEFAULT_LIMIT", "ModelCost", "model_cost"]
