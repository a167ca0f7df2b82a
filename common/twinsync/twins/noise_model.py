"""Q and R of a Kalman twin from the identified model alone: the honest twin's noise covariances.

The identified ARMAX model ``A(q) y = B(q) u + C(q) e`` with var(e) = sigma^2 (``noise_var``, m^2) *is* a
steady-state Kalman predictor, in innovations form::

    x_{k+1} = A x_k + B u_k + K e_k        K: the one-step predictor gain (a-priori form)
    y_k     = C x_k + e_k                  e: the innovations, white, variance S = sigma^2

In the observer-canonical coordinates of :meth:`IdentifiedModel.canonical`, A_c = [[-a1, 1], [-a2, 0]],
C_c = [1, 0], the gain is read off the polynomials::

    K_c = [c1 - a1, c2 - a2]^T             because C_c (zI - A_c)^-1 K_c + 1 = C(z) / A(z)
    K   = T K_c                            in the physical basis x = T x_c, T = [C_c; (C_c A_c - C_c) / Ts]

The twin's filter has the structure of the plant: process noise on the velocity only, white measurement noise::

    Q = G q G^T,  G = [0, 1]^T             q: velocity noise variance per sample, (m/s)^2
    R = r                                  r: measurement noise variance, m^2

and its steady state is the DARE solution P(q, r) (a-priori covariance) with::

    S(q, r) = C P C^T + r                  innovations variance
    K(q, r) = A P C^T / S                  predictor gain (the filter's update gain is P C^T / S = A^-1 K)

Scaling both variances scales P: P(l q, l r) = l P(q, r), so K depends on the ratio rho = q / r only, and
S = r s(rho) with s(rho) = C P(rho, 1) C^T + 1. Two numbers (q, r) against three (K, S), so::

    rho^ = argmin_rho  sum_i ((K_i(rho) - K_i) / |K_i|)^2      one dimension, searched in log rho
    r^   = sigma^2 / s(rho^)                                   S reproduced exactly
    q^   = rho^ r^

For a model that is exactly the innovations form of some (q, r) this returns that (q, r) (the K residual is
then 0); for an identified model the residual (``NoiseFit.mismatch``, relative RMS over K's two entries) says
how far its noise model lies from the structure. For the ball and beam K ~ [0.038, 0.069 1/s]: the observer's
poles at |s| = (q / (r Ts^2))^(1/4) ~ 2.7 rad/s, damping 0.71.

Why not match the spectra sigma^2 |C|^2 = q |N|^2 + r |A|^2 at lags 0..2 (linear in q, r): q enters lag 0 as
q Ts^2 ~ 5e-10 next to 6 r ~ 6e-3, so it would be the difference of two numbers equal to 7 digits; K carries
q through the observer bandwidth, ~(q / r)^(1/4), a well-conditioned function of the identified C.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from twinsync.sysid.model import IdentifiedModel

if TYPE_CHECKING:
    from twinsync.twins import TwinContext

_LOG10_RHO = (-14.0, 4.0)  # q / r searched over these decades (the paper's plant: 5e-3, i.e. -2.3)
_GRID_STEP = 0.25  # decades, coarse grid before the 1-D refinement


@dataclass(frozen=True)
class NoiseFit:
    """(q, r) derived from a model's noise model, and how well their steady state reproduces it."""

    q: float  # velocity process-noise variance per sample, (m/s)^2
    r: float  # measurement-noise variance, m^2
    S: float  # innovations variance (the model's noise_var; reproduced exactly), m^2
    K_model: tuple[float, float]  # the ARMAX predictor gain, physical basis [-, 1/s]
    K_fit: tuple[float, float]  # the predictor gain of the DARE with (q, r)
    mismatch: float  # relative RMS of K_fit - K_model over the two entries


def innovations_gain(model: IdentifiedModel) -> np.ndarray:
    """The predictor gain K (2,) of the model's innovations form in the physical basis (see module docstring)."""
    a1, a2 = model.a
    c1, c2 = model.c
    A, _, C = model.canonical()
    T = np.vstack([C, (C @ A - C) / model.Ts])  # x_phys = T x_c
    return T @ np.array([c1 - a1, c2 - a2])  # K = T K_c


