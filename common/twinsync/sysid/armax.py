"""System identification: a 2nd-order discrete LTI model from recorded (u, measured y) only.

Plain least-squares ARX is badly biased here: the 3.2 cm measurement noise swamps an input effect of
~1e-5 m per sample, and in closed loop the input is correlated with the noise. We fit an ARMAX model by the
prediction-error method (PEM), which is consistent in closed loop when the noise model is flexible enough::

    A(q) y_k = B(q) u_k + C(q) e_k,   A = 1 + a1 q^-1 + a2 q^-2,  B = b1 q^-1 + b2 q^-2,  C = 1 + c1 q^-1 + c2 q^-2

For the ball and beam (a double integrator, velocity random walk, white position noise) this structure is
exact: it is the innovations form of the steady-state Kalman filter. PEM minimises sum(eps_k^2),
eps = (A y - B u) / C, with scipy's Levenberg-Marquardt; the cost is not convex, so the fit refines several
starts and keeps the lowest cost: two Hannan-Rissanen estimates (a long ARX gives the innovations, then one
linear regression gives A, B, C) and a double-integrator start (A = (1 - q^-1)^2 held fixed while B and C are
fitted by PEM, then all six freed).

Identification cannot fail silently: :func:`identify_model` (and :func:`fit_armax`, which existing callers
use) checks the data before the fit and the model after it (:func:`check_model`: poles near z = 1, the gain
against the data's own double-integrator fit, its standard error, a 70/30 validation split) and raises
:class:`IdentificationError` with one line naming the failed check and its figure.

Uncertainty. The gain's standard error is sigma^2 g' (J'J)^-1 g from the PEM information matrix, but evaluated at
the least informative model the data do not reject, not at the fit alone. Over seeds 0-99 the information matrix at
the fit understates the gain's error on short records (error / SE has a standard deviation of 1.33 at 30 s, 1.25 at
60 s, 0.94 at 300 s). The residuals are white (lag-1 autocorrelation within 1/sqrt(N)), so a Newey-West covariance
changes nothing (1.42, 1.26), nor does the gain's second-order term; a parametric bootstrap at the fit reproduces the
information matrix. The cause is the noise model: the standard error scales with C(1) (the velocity random walk the
fit believes in; log-correlation 0.88 at 30 s), which a short record estimates biased low and far more scattered
than its own standard error says (across seeds 3.5x at 30 s, 1.2x at 300 s): a fit that believes in too little
process noise believes its data too informative. C(1) is a variance near its boundary (0), where Wald and bootstrap
intervals fail and likelihood-ratio ones hold; so the fit is refitted with C(1) held at the 95 % likelihood-ratio
upper bound (N ln(V / V0) = 3.84, V the sum of squared prediction errors), and the covariance is taken there
if it gives the gain the larger variance (:func:`parameter_covariance`; ~10 constrained refits, no simulation).

The model's state-space form uses the "physical" basis x = [position (m), velocity (m/s)]:
x1 = C x, x2 = (C A - C) x / Ts, which for a zero-order-hold double integrator is exactly [r, r'].
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy import linalg, optimize, signal

from twinsync.errors import TwinsyncError
from twinsync.sysid.model import MODEL_FORMAT, IdentifiedModel

if TYPE_CHECKING:
    from twinsync.scoring.model_cost import ModelCost

__all__ = ["CheckLimits", "DEFAULT_LIMITS", "HR_ORDERS", "IdentificationError", "IdentifiedModel",
           "MIN_SAMPLES_PER_ORDER", "MODEL_FORMAT", "ModelCheck", "check_model", "fit_armax", "identify_model",
           "UNDETERMINED_GAIN", "parameter_covariance"]


# ---- plausibility limits -----------------------------------------------------------------------------
class IdentificationError(TwinsyncError, ValueError):
    """Identification refused: a one-line message naming the failed check and its figure.

    ``check`` holds every figure (:class:`ModelCheck`, None if the arrays were unusable), ``model`` the
    refused fit (None if the data were refused before fitting) and ``cost`` what its uncertainty would cost the
    twin (a :class:`twinsync.scoring.model_cost.ModelCost`; None unless that was the reason).
    """

    def __init__(self, message: str, check: ModelCheck | None = None, model: IdentifiedModel | None = None,
                 cost: ModelCost | None = None):
        super().__init__(message)
        self.check = check
        self.model = model
        self.cost = cost


@dataclass(frozen=True)
class CheckLimits:
    """Thresholds of the plausibility checks; the defaults are the ball and beam's (docs/science.md, "The plant")."""

    # The gear-angle saturation, rad (None: none known). At the limit the loop is open and the input
    # constant, so those samples carry no information about B.
    u_limit: float | None = 0.5
    # Where the ball can physically be, m (None: anywhere). Data with the ball beyond an end is not data of
    # the ball and beam: a real ball falls off; the simulator integrates on as if the beam were longer.
    beam: tuple[float, float] | None = (0.0, 1.0)
    # Both poles must have a continuous-time equivalent |ln z| / Ts <= this, 1/s (0.049 from z = 1 at
    # Ts = 10 ms). The plant's linearisation r'' = K theta has no force depending on r or r': both poles sit
    # at s = 0. The effects left out (rolling friction, a servo lag) are slower than ~1 1/s or lie outside a
    # 2nd-order model; 5 1/s is 10x the closed loop's natural frequency (0.46 rad/s) and leaves room for the
    # estimation scatter (up to 0.16 1/s over 300 s, 0.33 1/s over the shortest, 30 s, experiment). What it
    # must refuse is far off: a pole at z = -0.86 is at the Nyquist frequency (|s| = 314 1/s), a real pole at
    # z = 0.77 has |s| = 26 1/s.
    max_pole_rate: float = 5.0
    # The model's gain against the data's own double-integrator fit (PEM with A = (1 - q^-1)^2 fixed): signs
    # must agree and sizes lie within this factor. Both estimate the same number from the same data; a
    # correct fit lies within a few standard errors (~5 % over 300 s) of it, so a factor of 3 can only be a
    # wrong local minimum or data the structure does not describe.
    gain_factor: float = 3.0
    # The gain's standard error (from the PEM information matrix) relative to the gain: at most 1/3, i.e. the
    # sign is determined at 3 sigma. The 300 s experiment gives ~5 %, matching the 5 % RMS over seeds.
    max_gain_rel_se: float = 1.0 / 3.0
    # The one-step prediction error variance of a model fitted on the first 70 % of the record, evaluated on
    # the last 30 %, over its training value. For a correct model the ratio is an F statistic with
    # log-standard deviation sqrt(2/n_val + 2/n_train): 0.018 for 30,000 samples, 0.077 for the 1,600-sample
    # minimum, so 1.5 is > 5 sigma above 1 for any accepted record: only a model error exceeds it.
    max_val_ratio: float = 1.5
    # The input's share of variance that a 2nd-order linear law (u_k on y_k, y_k-1, y_k-2, u_k-1, u_k-2 over
    # unsaturated samples) cannot explain, i.e. the excitation independent of the feedback. PEM's information
    # about B comes from that part only: the 300 s experiment (+-0.3 rad PRBS) has 0.21 and a 5 % gain
    # standard error; 1e-3 is 200x less information, a standard error of >= 5 % * sqrt(200) ~ 70 %: the sign
    # is not determined. (A loop with no external signal, u = -PID(y), leaves ~1e-10; so does a sine input,
    # which is not persistently exciting for four parameters.)
    min_excitation: float = 1e-3
    # Samples at the input limit: at most 90 % (the identification experiment saturates ~20 % by design).
    max_saturated: float = 0.9
    # Samples whose 0.5 s mean of y lies more than 3 of its standard deviations beyond the beam: at most 5 %.
    # A brief excursion leaves the record dominated by motion on the beam (the dithered identification
    # experiment itself pushes the ball past an end in some seeds, for ~1 % of the samples; ModelCheck.off_beam
    # reports it); a ball that sits beyond an end is refused (the paper's scenario drives it to r = L and on:
    # 60-77 % of a 50 s run). The 3-sigma margin keeps a ball hovering at an end from tripping it.
    max_off_beam: float = 0.05

    @classmethod
    def for_plant(cls, plant) -> CheckLimits:
        """The limits of a plant configuration (anything with ``theta_max`` in rad and ``L`` in m)."""
        return cls(u_limit=float(plant.theta_max), beam=(0.0, float(plant.L)))


