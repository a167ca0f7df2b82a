"""A grey-box unscented Kalman twin (filterpy): the ball and beam with its gain estimated jointly with the state.

**The model.** The plant obeys (README "Plant")::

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
  error of identification over seeds 0-29, README "System identification"); position diffuse (the first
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

**Output**: registered as ``ukf``, the now-casting variant: the newest posterior mean predicted forward to the
twin's "now" k with the input held and the gain at its estimate (the mean of a bilinear map with known u is
the map of the mean, so this is the UKF's own prediction of the mean).
"""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import scipy.linalg
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

from twinsync.impairment import Packet
from twinsync.twins import TwinContext, register
from twinsync.twins.gate import PacketGate
from twinsync.twins.kalman import ORACLE_VELOCITY_VAR, PRIOR_VELOCITY_VAR
from twinsync.twins.noise_model import NoiseFit, noise_from_model

PRIOR_GAIN_REL = 0.10  # prior standard deviation of K, relative to the identified gain (module docstring)
GAIN_DRIFT_REL = 0.20  # the random walk lets K move by this fraction of the identified gain ...
GAIN_DRIFT_S = 20.0  # ... (one standard deviation) in this many seconds

Posterior = tuple[np.ndarray, np.ndarray, float]  # (x (3,), P (3, 3), u of that sample in rad)


def robust_sqrt(M: np.ndarray) -> np.ndarray:
    """An upper factor U with U^T U = M (filterpy takes the sigma-point offsets from its rows): Cholesky, or, for
    a matrix that rounding or a hostile packet made indefinite, the symmetric part's eigenvalues clipped at 0."""
    try:
        return scipy.linalg.cholesky(M)
    except (np.linalg.LinAlgError, ValueError):
        w, V = np.linalg.eigh(0.5 * (M + M.T))
        w = np.clip(np.nan_to_num(w), 0.0, None)
        return np.sqrt(w)[:, None] * V.T


