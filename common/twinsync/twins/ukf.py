"""A grey-box unscented Kalman twin: the ball and beam with its gain estimated jointly with the state.

**The model.** The plant obeys (docs/science.md, "The plant")::

    r'' = (m r alpha'^2 - m g sin(alpha)) / (J/R^2 + m),      alpha = kappa theta,  kappa = d/L

i.e. r'' = -c sin(kappa theta) + (centripetal term, zero unless the servo lags) with c = m g / (J/R^2 + m).
What the closed-loop data can tell about (c, kappa): the identified linear model gives the product only,
K = -c kappa = ``model.acceleration_gain`` (m/s^2 per rad). kappa on its own enters through the curvature of
sin, a relative change of (kappa theta)^2 / 6 in r'': for the gear's +-0.5 rad and any lever ratio a
ball-and-beam can plausibly have (kappa <~ 0.1) that is < 4e-4 of an acceleration that is itself ~1e-5 m per
sample next to 3 cm of measurement noise, so kappa is not identifiable from these data, and the twin does not
take it from the plant's published geometry either (that would be copying the plant). The centripetal term
needs the gear's rate, which the twin does not see (the uplink carries the command). So the grey box keeps what
is identifiable -- the double integrator with one gain -- and makes that gain a state, so that the product
K theta makes the model bilinear (nonlinear in the joint state) and lets the twin follow a gain that moves
(a changed mass, an actuator that delivers less than commanded)::

    x = [r m, r' m/s, K m/s^2/rad]
    [r, r']_{k+1} = A [r, r']_k + b K_k (u_k - u0) + [0, w_k]     w ~ N(0, q)      velocity noise (as II)
    K_{k+1}       = K_k + n_k                                     n ~ N(0, q_K)    random walk
    y_k           = C [r, r']_k + v_k                             v ~ N(0, r)

with (A, B, C) the identified model in its physical basis (``IdentifiedModel.physical``) and b = B / K_id its
input column per unit gain (K_id = ``model.acceleration_gain``): with K held at K_id this is exactly the Kalman
twin's (II) model, so any difference between the two is the gain state's doing. The UKF (Merwe scaled sigma
points, alpha = 1, beta = 2, kappa = 0: the 2n + 1 = 7 points at sqrt(3) sigma, no negative weights) is exact
for the bilinear term's second moments.

**What it knows** (``settings.knowledge``, :class:`~twinsync.twins.TwinContext`), as the Kalman twin:

* ``honest``: q and r from the identified noise model alone (:func:`~twinsync.twins.noise_model.noise_from_model`);
  K starts at K_id with a prior standard deviation of 10 % of it (:data:`PRIOR_GAIN_REL`: twice the 4.6 % RMS
  error of identification over seeds 0-29, docs/science.md, "System identification"); position diffuse (the first
  sample taken whole: P11 = r) and velocity (1 m/s)^2, as II.
* ``oracle``: the plant's true q, r and x0 = [r0, 0, K_id], P0 = diag(measurement_var, 1e-4, prior_K) at
  sample 0, predicted to the first received sample with u = 0 and updated with it. The gain is not the plant's
  in either case (the context has no plant parameters).

q_K, the random walk's variance per sample, is set so that the gain can wander by 20 % of K_id (one standard
deviation) in 20 s (:data:`GAIN_DRIFT_REL` in :data:`GAIN_DRIFT_S`): q_K = (0.2 K_id)^2 / (20 s / Ts). The gain
is observed only through u's effect, ~1e-5 m per sample under 3 cm of noise, so a faster walk mostly lets K
chase the noise: on a synthetic double integrator with a -30 % gain step (tests/test_ukf.py, seeds 0-3), 20 %
in 5 s, 20 s and 60 s gave the same error after the step (0.89-1.0x the Kalman twin's), a gain estimate whose
spread fell from ~10 % to ~6 % of K, and a pre-step error of 1.00x the Kalman twin's for 20 s and 60 s
against 1.00-1.02x for 5 s. The gain estimate is biased by up to ~20 % towards zero on some seeds (the joint
estimate is not unbiased with so little information); the position estimate barely depends on it.

**Packets** exactly as the Kalman twin (:mod:`twinsync.twins.kalman`): :class:`~twinsync.twins.gate.PacketGate`
refuses non-finite, absurd, negative and future indices; duplicates and packets older than ``settings.window``
are counted in ``rejected``; accepted packets are folded in sample order, a gap bridged predict-only with the
last received input held; a late or reordered packet within the window rewinds the filter to the posterior of
the folded sample before it (a ring of (x, P, u) over the window plus one anchor) and re-filters the buffered
samples after it (``refiltered`` counts them), so the estimate is that of the batch UKF over the accepted
packets sorted by k. A covariance that loses positive definiteness (a hostile but finite packet) is repaired
by clipping its eigenvalues before the sigma points are drawn, so the twin never raises.

**The filter** is a hand-written 3-state unscented step on plain floats (it was filterpy's general
``UnscentedKalmanFilter``, ~0.4 ms a sample; this is ~15 us for predict + update): exactly filterpy's
arithmetic for this model -- Merwe points of (x, P) from the upper factor of 3 P (Cholesky, else
:func:`robust_sqrt`'s eigenvalue clipping), the process model on each point, weighted mean and covariance + Q;
the update redraws the points at the prior, takes zp, S = (weighted spread) + R and the cross covariance from
the prior mean, and applies the gain Pxz / S -- so it agrees with the filterpy filter to rounding (~1e-14,
tests/test_ukf.py keeps a filterpy reference). ``ukf`` is a small filterpy-like view (x, P, Q, R).

**Output**: registered as ``ukf``, the now-casting variant: the newest posterior mean predicted forward to the
twin's "now" k with the input held and the gain at its estimate (the mean of a bilinear map with known u is
the map of the mean, so this is the UKF's own prediction of the mean).
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg

from twinsync.link.impairment import Packet
from twinsync.twins import TwinContext, register
from twinsync.twins.noise_model import NoiseFit, noise_fit_of
from twinsync.twins.ring import PacketRing

PRIOR_GAIN_REL = 0.10  # prior standard deviation of K, relative to the identified gain (module docstring)
GAIN_DRIFT_REL = 0.20  # the random walk lets K move by this fraction of the identified gain ...
GAIN_DRIFT_S = 20.0  # ... (one standard deviation) in this many seconds

# Merwe scaled sigma points for n = 3 (filterpy's MerweScaledSigmaPoints(3, alpha, beta, kappa) weights)
N_STATE = 3
ALPHA, BETA, KAPPA = 1.0, 2.0, 0.0
_LAMBDA = ALPHA**2 * (N_STATE + KAPPA) - N_STATE
_SCALE = _LAMBDA + N_STATE  # the sigma points sit at x +- rows of sqrt(_SCALE P)
_W = 0.5 / (N_STATE + _LAMBDA)  # weight of each of the 2n outer points (mean and covariance)
_WM0 = _LAMBDA / (N_STATE + _LAMBDA)  # weight of the centre point in the mean ...
_WC0 = _WM0 + (1.0 - ALPHA**2 + BETA)  # ... and in the covariance

Vec = tuple[float, float, float]
Mat = tuple[float, float, float, float, float, float, float, float, float]  # 3 x 3, row-major


def robust_sqrt(M: np.ndarray) -> np.ndarray:
    """An upper factor U with U^T U = M (the sigma-point offsets are its rows): Cholesky, or, for a matrix that
    rounding or a hostile packet made indefinite, the symmetric part's eigenvalues clipped at 0."""
    try:
        return scipy.linalg.cholesky(M)
    except (np.linalg.LinAlgError, ValueError):
        w, V = np.linalg.eigh(0.5 * (M + M.T))
        w = np.clip(np.nan_to_num(w), 0.0, None)
        return np.sqrt(w)[:, None] * V.T