DEFAULT_LIMITS = CheckLimits()
HR_ORDERS = (40, 80)  # the Hannan-Rissanen starts' long-ARX orders
MIN_SAMPLES_PER_ORDER = 20  # the long ARX of order n has 2n parameters: 10 samples per parameter
_CONSTANT = 1e-9  # a std below this times max(1, |mean|) is a constant signal, not excitation
_OFF_BEAM_WINDOW_S = 0.5  # s, the moving mean of y that judges where the ball is
_VALIDATION_SPLIT = 0.7  # train on the first 70 %, validate on the rest
# The double-integrator start's initial noise model C0 = (1 - rho q^-1)^2: a double integrator with white
# position noise and a small velocity random walk has its innovations roots just inside z = 1 (the
# pure-measurement-noise limit is (1 - q^-1)^2); 0.95 (a 0.2 s memory at 10 ms) lies in that basin without
# being singular. PEM then fits C.
_C0_ROOT = 0.95
UNDETERMINED_GAIN = "the data do not determine the gain"  # the start of the gain standard error check's line
# The least-informative neighbour (module doc, "Uncertainty"): C(1) raised in steps of e^0.5 until the data reject it
# at 95 % (chi2_1 = 3.84), at most e^6 above the fit's, then bisected 4 times (to within e^(0.5/16) ~ 3 %).
_LR_CHI2, _LR_STEP, _LR_MAX, _LR_BISECTIONS = 3.84, 0.5, 6.0, 4