def dare_filter(A: np.ndarray, C: np.ndarray, q: float, r: float, tol: float = 1e-14) -> np.ndarray:
    """The a-priori steady-state covariance P of a 2-state, 1-output filter with Q = diag(0, q), R = r::

        P = A P A' + Q - A P C' (C P C' + r)^-1 C P A'

    by the structured doubling algorithm (Chu, Fan & Lin 2005) on the dual (control) form X = F' X (I + G X)^-1 F
    + H with F = A', G = C' C / r, H = Q::

        F_{k+1} = F_k (I + G_k H_k)^-1 F_k
        G_{k+1} = G_k + F_k (I + G_k H_k)^-1 G_k F_k'
        H_{k+1} = H_k + F_k' H_k (I + G_k H_k)^-1 F_k      -> P, quadratically (~10 steps here)

    in plain floats: ~100x faster than ``scipy.linalg.solve_discrete_are`` for 2 x 2, and as accurate (tested).
    ValueError if it does not converge (no stabilising solution).
    """
    # the 2 x 2 products written out on floats, each entry as _mul, _add and _inv_i_plus compute it (same operations,
    # same order: the same numbers, without a tuple per product)
    f00, f01, f10, f11 = float(A[0, 0]), float(A[1, 0]), float(A[0, 1]), float(A[1, 1])  # F = A'
    c0, c1 = float(C[0, 0]), float(C[0, 1])
    g00, g01, g10, g11 = c0 * c0 / r, c0 * c1 / r, c1 * c0 / r, c1 * c1 / r  # G = C' C / r
    h00, h01, h10, h11 = 0.0, 0.0, 0.0, float(q)  # H = Q
    for _ in range(100):
        gh00, gh01 = g00 * h00 + g01 * h10, g00 * h01 + g01 * h11  # G H
        gh10, gh11 = g10 * h00 + g11 * h10, g10 * h01 + g11 * h11
        p_, q_, r_, s_ = 1.0 + gh00, gh01, gh10, 1.0 + gh11
        det = p_ * s_ - q_ * r_
        m00, m01, m10, m11 = s_ / det, -q_ / det, -r_ / det, p_ / det  # M = (I + G H)^-1
        fm00, fm01 = f00 * m00 + f01 * m10, f00 * m01 + f01 * m11  # F M
        fm10, fm11 = f10 * m00 + f11 * m10, f10 * m01 + f11 * m11
        x00, x01 = f00 * h00 + f10 * h10, f00 * h01 + f10 * h11  # F' H
        x10, x11 = f01 * h00 + f11 * h10, f01 * h01 + f11 * h11
        y00, y01 = m00 * f00 + m01 * f10, m00 * f01 + m01 * f11  # M F
        y10, y11 = m10 * f00 + m11 * f10, m10 * f01 + m11 * f11
        n00, n01 = h00 + (x00 * y00 + x01 * y10), h01 + (x00 * y01 + x01 * y11)  # H + F' H M F
        n10, n11 = h10 + (x10 * y00 + x11 * y10), h11 + (x10 * y01 + x11 * y11)
        z00, z01 = fm00 * g00 + fm01 * g10, fm00 * g01 + fm01 * g11  # F M G
        z10, z11 = fm10 * g00 + fm11 * g10, fm10 * g01 + fm11 * g11
        g00, g01 = g00 + (z00 * f00 + z01 * f01), g01 + (z00 * f10 + z01 * f11)  # G + F M G F'
        g10, g11 = g10 + (z10 * f00 + z11 * f01), g11 + (z10 * f10 + z11 * f11)
        f00, f01, f10, f11 = (fm00 * f00 + fm01 * f10, fm00 * f01 + fm01 * f11,  # F M F
                              fm10 * f00 + fm11 * f10, fm10 * f01 + fm11 * f11)
        change = max(abs(n00 - h00), abs(n01 - h01), abs(n10 - h10), abs(n11 - h11))
        size = max(abs(n00), abs(n01), abs(n10), abs(n11))
        h00, h01, h10, h11 = n00, n01, n10, n11
        if not math.isfinite(size):
            break
        if change <= tol * size:
            return np.array(((h00, h01), (h10, h11)))
    raise ValueError("the Riccati equation has no stabilising solution (doubling did not converge)")


def steady_state(A: np.ndarray, C: np.ndarray, q: float, r: float) -> tuple[np.ndarray, np.ndarray, float]:
    """(P a-priori, K predictor gain (2,), S) of the DARE with Q = diag(0, q), R = r (physical basis)."""
    P = dare_filter(A, C, q, r)  # P = A P A' + Q - A P C' S^-1 C P A'
    S = float((C @ P @ C.T)[0, 0]) + r  # S = C P C' + r
    K = (A @ P @ C.T)[:, 0] / S  # K = A P C' / S
    return P, K, S


def noise_from_model(model: IdentifiedModel) -> NoiseFit:
    """(q, r) whose steady-state filter reproduces the model's innovations gain and variance (module docstring)."""
    from scipy.optimize import minimize_scalar  # ~0.4 s of imports: only when a fit runs (a twin's start-up)

    A, _, C = model.physical()
    K_id = innovations_gain(model)
    sigma2 = float(model.noise_var)
    scale = np.maximum(np.abs(K_id), 1e-12)

    def cost(log10_rho: float) -> float:
        try:
            _, K, _ = steady_state(A, C, 10.0**log10_rho, 1.0)
        except (np.linalg.LinAlgError, ValueError):
            return math.inf
        if not np.all(np.isfinite(K)):
            return math.inf
        return float(np.sum(((K - K_id) / scale) ** 2))  # sum_i ((K_i(rho) - K_i) / |K_i|)^2

    lo, hi = _LOG10_RHO
    grid = np.arange(lo, hi + _GRID_STEP / 2, _GRID_STEP)
    costs = [cost(float(g)) for g in grid]
    best = int(np.argmin(costs))
    if not math.isfinite(costs[best]):
        raise ValueError("no (q, r) gives a stabilising Kalman filter for this model")
    a, b = float(grid[max(best - 1, 0)]), float(grid[min(best + 1, len(grid) - 1)])
    res = minimize_scalar(cost, bounds=(a, b), method="bounded", options={"xatol": 1e-9})
    log10_rho = float(res.x) if res.fun <= costs[best] else float(grid[best])
    rho = 10.0**log10_rho
    P, K, _ = steady_state(A, C, rho, 1.0)
    r = sigma2 / (float((C @ P @ C.T)[0, 0]) + 1.0)  # r = S / s(rho)
    mismatch = math.sqrt(float(np.mean(((K - K_id) / scale) ** 2)))
    return NoiseFit(q=rho * r, r=r, S=sigma2, K_model=(float(K_id[0]), float(K_id[1])),
                    K_fit=(float(K[0]), float(K[1])), mismatch=mismatch)


def noise_fit_of(ctx: TwinContext) -> NoiseFit:
    """:func:`noise_from_model` of the context's model, through the context's ``noise_fits`` if it has one (the
    twin service's: :func:`twinsync.studies.model_cache.cached_noise_fit`, the same numbers without the fit's
    imports)."""
    return (ctx.noise_fits or noise_from_model)(ctx.model)


__all__ = ["NoiseFit", "dare_filter", "innovations_gain", "noise_fit_of", "noise_from_model", "steady_state"]