def _factor_rows(P: Mat) -> tuple[Vec, Vec, Vec]:
    """The rows of :func:`robust_sqrt` (_SCALE P) in plain floats: the upper Cholesky factor as LAPACK's potrf
    computes it (a pivot that is not > 0, NaN included, fails it), else robust_sqrt's eigenvalue clipping."""
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = (_SCALE * p for p in P)
    if math.isfinite(m00 + m01 + m02 + m10 + m11 + m12 + m20 + m21 + m22) and m00 > 0.0:
        u00 = math.sqrt(m00)
        u01, u02 = m01 / u00, m02 / u00
        d = m11 - u01 * u01
        if d > 0.0:
            u11 = math.sqrt(d)
            u12 = (m12 - u01 * u02) / u11
            d = (m22 - u02 * u02) - u12 * u12
            if d > 0.0:
                return (u00, u01, u02), (0.0, u11, u12), (0.0, 0.0, math.sqrt(d))
    U = robust_sqrt(np.array(P, dtype=float).reshape(3, 3) * _SCALE).tolist()
    return (U[0][0], U[0][1], U[0][2]), (U[1][0], U[1][1], U[1][2]), (U[2][0], U[2][1], U[2][2])


class UKFState:
    """The filter's state in a filterpy-like view: ``x`` (3,) and ``P`` (3, 3) read as fresh numpy arrays (held
    as plain floats: assign to change them), ``Q`` (3, 3) and ``R`` (1, 1) numpy arrays read at every fold (so
    they may be edited in place, as on a filterpy filter)."""

    __slots__ = ("xs", "Ps", "Q", "R")

    def __init__(self, x: np.ndarray, P: np.ndarray, Q: np.ndarray, R: np.ndarray):
        self.x, self.P, self.Q, self.R = x, P, Q, R

    @property
    def x(self) -> np.ndarray:
        return np.array(self.xs)

    @x.setter
    def x(self, value) -> None:
        v = np.asarray(value, dtype=float).reshape(3).tolist()
        self.xs = (v[0], v[1], v[2])

    @property
    def P(self) -> np.ndarray:
        return np.array(self.Ps).reshape(3, 3)

    @P.setter
    def P(self, value) -> None:
        self.Ps = tuple(np.asarray(value, dtype=float).reshape(9).tolist())  # type: ignore[assignment]