@dataclass(frozen=True)
class ModelCheck:
    """The figures of :func:`check_model` and the checks that failed (one line each; empty: plausible)."""

    poles: tuple[complex, ...]  # of A(q)
    gain: float  # the model's acceleration gain, m/s^2/rad
    gain_se: float  # its standard error from the PEM information matrix, m/s^2/rad
    data_gain: float  # the data's own estimate: PEM with A = (1 - q^-1)^2 held fixed, m/s^2/rad
    val_fit_pct: float  # one-step-ahead NRMSE fit on the last 30 % of a model fitted on the first 70 %, %
    val_var_ratio: float  # validation / training one-step prediction error variance
    excitation: float  # share of var(u) that a 2nd-order linear law of y and past u cannot explain
    saturated: float  # fraction of samples at the input limit
    off_beam: float  # fraction of samples whose 0.5 s mean of y lies off the beam
    failed: tuple[str, ...] = ()

    @property
    def ok(self) -> bool:
        return not self.failed

    def raise_if_failed(self, model: IdentifiedModel | None = None) -> None:
        """IdentificationError naming the first failed check, if any."""
        if self.failed:
            raise IdentificationError(f"identification refused: {self.failed[0]}", self, model)

    def as_dict(self) -> dict:
        """JSON-ready figures (poles as strings)."""
        d = asdict(self)
        d["poles"] = [_fmt_z(p) for p in self.poles]
        d["failed"] = list(self.failed)
        return d


def _fmt_z(z: complex) -> str:
    z = complex(z)
    return f"{z.real:.3f}" if abs(z.imag) < 5e-4 else f"{z.real:.3f}{z.imag:+.3f}j"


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