@register("ukf")
class UKFTwin:
    """The grey-box UKF twin (module docstring). ``ukf`` is the filterpy filter (x = [r, r', K]); ``gain`` the
    current gain estimate; ``noise_fit`` the derived (q, r) (honest; None for oracle); ``rejected`` the refusals
    by reason; ``refiltered`` the samples folded again after a rewind."""

    nowcast = True

    def __init__(self, ctx: TwinContext):
        A, B, C = ctx.model.physical()
        Ts = ctx.model.Ts
        K0 = ctx.model.acceleration_gain
        if not (math.isfinite(K0) and K0 != 0.0):
            raise ValueError(f"the identified model has no usable gain ({K0})")
        self.K_id = float(K0)
        self.oracle = ctx.oracle
        self.noise_fit: NoiseFit | None = None
        var_K0 = (PRIOR_GAIN_REL * K0) ** 2
        if ctx.oracle:
            assert ctx.noise is not None and ctx.r0 is not None  # TwinContext guarantees both for oracle
            q, r = ctx.noise.process_var, ctx.noise.measurement_var
            x0, P0 = np.array([ctx.r0, 0.0, K0]), np.diag([r, ORACLE_VELOCITY_VAR, var_K0])
        else:
            self.noise_fit = noise_from_model(ctx.model)
            q, r = self.noise_fit.q, self.noise_fit.r
            x0, P0 = np.array([0.0, 0.0, K0]), np.diag([r, PRIOR_VELOCITY_VAR, var_K0])
        self.q, self.r = float(q), float(r)
        self.q_K = (GAIN_DRIFT_REL * K0) ** 2 / (GAIN_DRIFT_S / Ts)  # q_K = (0.2 K_id)^2 / (20 s / Ts)
        # plain floats for the process model (called for each of the 7 sigma points every sample)
        self._a = (float(A[0, 0]), float(A[0, 1]), float(A[1, 0]), float(A[1, 1]))
        self._b = (float(B[0, 0]) / K0, float(B[1, 0]) / K0)  # input column per unit gain
        self._c = (float(C[0, 0]), float(C[0, 1]))
        points = MerweScaledSigmaPoints(3, alpha=1.0, beta=2.0, kappa=0.0, sqrt_method=robust_sqrt)
        ukf = UnscentedKalmanFilter(dim_x=3, dim_z=1, dt=Ts, hx=self._hx, fx=self._fx, points=points)
        ukf.Q = np.diag([0.0, self.q, self.q_K])
        ukf.R = np.array([[self.r]])
        ukf.x, ukf.P = x0.copy(), P0.copy()
        self.ukf = ukf
        self.x0, self.P0 = x0, P0
        self.u0 = ctx.model.u0
        self.window = ctx.settings.window
        self.gate = PacketGate(self.window)
        self.rejected: Counter[str] = self.gate.rejected
        self.refiltered = 0
        self.packets: dict[int, Packet] = {}  # accepted packets within the window (folded or not), by k
        self.posts: dict[int, Posterior] = {}  # posterior after each folded sample in the window, + one anchor
        self.head = -1  # newest accepted sample index
        self.newest = -1  # newest folded sample index (the estimate's sample)
        self.u_last = 0.0  # input applied after the newest folded sample, rad
        self.pending: list[int] = []  # accepted samples not folded yet
        self._epoch = 0  # bumped whenever the estimate changes (keys the nowcast cache)
        self._now: tuple[int, int, tuple[float, float]] | None = None  # (epoch, k, [r, r'] predicted to k)

    # ---- model -------------------------------------------------------------------------------------------
    def _fx(self, x: np.ndarray, dt: float, du: float = 0.0) -> np.ndarray:
        """One sample of the grey box: [r, r'] <- A [r, r'] + b K du, K <- K (du = u - u0, rad)."""
        a00, a01, a10, a11 = self._a
        b0, b1 = self._b
        r, v, K = float(x[0]), float(x[1]), float(x[2])
        Ku = K * du
        return np.array([a00 * r + a01 * v + b0 * Ku, a10 * r + a11 * v + b1 * Ku, K])

    def _hx(self, x: np.ndarray) -> np.ndarray:
        return np.array([self._c[0] * x[0] + self._c[1] * x[1]])

    def _mean_step(self, r: float, v: float, du: float) -> tuple[float, float]:
        a00, a01, a10, a11 = self._a
        b0, b1 = self._b
        Ku = self.gain * du
        return a00 * r + a01 * v + b0 * Ku, a10 * r + a11 * v + b1 * Ku

    @property
    def gain(self) -> float:
        """The newest estimate of the acceleration gain K, m/s^2 per rad."""
        return float(self.ukf.x[2])

    # ---- packets -----------------------------------------------------------------------------------------
    def receive(self, pkt: Packet) -> None:
        """Buffer a delivered packet for the next step (or count and drop it: see the module docstring)."""
        if not self.gate.admit(pkt):
            return
        k = pkt.k
        if self.head >= 0 and k <= self.head - self.window:
            self.gate.reject("too-old")
            return
        if k in self.packets:
            self.gate.reject("duplicate")
            return
        self.packets[k] = pkt
        self.pending.append(k)
        if k > self.head:
            self.head = k

    # ---- filtering ---------------------------------------------------------------------------------------
    def _start(self, pkt: Packet) -> None:
        ukf = self.ukf
        if self.oracle:
            ukf.x, ukf.P = self.x0.copy(), self.P0.copy()
            for _ in range(pkt.k):
                ukf.predict(du=0.0 - self.u0)
            if pkt.k == 0:  # update() uses the sigma points of a predict: draw them at the prior
                ukf.sigmas_f = ukf.points_fn.sigma_points(ukf.x, ukf.P)
            ukf.update(np.array([pkt.y]))
        else:  # the diffuse position prior's limit after the first sample: x = [y, 0, K_id]
            ukf.x = np.array([pkt.y, 0.0, self.K_id])
            ukf.P = np.diag([self.r, PRIOR_VELOCITY_VAR, self.P0[2, 2]])

    def _fold(self) -> None:
        """Fold every buffered sample from the oldest unfolded one on, in sample order (rewinding if needed)."""
        if not self.pending:
            return
        ukf = self.ukf
        j = min(self.pending)
        u_hold = self.u_last
        if j > self.newest:
            last = self.newest if self.newest >= 0 else None
            todo = sorted(self.pending)
        else:  # late: rewind to the folded sample before j and re-filter everything after it
            prev = max((s for s in self.posts if s < j), default=None)
            if prev is None:
                last = None
            else:
                x, P, u_hold = self.posts[prev]
                ukf.x, ukf.P = x.copy(), P.copy()
                last = prev
            todo = sorted(k for k in self.packets if prev is None or k > prev)
            self.refiltered += sum(1 for k in todo if k in self.posts)
        self.pending.clear()
        for k in todo:
            pkt = self.packets[k]
            if last is None:
                self._start(pkt)
            else:
                for _ in range(k - last):  # k - last - 1 lost samples, then this one: predict with u held
                    ukf.predict(du=u_hold - self.u0)
                ukf.update(np.array([pkt.y]))
            self.posts[k] = (ukf.x.copy(), ukf.P.copy(), pkt.u)
            last, u_hold = k, pkt.u
        self.newest, self.u_last = last, u_hold
        self._epoch += 1
        if len(self.posts) > 2 * self.window + 1:
            self._prune()

    def _prune(self) -> None:
        """Keep the packets and posteriors within the window and the newest posterior before it (as II)."""
        cut = self.head - self.window
        for k in [k for k in self.packets if k <= cut]:
            del self.packets[k]
        old = [k for k in self.posts if k <= cut]
        if len(old) > 1:
            anchor = max(old)
            for k in old:
                if k != anchor:
                    del self.posts[k]

    # ---- output ------------------------------------------------------------------------------------------
    def step(self, k: int) -> float:
        """Fold what arrived and return y'_k (m): the newest estimate predicted to k (input held)."""
        self.gate.stepped(k)
        self._fold()
        x = self.ukf.x
        c0, c1 = self._c
        if not (self.nowcast and self.newest >= 0):
            return float(c0 * x[0] + c1 * x[1])
        cached = self._now
        if cached is not None and cached[0] == self._epoch and self.newest <= cached[1] <= k:
            _, kc, (r, v) = cached
        else:
            kc, r, v = self.newest, float(x[0]), float(x[1])
        du = self.u_last - self.u0
        for _ in range(k - kc):
            r, v = self._mean_step(r, v, du)
        self._now = (self._epoch, max(k, kc), (r, v))
        return float(c0 * r + c1 * v)