@register("ukf")
class UKFTwin:
    """The grey-box UKF twin (module docstring). ``ukf`` is the filter state (:class:`UKFState`, x = [r, r', K],
    with its Q and R); ``gain`` the current gain estimate; ``noise_fit`` the derived (q, r) (honest; None for
    oracle); ``rejected`` the refusals by reason; ``refiltered`` the samples folded again after a rewind."""

    nowcast = True

    def __init__(self, ctx: TwinContext):
        A, B, C = ctx.model.physical()
        Ts = ctx.model.Ts
        K0 = ctx.model.acceleration_gain
        if not (math.isfinite(K0) and K0 != 0.0):
            raise ValueError(f"the identified model has no usable gain ({K0})")
        self.K_id = float(K0)
        self.Ts = float(Ts)
        self.oracle = ctx.oracle
        self.noise_fit: NoiseFit | None = None
        var_K0 = (PRIOR_GAIN_REL * K0) ** 2
        if ctx.oracle:
            assert ctx.noise is not None and ctx.r0 is not None  # TwinContext guarantees both for oracle
            q, r = ctx.noise.process_var, ctx.noise.measurement_var
            x0, P0 = np.array([ctx.r0, 0.0, K0]), np.diag([r, ctx.velocity_var, var_K0])
        else:
            self.noise_fit = noise_fit_of(ctx)
            q, r = self.noise_fit.q, self.noise_fit.r
            x0, P0 = np.array([ctx.prior_r, 0.0, K0]), np.diag([r, ctx.velocity_var, var_K0])
        self.q, self.r = float(q), float(r)
        self.q_K = (GAIN_DRIFT_REL * K0) ** 2 / (GAIN_DRIFT_S / Ts)  # q_K = (0.2 K_id)^2 / (20 s / Ts)
        # plain floats for the process and measurement models (each is applied to 7 sigma points per sample)
        self._a = (float(A[0, 0]), float(A[0, 1]), float(A[1, 0]), float(A[1, 1]))
        self._b = (float(B[0, 0]) / K0, float(B[1, 0]) / K0)  # input column per unit gain
        self._c = (float(C[0, 0]), float(C[0, 1]))
        self.ukf = UKFState(x0, P0, np.diag([0.0, self.q, self.q_K]), np.array([[self.r]]))
        self.x0, self.P0 = x0, P0
        self.u0 = ctx.model.u0
        self.ring = PacketRing(ctx.settings.window, ctx.limits)  # the buffered packets and posteriors (state: (x, P))
        self._now: tuple[int, int, tuple[float, float]] | None = None  # (epoch, k, [r, r'] predicted to k)

    # the ring's figures, read by tests and studies
    rejected = property(lambda self: self.ring.rejected)
    refiltered = property(lambda self: self.ring.refiltered)
    packets = property(lambda self: self.ring.packets)
    posts = property(lambda self: self.ring.posts)
    newest = property(lambda self: self.ring.newest)

    # ---- model -------------------------------------------------------------------------------------------
    def _mean_step(self, r: float, v: float, du: float) -> tuple[float, float]:
        a00, a01, a10, a11 = self._a
        b0, b1 = self._b
        Ku = self.gain * du
        return a00 * r + a01 * v + b0 * Ku, a10 * r + a11 * v + b1 * Ku

    @property
    def gain(self) -> float:
        """The newest estimate of the acceleration gain K, m/s^2 per rad."""
        return self.ukf.xs[2]

    # ---- the unscented step (filterpy's UnscentedKalmanFilter.predict / update, for n = 3, on floats) ----
    def _predict(self, x: Vec, P: Mat, du: float, Q: Mat) -> tuple[Vec, Mat]:
        """Sigma points of (x, P) through the process model (input du = u - u0 held), their weighted mean and
        covariance, plus Q: filterpy's predict, unrolled over the 7 points (point i is (ri, vi, Ki), its image
        (fi, gi, Ki); the 2n outer points share the weight _W)."""
        a00, a01, a10, a11 = self._a
        b0, b1 = self._b
        r0, v0, K0 = x
        (u00, u01, u02), (u10, u11, u12), (u20, u21, u22) = _factor_rows(P)
        r1, v1, K1 = r0 + u00, v0 + u01, K0 + u02
        r2, v2, K2 = r0 + u10, v0 + u11, K0 + u12
        r3, v3, K3 = r0 + u20, v0 + u21, K0 + u22
        r4, v4, K4 = r0 - u00, v0 - u01, K0 - u02
        r5, v5, K5 = r0 - u10, v0 - u11, K0 - u12
        r6, v6, K6 = r0 - u20, v0 - u21, K0 - u22
        k0 = K0 * du
        f0, g0 = a00 * r0 + a01 * v0 + b0 * k0, a10 * r0 + a11 * v0 + b1 * k0
        k1 = K1 * du
        f1, g1 = a00 * r1 + a01 * v1 + b0 * k1, a10 * r1 + a11 * v1 + b1 * k1
        k2 = K2 * du
        f2, g2 = a00 * r2 + a01 * v2 + b0 * k2, a10 * r2 + a11 * v2 + b1 * k2
        k3 = K3 * du
        f3, g3 = a00 * r3 + a01 * v3 + b0 * k3, a10 * r3 + a11 * v3 + b1 * k3
        k4 = K4 * du
        f4, g4 = a00 * r4 + a01 * v4 + b0 * k4, a10 * r4 + a11 * v4 + b1 * k4
        k5 = K5 * du
        f5, g5 = a00 * r5 + a01 * v5 + b0 * k5, a10 * r5 + a11 * v5 + b1 * k5
        k6 = K6 * du
        f6, g6 = a00 * r6 + a01 * v6 + b0 * k6, a10 * r6 + a11 * v6 + b1 * k6
        m0 = _WM0 * f0 + _W * (f1 + f2 + f3 + f4 + f5 + f6)
        m1 = _WM0 * g0 + _W * (g1 + g2 + g3 + g4 + g5 + g6)
        m2 = _WM0 * K0 + _W * (K1 + K2 + K3 + K4 + K5 + K6)
        d0, e0, h0 = f0 - m0, g0 - m1, K0 - m2
        d1, e1, h1 = f1 - m0, g1 - m1, K1 - m2
        d2, e2, h2 = f2 - m0, g2 - m1, K2 - m2
        d3, e3, h3 = f3 - m0, g3 - m1, K3 - m2
        d4, e4, h4 = f4 - m0, g4 - m1, K4 - m2
        d5, e5, h5 = f5 - m0, g5 - m1, K5 - m2
        d6, e6, h6 = f6 - m0, g6 - m1, K6 - m2
        p00 = _WC0 * (d0 * d0) + _W * (d1 * d1 + d2 * d2 + d3 * d3 + d4 * d4 + d5 * d5 + d6 * d6)
        p01 = _WC0 * (d0 * e0) + _W * (d1 * e1 + d2 * e2 + d3 * e3 + d4 * e4 + d5 * e5 + d6 * e6)
        p02 = _WC0 * (d0 * h0) + _W * (d1 * h1 + d2 * h2 + d3 * h3 + d4 * h4 + d5 * h5 + d6 * h6)
        p11 = _WC0 * (e0 * e0) + _W * (e1 * e1 + e2 * e2 + e3 * e3 + e4 * e4 + e5 * e5 + e6 * e6)
        p12 = _WC0 * (e0 * h0) + _W * (e1 * h1 + e2 * h2 + e3 * h3 + e4 * h4 + e5 * h5 + e6 * h6)
        p22 = _WC0 * (h0 * h0) + _W * (h1 * h1 + h2 * h2 + h3 * h3 + h4 * h4 + h5 * h5 + h6 * h6)
        q00, q01, q02, q10, q11, q12, q20, q21, q22 = Q
        return (m0, m1, m2), (p00 + q00, p01 + q01, p02 + q02, p01 + q10, p11 + q11, p12 + q12,
                              p02 + q20, p12 + q21, p22 + q22)

    def _update(self, x: Vec, P: Mat, y: float, R: float) -> tuple[Vec, Mat]:
        """Sigma points of the prior (x, P) through the measurement model: the predicted measurement zp, its
        variance S (+ R) and the cross covariance Pxz with the state (residuals from the prior mean x, as
        filterpy), then the Kalman update with gain Pxz / S; unrolled as :meth:`_predict`."""
        c0, c1 = self._c
        x0, x1, x2 = x
        (u00, u01, u02), (u10, u11, u12), (u20, u21, u22) = _factor_rows(P)
        r1, v1, K1 = x0 + u00, x1 + u01, x2 + u02
        r2, v2, K2 = x0 + u10, x1 + u11, x2 + u12
        r3, v3, K3 = x0 + u20, x1 + u21, x2 + u22
        r4, v4, K4 = x0 - u00, x1 - u01, x2 - u02
        r5, v5, K5 = x0 - u10, x1 - u11, x2 - u12
        r6, v6, K6 = x0 - u20, x1 - u21, x2 - u22
        h0 = c0 * x0 + c1 * x1
        h1 = c0 * r1 + c1 * v1
        h2 = c0 * r2 + c1 * v2
        h3 = c0 * r3 + c1 * v3
        h4 = c0 * r4 + c1 * v4
        h5 = c0 * r5 + c1 * v5
        h6 = c0 * r6 + c1 * v6
        zp = _WM0 * h0 + _W * (h1 + h2 + h3 + h4 + h5 + h6)
        z0 = h0 - zp
        z1 = h1 - zp
        z2 = h2 - zp
        z3 = h3 - zp
        z4 = h4 - zp
        z5 = h5 - zp
        z6 = h6 - zp
        S = _WC0 * (z0 * z0) + _W * (z1 * z1 + z2 * z2 + z3 * z3 + z4 * z4 + z5 * z5 + z6 * z6) + R
        # Pxz: the centre point's residual from x is x - x = 0 (its term vanishes, as in filterpy's sum)
        s0 = _W * ((r1 - x0) * z1 + (r2 - x0) * z2 + (r3 - x0) * z3 + (r4 - x0) * z4 + (r5 - x0) * z5 + (r6 - x0) * z6)
        s1 = _W * ((v1 - x1) * z1 + (v2 - x1) * z2 + (v3 - x1) * z3 + (v4 - x1) * z4 + (v5 - x1) * z5 + (v6 - x1) * z6)
        s2 = _W * ((K1 - x2) * z1 + (K2 - x2) * z2 + (K3 - x2) * z3 + (K4 - x2) * z4 + (K5 - x2) * z5 + (K6 - x2) * z6)
        SI = 1.0 / S
        k0, k1, k2 = s0 * SI, s1 * SI, s2 * SI
        e = y - zp
        g0, g1, g2 = S * k0, S * k1, S * k2
        p00, p01, p02, p10, p11, p12, p20, p21, p22 = P
        return (x0 + k0 * e, x1 + k1 * e, x2 + k2 * e), (
            p00 - k0 * g0, p01 - k0 * g1, p02 - k0 * g2,
            p10 - k1 * g0, p11 - k1 * g1, p12 - k1 * g2,
            p20 - k2 * g0, p21 - k2 * g1, p22 - k2 * g2)

    def _noise(self) -> tuple[Mat, float]:
        Q = self.ukf.Q.reshape(9).tolist()
        return tuple(Q), float(self.ukf.R[0, 0])  # type: ignore[return-value]

    # ---- packets -----------------------------------------------------------------------------------------
    def receive(self, pkt: Packet) -> None:
        """Buffer a delivered packet for the next step (or count and drop it: see the module docstring)."""
        self.ring.receive(pkt)

    # ---- filtering ---------------------------------------------------------------------------------------
    def _start(self, pkt: Packet, Q: Mat, R: float) -> tuple[Vec, Mat]:
        if self.oracle:
            st = UKFState(self.x0, self.P0, self.ukf.Q, self.ukf.R)
            x, P = st.xs, st.Ps
            du = 0.0 - self.u0
            for _ in range(pkt.k):
                x, P = self._predict(x, P, du, Q)
            return self._update(x, P, float(pkt.y), R)
        # the diffuse position prior's limit after the first sample: x = [y, 0, K_id]
        return (float(pkt.y), 0.0, self.K_id), (self.r, 0.0, 0.0, 0.0, float(self.P0[1, 1]), 0.0,
                                                0.0, 0.0, float(self.P0[2, 2]))

    def _fold(self) -> None:
        """Fold every buffered sample from the oldest unfolded one on, in sample order (rewinding if needed)."""
        ring, st = self.ring, self.ukf
        plan = ring.plan()
        if plan is None:
            return
        x, P = plan.resume if plan.resume is not None else (st.xs, st.Ps)
        Q, R = self._noise()
        last, u_hold, u0 = plan.last, plan.u_hold, self.u0
        for k in plan.todo:
            pkt = ring.packets[k]
            if last is None:
                x, P = self._start(pkt, Q, R)
            else:
                du = u_hold - u0
                for _ in range(k - last):  # k - last - 1 lost samples, then this one: predict with u held
                    x, P = self._predict(x, P, du, Q)
                x, P = self._update(x, P, float(pkt.y), R)
            ring.keep(k, (x, P), pkt.u)
            last, u_hold = k, pkt.u
        st.xs, st.Ps = x, P
        ring.done(plan)

    # ---- output ------------------------------------------------------------------------------------------
    def step(self, k: int) -> float:
        """Fold what arrived and return y'_k (m): the newest estimate predicted to k (input held)."""
        ring = self.ring
        ring.gate.stepped(k)
        self._fold()
        x = self.ukf.xs
        c0, c1 = self._c
        if not (self.nowcast and ring.newest >= 0):
            return float(c0 * x[0] + c1 * x[1])
        cached = self._now
        if cached is not None and cached[0] == ring.epoch and ring.newest <= cached[1] <= k:
            _, kc, (r, v) = cached
        else:
            kc, r, v = ring.newest, float(x[0]), float(x[1])
        du = ring.u_last - self.u0
        for _ in range(k - kc):
            r, v = self._mean_step(r, v, du)
        self._now = (ring.epoch, max(k, kc), (r, v))
        return float(c0 * r + c1 * v)


__all__ = ["ALPHA", "BETA", "GAIN_DRIFT_REL", "GAIN_DRIFT_S", "KAPPA", "Mat", "N_STATE", "PRIOR_GAIN_REL", "UKFState",
           "UKFTwin", "Vec", "robust_sqrt"]