def _lstsq(X: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Least squares by the normal equations when X is well conditioned (cond(X) < 1e5: at most ~10 of 16
    digits lost), else by SVD. The normal equations are one matrix product, ~8x faster than the SVD for the
    long ARX (30,000 x 160) and far less sensitive to a busy machine's threads."""
    M = X.T @ X
    w = np.linalg.eigvalsh(M)
    if w[0] > 1e-10 * w[-1]:
        return linalg.solve(M, X.T @ z, assume_a="pos")
    return np.linalg.lstsq(X, z, rcond=None)[0]


def _hannan_rissanen(y: np.ndarray, u: np.ndarray, order: int) -> np.ndarray:
    """Initial ARMAX(2,2,2) estimate: long-ARX innovations, then one linear regression."""
    n = len(y)
    rows = np.arange(order, n)
    phi = np.column_stack([-y[rows - i] for i in range(1, order + 1)] + [u[rows - i] for i in range(1, order + 1)])
    coef = _lstsq(phi, y[rows])
    e = np.zeros(n)
    e[rows] = y[rows] - phi @ coef
    rows2 = np.arange(order + 2, n)
    phi2 = np.column_stack([-y[rows2 - 1], -y[rows2 - 2], u[rows2 - 1], u[rows2 - 2], e[rows2 - 1], e[rows2 - 2]])
    theta, *_ = np.linalg.lstsq(phi2, y[rows2] - e[rows2], rcond=None)
    theta[4:] = _stabilise(np.r_[1.0, theta[4:]])[1:]
    return theta


def _pem(y0: np.ndarray, us: np.ndarray, theta0: np.ndarray) -> optimize.OptimizeResult:
    """Levenberg-Marquardt refinement of all six parameters from ``theta0`` (C kept stable)."""

    def fun(th: np.ndarray) -> np.ndarray:
        return _residuals(np.r_[th[:4], _stabilise(np.r_[1.0, th[4:]])[1:]], y0, us, 1.0)

    res = optimize.least_squares(fun, theta0, method="lm", x_scale="jac", max_nfev=400)
    res.x = np.r_[res.x[:4], _stabilise(np.r_[1.0, res.x[4:]])[1:]]
    return res


def _double_integrator_fit(y0: np.ndarray, us: np.ndarray) -> np.ndarray:
    """The data's own double-integrator model: A = (1 - q^-1)^2 fixed, B and C by PEM (six-vector theta).

    Start: B by least squares of the second difference of y on u, both filtered by 1/C0 (C0 = (1 - 0.95
    q^-1)^2); without the filter the regression is useless here (the difference's noise is ~4000x the input
    effect, and in closed loop it correlates with u).
    """
    c0 = np.array([-2.0 * _C0_ROOT, _C0_ROOT**2])
    den = np.r_[1.0, c0]
    d2y = signal.lfilter([1.0, -2.0, 1.0], den, y0)
    u1 = signal.lfilter([0.0, 1.0], den, us)
    u2 = signal.lfilter([0.0, 0.0, 1.0], den, us)
    skip = min(len(y0) // 10, 200)  # the filters' start-up transient
    b0, *_ = np.linalg.lstsq(np.column_stack([u1[skip:], u2[skip:]]), d2y[skip:], rcond=None)

    def fun(p: np.ndarray) -> np.ndarray:
        return _residuals(np.r_[-2.0, 1.0, p[:2], _stabilise(np.r_[1.0, p[2:]])[1:]], y0, us, 1.0)

    p = optimize.least_squares(fun, np.r_[b0, c0], method="lm", x_scale="jac", max_nfev=400).x
    return np.r_[-2.0, 1.0, p[:2], _stabilise(np.r_[1.0, p[2:]])[1:]]


def _gain(theta: np.ndarray, u_scale: float, Ts: float) -> float:
    """Acceleration gain (m/s^2/rad) of a scaled theta: B[1]/Ts of the physical basis, (b2 - (1 + a1) b1)/Ts^2."""
    a1, _, b1, b2 = theta[:4]
    return float(u_scale * (b2 - (1.0 + a1) * b1) / Ts**2)


def _scaled_theta(model: IdentifiedModel, u_scale: float) -> np.ndarray:
    return np.r_[model.a, np.asarray(model.b) / u_scale, model.c]


def _skip(n: int) -> int:
    """Samples of predictor start-up left out of variance figures."""
    return min(n // 10, 500)


def _arrays(u, y) -> tuple[np.ndarray, np.ndarray]:
    u = np.asarray(u, dtype=float)
    y = np.asarray(y, dtype=float)
    if u.shape != y.shape or u.ndim != 1:
        raise IdentificationError("identification refused: u and y must be 1-D arrays of the same length")
    bad = int(np.sum(~np.isfinite(u)) + np.sum(~np.isfinite(y)))
    if bad:
        raise IdentificationError(f"identification refused: u and y must be finite ({bad} non-finite values)")
    return u, y


def _basic_problems(u: np.ndarray, y: np.ndarray, need: int) -> list[str]:
    """What makes a fit impossible: too few samples, a constant input or output."""
    if len(y) < max(need, 2):
        return [f"too few samples to identify ({len(y)}; need >= {need})"]
    out = []
    su, sy = float(np.std(u)), float(np.std(y))
    if su <= _CONSTANT * max(1.0, abs(float(np.mean(u)))):
        out.append(f"the input has no excitation (std {su:.1g} rad)")
    if sy <= _CONSTANT * max(1.0, abs(float(np.mean(y)))):
        out.append(f"the output does not vary (std {sy:.1g} m)")
    return out


def _saturation(u: np.ndarray, limits: CheckLimits) -> np.ndarray:
    if limits.u_limit is None:
        return np.zeros(len(u), bool)
    return np.abs(u) >= limits.u_limit * (1.0 - 1e-9)


def _excitation(u: np.ndarray, y: np.ndarray, sat: np.ndarray) -> float:
    """Share of var(u) not explained by u_k = f + g0 y_k + g1 y_k-1 + g2 y_k-2 + h1 u_k-1 + h2 u_k-2.

    Over windows with no saturated sample (saturation is not linear); nan if fewer than 300 such windows.
    """
    k = np.arange(2, len(u))
    k = k[~(sat[k] | sat[k - 1] | sat[k - 2])]
    if len(k) < 300:
        return float("nan")
    X = np.column_stack([np.ones(len(k)), y[k], y[k - 1], y[k - 2], u[k - 1], u[k - 2]])
    coef, *_ = np.linalg.lstsq(X, u[k], rcond=None)
    var = float(np.var(u[k]))
    return float(np.var(u[k] - X @ coef) / var) if var > 0 else 0.0


def _off_beam(y: np.ndarray, Ts: float, beam: tuple[float, float]) -> float:
    """Fraction of samples whose 0.5 s moving mean of y lies > 3 of its std beyond the beam."""
    w = max(1, min(len(y), round(_OFF_BEAM_WINDOW_S / Ts)))
    ybar = np.convolve(y, np.ones(w) / w, mode="valid")
    # measurement noise from the second difference (the input's part of it is ~1e-5 m here): robust MAD
    d2 = np.diff(y, 2)
    sigma = 1.4826 * float(np.median(np.abs(d2 - np.median(d2)))) / math.sqrt(6.0) if len(d2) else 0.0
    margin = 3.0 * sigma / math.sqrt(w)
    lo, hi = beam
    return float(np.mean((ybar < lo - margin) | (ybar > hi + margin)))


def _data_check(u: np.ndarray, y: np.ndarray, Ts: float, limits: CheckLimits) -> tuple[dict, list[str]]:
    """Figures and failures of the data alone: saturation, excitation beyond the feedback, ball off the beam."""
    sat = _saturation(u, limits)
    fig = {"saturated": float(np.mean(sat)), "excitation": _excitation(u, y, sat),
           "off_beam": _off_beam(y, Ts, limits.beam) if limits.beam is not None else float("nan")}
    out = []
    if fig["saturated"] > limits.max_saturated:
        out.append(f"the input sits at its +-{limits.u_limit:g} rad limit for {fig['saturated']:.0%} of the samples "
                   f"(allowed <= {limits.max_saturated:.0%})")
    if fig["excitation"] < limits.min_excitation:  # nan compares False: too few unsaturated windows to judge
        out.append(f"the input has no excitation beyond the feedback (a 2nd-order linear law of y explains all "
                   f"but {fig['excitation']:.1g} of its variance; need >= {limits.min_excitation:g})")
    if fig["off_beam"] > limits.max_off_beam:
        lo, hi = limits.beam
        out.append(f"the ball is off the beam for {fig['off_beam']:.0%} of the samples (0.5 s mean of y beyond "
                   f"{lo:g}..{hi:g} m; allowed <= {limits.max_off_beam:.0%})")
    return fig, out


def _unfit_check(fig: dict, failed: list[str]) -> ModelCheck:
    nan = float("nan")
    return ModelCheck(poles=(), gain=nan, gain_se=nan, data_gain=nan, val_fit_pct=nan, val_var_ratio=nan,
                      excitation=fig.get("excitation", nan), saturated=fig.get("saturated", nan),
                      off_beam=fig.get("off_beam", nan), failed=tuple(failed))


def _information(theta: np.ndarray, y0: np.ndarray, us: np.ndarray) -> tuple[float, np.ndarray]:
    """(sigma^2 m^2, J'J) of a scaled theta: the PEM information matrix is J'J / sigma^2, J the analytic Jacobian
    of the prediction errors."""
    eps = _residuals(theta, y0, us, 1.0)
    c = np.r_[1.0, theta[4:]]
    yf, uf, ef = (signal.lfilter([1.0], c, x) for x in (y0, us, eps))

    def lag(x: np.ndarray, i: int) -> np.ndarray:
        return np.r_[np.zeros(i), x[:-i]]

    J = np.column_stack([lag(yf, 1), lag(yf, 2), -lag(uf, 1), -lag(uf, 2), -lag(ef, 1), -lag(ef, 2)])
    return float(np.mean(eps[_skip(len(eps)):] ** 2)), J.T @ J


def _c1_fixed(theta: np.ndarray, y0: np.ndarray, us: np.ndarray, c1_sum: float) -> tuple[float, np.ndarray]:
    """(sum of squared prediction errors m^2, scaled theta) of the PEM fit from ``theta`` with C(1) held at
    ``c1_sum`` (c2 = c1_sum - 1 - c1)."""

    def full(p: np.ndarray) -> np.ndarray:
        return np.r_[p[:4], _stabilise(np.r_[1.0, p[4], c1_sum - 1.0 - p[4]])[1:]]

    res = optimize.least_squares(lambda p: _residuals(full(p), y0, us, 1.0), theta[:5], method="lm", x_scale="jac",
                                 max_nfev=200)
    return 2.0 * float(res.cost), full(res.x)


def _least_informative(theta: np.ndarray, y0: np.ndarray, us: np.ndarray) -> np.ndarray:
    """The fit (scaled theta) at the 95 % likelihood-ratio upper bound of the noise model's C(1) (module doc)."""
    eps = _residuals(theta, y0, us, 1.0)
    v0 = float(eps @ eps)
    limit = v0 * (1.0 + _LR_CHI2 / len(y0))  # N ln(V / V0) <= chi2_1(0.95)
    c1 = 1.0 + float(theta[4] + theta[5])
    if not c1 > 0:
        return theta
    lo, hi, best = math.log(c1), math.log(c1) + _LR_STEP, theta
    while hi - math.log(c1) <= _LR_MAX:  # step up until the data reject C(1) = e^hi
        v, th = _c1_fixed(best, y0, us, math.exp(hi))
        if v > limit:
            break
        lo, hi, best = hi, hi + _LR_STEP, th
    for _ in range(_LR_BISECTIONS):
        mid = 0.5 * (lo + hi)
        v, th = _c1_fixed(best, y0, us, math.exp(mid))
        if v > limit:
            hi = mid
        else:
            lo, best = mid, th
    return best


def _honest_information(theta: np.ndarray, y0: np.ndarray, us: np.ndarray, u_scale: float,
                        Ts: float) -> tuple[float, float, np.ndarray]:
    """(the gain's variance (m/s^2/rad)^2, sigma^2 m^2, J'J) of the fit or of its least-informative neighbour,
    whichever gives the gain the larger variance (module doc, "Uncertainty")."""
    out = []
    for th in (theta, _least_informative(theta, y0, us)):
        sigma2, JtJ = _information(th, y0, us)
        grad = u_scale / Ts**2 * np.array([-th[2], 0.0, -(1.0 + th[0]), 1.0, 0.0, 0.0])
        try:
            var = sigma2 * float(grad @ np.linalg.solve(JtJ, grad))
        except np.linalg.LinAlgError:
            var = math.inf
        out.append((var if var >= 0 else math.inf, sigma2, JtJ))
    return max(out, key=lambda o: o[0])


def _gain_se(theta: np.ndarray, y0: np.ndarray, us: np.ndarray, u_scale: float, Ts: float) -> float:
    """Standard error of the acceleration gain (m/s^2/rad): sigma^2 g' (J'J)^-1 g, J the analytic Jacobian, at the
    fit or its least-informative neighbour (module doc, "Uncertainty")."""
    return math.sqrt(_honest_information(theta, y0, us, u_scale, Ts)[0])


def parameter_covariance(model: IdentifiedModel, u: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The covariance (6 x 6) of the model's parameters (a1, a2, b1, b2, c1, c2) as the fit on input ``u`` (rad) and
    output ``y`` (m) determines them: sigma^2 (J'J)^-1, the inverse of the PEM information matrix (b in m/rad), at the
    fit or its least-informative neighbour (module doc, "Uncertainty")."""
    u, y = _arrays(u, y)
    u_scale = 1.0 / float(np.std(u))
    _, sigma2, JtJ = _honest_information(_scaled_theta(model, u_scale), y - y.mean(), (u - model.u0) * u_scale,
                                         u_scale, model.Ts)
    scale = np.array([1.0, 1.0, u_scale, u_scale, 1.0, 1.0])  # b = b_scaled * u_scale
    return sigma2 * np.linalg.pinv(JtJ) * np.outer(scale, scale)


def _validation(theta: np.ndarray, u_scale: float, u: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """(fit %, variance ratio) of a model refitted on the first 70 % from ``theta``, run over the whole record.

    The predictor runs on across the split (its state carries over, as MATLAB's ``compare`` estimates initial
    conditions); fit % = 100 (1 - |y - y_hat| / |y - mean y|) over the last 30 %, one step ahead.
    """
    n = len(y)
    ntr = int(_VALIDATION_SPLIT * n)
    s = 1.0 / max(float(np.std(u[:ntr])), 1e-300)
    us = (u - u[:ntr].mean()) * s
    y0 = y - y[:ntr].mean()
    th0 = np.r_[theta[:2], theta[2:4] * u_scale / s, theta[4:]]
    th = _pem(y0[:ntr], us[:ntr], th0).x
    eps = _residuals(th, y0, us, 1.0)
    var_tr = float(np.mean(eps[_skip(ntr):ntr] ** 2))
    var_val = float(np.mean(eps[ntr:] ** 2))
    yv = y[ntr:]
    fit = 100.0 * (1.0 - np.linalg.norm(eps[ntr:]) / max(float(np.linalg.norm(yv - yv.mean())), 1e-300))
    return float(fit), var_val / var_tr if var_tr > 0 else float("inf")


def _model_check(model: IdentifiedModel, u: np.ndarray, y: np.ndarray, limits: CheckLimits, fig: dict,
                 failed: list[str], di_theta: np.ndarray | None = None) -> ModelCheck:
    Ts = model.Ts
    u_scale = 1.0 / float(np.std(u))
    y0 = y - y.mean()
    us = (u - model.u0) * u_scale
    theta = _scaled_theta(model, u_scale)
    if di_theta is None:
        di_theta = _double_integrator_fit(y0, us)
    gain, data_gain = model.acceleration_gain, _gain(di_theta, u_scale, Ts)
    gain_se = _gain_se(theta, y0, us, u_scale, Ts)
    val_fit, val_ratio = _validation(theta, u_scale, u, y)
    poles = tuple(complex(p) for p in model.poles)
    failed = list(failed)
    rate = limits.max_pole_rate
    for p in sorted(poles, key=lambda z: -abs(np.log(z + 0j))):
        if abs(np.log(p + 0j)) / Ts > rate:
            failed.append(f"pole at z = {_fmt_z(p)} (a double integrator has both poles near z = 1: within "
                          f"{1 - math.exp(-rate * Ts):.3f}, |ln z|/Ts <= {rate:g} 1/s; this one "
                          f"{abs(np.log(p + 0j)) / Ts:.3g} 1/s)")
            break
    if not (gain * data_gain > 0):
        failed.append(f"gain sign: the model's acceleration gain {gain:+.4g} m/s^2/rad disagrees with the data's "
                      f"double-integrator fit {data_gain:+.4g}")
    elif not 1.0 / limits.gain_factor <= gain / data_gain <= limits.gain_factor:
        failed.append(f"gain size: the model's acceleration gain {gain:+.4g} m/s^2/rad is {gain / data_gain:.3g}x "
                      f"the data's double-integrator fit {data_gain:+.4g} (allowed 1/{limits.gain_factor:g}.."
                      f"{limits.gain_factor:g}x)")
    if not gain_se <= limits.max_gain_rel_se * abs(gain):
        # the standard error falls as 1/sqrt(N): the record that would bring it within the limit
        need = len(y) * Ts * (gain_se / (limits.max_gain_rel_se * abs(gain))) ** 2
        need_text = f"; an experiment of >= {math.ceil(need):d} s would determine it" if math.isfinite(need) else ""
        failed.append(f"{UNDETERMINED_GAIN}: standard error {gain_se:.3g} m/s^2/rad is "
                      f"{gain_se / abs(gain):.0%} of {gain:+.4g} (allowed <= {limits.max_gain_rel_se:.0%}){need_text}")
    if not val_ratio <= limits.max_val_ratio:
        failed.append(f"validation: the one-step prediction error variance on the last 30 % is {val_ratio:.3g}x "
                      f"the training one (allowed <= {limits.max_val_ratio:g}x; fit {val_fit:.1f} %)")
    return ModelCheck(poles=poles, gain=gain, gain_se=gain_se, data_gain=data_gain, val_fit_pct=val_fit,
                      val_var_ratio=val_ratio, excitation=fig["excitation"], saturated=fig["saturated"],
                      off_beam=fig["off_beam"], failed=tuple(failed))


def check_model(model: IdentifiedModel, u: np.ndarray, y: np.ndarray,
                limits: CheckLimits = DEFAULT_LIMITS) -> ModelCheck:
    """Plausibility of ``model`` (a double integrator) on input ``u`` (rad) and measured output ``y`` (m).

    Never raises for a failed check (see ``ModelCheck.failed``; ``raise_if_failed()``); IdentificationError
    only for arrays that are not 1-D, of equal length and finite. The checks and thresholds: :class:`CheckLimits`.
    """
    u, y = _arrays(u, y)
    failed = _basic_problems(u, y, MIN_SAMPLES_PER_ORDER * max(HR_ORDERS))
    if failed:
        return _unfit_check({}, failed)
    fig, failed = _data_check(u, y, model.Ts, limits)
    return _model_check(model, u, y, limits, fig, failed)


def _fit(u: np.ndarray, y: np.ndarray, Ts: float, hr_orders: tuple[int, ...]) -> tuple[IdentifiedModel, np.ndarray]:
    """The lowest-cost PEM fit over the starts, and the double-integrator fit (scaled theta)."""
    y0 = y - y.mean()
    u_scale = 1.0 / float(np.std(u))
    us = (u - u.mean()) * u_scale
    di = _double_integrator_fit(y0, us)
    # PEM is non-convex: refine every start and keep the lowest cost (ties: the first, so the result is
    # deterministic). The Hannan-Rissanen starts can sit in the basin of A = (1 - q^-1)(1 + 0.86 q^-1) with a
    # positive gain; the double-integrator start lies in the physical one.
    starts = [_hannan_rissanen(y0, us, order) for order in hr_orders] + [di]
    th = min((_pem(y0, us, th0) for th0 in starts), key=lambda s: s.cost).x
    eps = _residuals(th, y0, us, 1.0)
    model = IdentifiedModel(
        Ts=Ts,
        a=(float(th[0]), float(th[1])),
        b=(float(th[2] * u_scale), float(th[3] * u_scale)),
        c=(float(th[4]), float(th[5])),
        noise_var=float(np.var(eps[_skip(len(eps)):])),
        u0=float(u.mean()),
        n_samples=len(y),
    )
    return model, di


def identify_model(u: np.ndarray, y: np.ndarray, Ts: float, hr_orders: tuple[int, ...] = HR_ORDERS,
                   limits: CheckLimits = DEFAULT_LIMITS) -> tuple[IdentifiedModel, ModelCheck]:
    """Fit an ARMAX(2,2,2) model by PEM to ``u`` (rad) and ``y`` (m), Ts s per sample, and check it.

    Raises IdentificationError (a ValueError) naming the first failed check: of the data before the fit
    (samples, excitation, saturation, ball off the beam), of the model after it (poles, gain, its standard
    error, validation). The error's ``check`` holds every figure, ``model`` the refused fit.
    """
    u, y = _arrays(u, y)
    failed = _basic_problems(u, y, MIN_SAMPLES_PER_ORDER * max(hr_orders))
    fig: dict = {}
    if not failed:
        fig, failed = _data_check(u, y, Ts, limits)
    if failed:
        raise IdentificationError(f"identification refused: {failed[0]}", _unfit_check(fig, failed))
    model, di = _fit(u, y, Ts, hr_orders)
    check = _model_check(model, u, y, limits, fig, [], di)
    check.raise_if_failed(model)
    return model, check


def fit_armax(u: np.ndarray, y: np.ndarray, Ts: float, hr_orders: tuple[int, ...] = HR_ORDERS, *,
              limits: CheckLimits | None = DEFAULT_LIMITS) -> IdentifiedModel:
    """PEM fit of an ARMAX(2,2,2) model to input ``u`` (rad) and measured output ``y`` (m).

    Checked as :func:`identify_model` (IdentificationError on a failed check); ``limits=None`` skips the
    plausibility checks (for systems that are not the ball and beam), keeping only what makes a fit impossible.
    """
    if limits is not None:
        return identify_model(u, y, Ts, hr_orders, limits)[0]
    u, y = _arrays(u, y)
    failed = _basic_problems(u, y, MIN_SAMPLES_PER_ORDER * max(hr_orders))
    if failed:
        raise IdentificationError(f"identification refused: {failed[0]}")
    return _fit(u, y, Ts, hr_orders)[0]
