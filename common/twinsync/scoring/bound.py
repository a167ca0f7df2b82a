"""What a twin can achieve: three figures of the error e_k = r_k - y'_k of a twin's output against the TRUE
position r_k (and against the measured y_k), each as E|e| = sqrt(2/pi) sigma for a Gaussian error.

Notation: x = [r m, r' m/s], C = [1, 0], Ts the sample period, D = ``delay_ticks(delay_s, Ts)`` samples of
uplink delay (at tick k the twin holds the samples <= k - D), q = process_var, R = measurement_var.

(a) ``true``: the optimal predictor with the TRUE plant model and noise. The ball and beam linearised at any
    operating point (ideal servo) is r'' = K theta, K = ``plant.acceleration_gain``; under a zero-order hold it
    samples EXACTLY to the double integrator (a constant acceleration over a period: RK4 is exact too)::

        x_{k+1} = A x_k + B u_k + G w_k,   A = [[1, Ts], [0, 1]],  B = [K Ts^2/2, K Ts]^T,  G = [0, 1]^T
        y_k = C x_k + v_k,                 w_k ~ N(0, q) (added to r' once per sample),  v_k ~ N(0, R)

    The DARE gives the steady-state a-priori covariance P (Q = G q G^T); the filtered covariance is
    P_f = P - P C^T (C P C^T + R)^-1 C P and the D-step prediction (inputs known)
    P_D = A^D P_f A^D^T + sum_{i<D} A^i Q A^i^T; sigma = sqrt(C P_D C^T). Against the measured position R is
    added (D >= 1; for D = 0 the filtered residual has variance R^2 / (C P C^T + R)).

    Why it is a lower bound: a twin that receives y with a delay of D samples has at tick k at most
    y_0..y_{k-D} (and u_0..u_{k-D}); for a linear Gaussian system the conditional mean given those is the
    Kalman predictor, and no function of the data has a smaller mean square error, hence (Gaussian error)
    no smaller E|e|. Granting the twin the inputs u_{k-D+1}..u_{k-1} it has not received only lowers the
    figure. Two fine points, both quantified: (i) in closed loop those unreceived inputs are a function of the
    unreceived measurements, so a twin that knows the controller could, in principle, exploit their
    correlation with the noise; the exact optimum of such a twin (the Kalman predictor of plant + linearised
    controller, ``true_mean_abs_closed_loop``) lies below (a) by a relative amount of order |K| k_c (D Ts)^2
    (k_c ~ kd/tf ~ 5 rad/m the loop's gain on fast position changes): 0.05 % at 40 ms, 0.4 % at 100 ms for the
    defaults. (ii) The steady state assumes the filter has converged: the start-up transient from a twin's
    prior is in (c)'s ``run_mean_abs``. (iii) A bound on the expectation: one 50 s run's mean |e| scatters
    about it by ``run_sd`` (~6.5 % at the defaults: the error is correlated over ~0.5 s), so a single run can
    come out below it; ``run_sd`` sums the covariances of |e_i|, |e_j| of the steady error process.
    What the linearisation leaves out: sin(alpha) vs alpha with alpha = (d/L) theta <= 0.015 rad changes the
    acceleration by alpha^2/6 < 4e-5 (relative); the centripetal term m r alpha'^2 is zero for an ideal servo
    (servo_tau = 0; with a servo lag the plant is of 3rd order and (a) is approximate). Saturation acts on the
    input: the packets carry the applied (saturated) command, so it is a known input and leaves the error
    dynamics, and thus (a), unchanged. The beam ends are not in the model (neither in the simulator).

(b) ``identified``: (b1) the same computation on the identified model (today's figure, ``kalman_bound``): the
    model's own claim, which for a wrong model can lie far BELOW (a) (a model with a pole at z = -0.86
    claimed 0.00046 m against a true 0.0048 m). (b2) ``identified_actual``: the error that a Kalman predictor
    designed on the identified model (gain L_m from its DARE with the same Q, R; inputs known, u - u0) makes
    on the TRUE system. The true loop is closed by the local controller (linearised: no saturation), so the
    joint state s = [x, controller state, twin's a-priori estimate m, the last D-1 innovations] is linear::

        s_{k+1} = F s_k + E [w_k, v_k] + b,     e_k = H s_k + J [w_k, v_k]

    with the twin's filter m_{k+1} = A_m (m_k + L_m nu_k) + B_m (u_k - u0), nu_k = y_k - C_m m_k, and its output
    C_m (m_k - sum_{i=1}^{D-1} A_m^i L_m nu_{k-i}) (D >= 1; D = 0: C_m (m_k + L_m nu_k)). The stationary
    covariance solves the discrete Lyapunov equation Sigma = F Sigma F^T + E N E^T, the mean mu = (I - F)^-1 b
    (b from the setpoint and the model's u0; a model whose poles are off z = 1 or whose u0 is not the plant's
    is biased, and the bias is linear in the setpoint: it is taken quasi-statically at each sample of the
    run's setpoint schedule), and E|e| = E|N(H mu, H Sigma H^T + J N J^T)| averaged over the schedule. It is
    >= (a) (up to the closed-loop fine point (i) above): no linear function of the same data beats the Kalman
    predictor. Left out: loss (b2 is lossless; compare it with (a)), the large-signal start (saturation), the
    dynamic part of setpoint changes. (The loop has to be closed: open loop, the true r is an integrated random
    walk, and a model whose poles are not exactly at z = 1 has an error that grows without bound.)

(c) ``with_loss``: the expected error of the Kalman predictor (TRUE model) with intermittent observations
    (Sinopoli et al. 2004): packet k arrives with probability 1 - loss, independently. Given an arrival
    pattern gamma the error is Gaussian with the variance of the time-varying Riccati recursion::

        P_{k|k} = P_{k|k-1} - gamma_k P_{k|k-1} C^T (C P_{k|k-1} C^T + R)^-1 C P_{k|k-1},
        P_{k+1|k} = A P_{k|k} A^T + Q,      sigma_k^2 = C (A^D P_{k-D|k-D} A^D^T + sum_{i<D} A^i Q A^i^T) C^T

    so E|e_k| = sqrt(2/pi) E_gamma[sigma_k]: a Monte Carlo over patterns (seeded generator, vectorised over
    patterns), the patterns' time averages giving the standard error. (c) >= (a) (each lost sample only
    removes information) and (c) = (a) at loss 0. With a prior P0 (the twin's initial error covariance,
    assumed consistent: the initial error ~ N(0, P0)) the same recursion from P_{0|-1} = P0 gives the start-up
    transient (ticks k < D predict from the prior alone) and its mean over a run of n samples,
    ``run_mean_abs``, which is what a run's mean |e| is to be compared with.

    Loss that is not independent (Gilbert-Elliott, 4-state, outages, flapping, queue drops, corruption:
    :func:`twinsync.link.netem.independent_loss`) takes the same recursion over patterns drawn by the link core
    itself (:func:`link_bound`: fresh links on generators spawned from ``rng``), over the run from the prior, its
    steady part at t >= the settling window; :func:`pattern_bound` is the recursion on given patterns, e.g. the
    run's own (``Bounds.pattern``). The delay stays the profile's base delay D: a queue only delays a packet
    further, but jitter may bring one in earlier, so on a jittery link the figure is approximate (and says so).

The headline is :func:`ratio`: the best twin's mean |e| over (c)'s run mean (or steady figure), uncertain by
``Bounds.ratio_sd`` for one run. :func:`bounds` computes all three; :func:`bounds_for_run` takes them from a
``RunConfig``. :func:`kalman_bound` / :class:`KalmanBound` (the old API) are unchanged and give (b1).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace

import numpy as np

from twinsync.config import ControllerConfig, NoiseConfig, PlantConfig, RunConfig
from twinsync.link.netem import NetemProfile
from twinsync.sysid.model import IdentifiedModel


def solve_discrete_are(*args, **kw) -> np.ndarray:
    """``scipy.linalg.solve_discrete_are``, imported when first solved (scipy.linalg: ~0.3 s of imports a service
    that only reads the bound, e.g. from the model cache, never pays)."""
    from scipy.linalg import solve_discrete_are as solve

    return solve(*args, **kw)


def solve_discrete_lyapunov(*args, **kw) -> np.ndarray:
    """``scipy.linalg.solve_discrete_lyapunov``, imported when first solved."""
    from scipy.linalg import solve_discrete_lyapunov as solve

    return solve(*args, **kw)


SQRT_2_OVER_PI = math.sqrt(2.0 / math.pi)


# ---- the old figure (kept: its numbers are unchanged) ---------------------------------------------------
@dataclass(frozen=True)
class KalmanBound:
    delay_samples: int
    sigma_filtered: float  # m, error of the filtered estimate vs the true position
    mean_abs_filtered: float  # m
    sigma_predicted: float  # m, error of the D-step prediction vs the true position
    mean_abs_predicted: float  # m
    mean_abs_predicted_measured: float  # m, the same against the measured position

    def as_dict(self) -> dict:
        return asdict(self)


def kalman_bound(model: IdentifiedModel, process_var: float, measurement_var: float,
                 delay_samples: int) -> KalmanBound:
    """The identified model's own steady-state Kalman figure (b1): what the model claims, not a bound."""
    A, _, C = model.physical()
    Q = np.diag([0.0, process_var])
    R = np.array([[measurement_var]])
    # DARE for the filter: solve with (A^T, C^T); a tiny regularisation keeps a marginal model solvable
    P = solve_discrete_are(A.T, C.T, Q + 1e-15 * np.eye(2), R)
    S = C @ P @ C.T + R
    Pf = P - P @ C.T @ np.linalg.solve(S, C @ P)
    Pd = Pf.copy()
    for _ in range(delay_samples):
        Pd = A @ Pd @ A.T + Q
    sf = math.sqrt(float((C @ Pf @ C.T)[0, 0]))
    sd = math.sqrt(float((C @ Pd @ C.T)[0, 0]))
    k = SQRT_2_OVER_PI
    return KalmanBound(
        delay_samples=delay_samples,
        sigma_filtered=sf,
        mean_abs_filtered=k * sf,
        sigma_predicted=sd,
        mean_abs_predicted=k * sd,
        mean_abs_predicted_measured=k * math.sqrt(sd * sd + measurement_var),
    )


# ---- helpers ----------------------------------------------------------------------------------------
def true_system(plant: PlantConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A, B, C) of the ball and beam linearised and sampled exactly under a zero-order hold, x = [r, r']."""
    Ts, K = plant.Ts, plant.acceleration_gain
    A = np.array([[1.0, Ts], [0.0, 1.0]])
    B = np.array([[K * Ts * Ts / 2.0], [K * Ts]])
    return A, B, np.array([[1.0, 0.0]])


def gaussian_mean_abs(mu, sigma: float):
    """E|X| for X ~ N(mu, sigma^2) (mu a number or an array)."""
    from scipy.special import erf

    mu = np.abs(np.asarray(mu, float))
    if sigma <= 0.0:
        out = mu
    else:
        z = mu / sigma
        out = sigma * SQRT_2_OVER_PI * np.exp(-0.5 * z * z) + mu * erf(z / math.sqrt(2.0))
    return float(out) if out.ndim == 0 else out


def _filter_dare(A: np.ndarray, C: np.ndarray, Q: np.ndarray, R: float) -> np.ndarray:
    """Steady-state a-priori covariance of the Kalman filter (tiny regularisation for marginal systems)."""
    n = A.shape[0]
    return solve_discrete_are(A.T, C.T, Q + 1e-15 * np.eye(n), np.array([[R]]))


def _posterior(P: np.ndarray, C: np.ndarray, R: float) -> np.ndarray:
    S = float((C @ P @ C.T)[0, 0]) + R
    PC = P @ C.T
    return P - PC @ PC.T / S


def _noise_over(A: np.ndarray, Q: np.ndarray, n: int) -> np.ndarray:
    """sum_{i<n} A^i Q A^i^T: the process noise accumulated over n steps."""
    out = np.zeros_like(Q)
    Ai = np.eye(A.shape[0])
    for _ in range(n):
        out += Ai @ Q @ Ai.T
        Ai = A @ Ai
    return out


def _prediction_figure(A: np.ndarray, C: np.ndarray, Q: np.ndarray, R: float, D: int) -> KalmanBound:
    """The steady-state filtered / D-step-predicted figure of a model (measured: exact also for D = 0)."""
    P = _filter_dare(A, C, Q, R)
    Pf = _posterior(P, C, R)
    AD = np.linalg.matrix_power(A, D)
    Pd = AD @ Pf @ AD.T + _noise_over(A, Q, D)
    sf = math.sqrt(float((C @ Pf @ C.T)[0, 0]))
    sd = math.sqrt(float((C @ Pd @ C.T)[0, 0]))
    var_meas = R * R / (float((C @ P @ C.T)[0, 0]) + R) if D == 0 else sd * sd + R
    return KalmanBound(delay_samples=D, sigma_filtered=sf, mean_abs_filtered=SQRT_2_OVER_PI * sf,
                       sigma_predicted=sd, mean_abs_predicted=SQRT_2_OVER_PI * sd,
                       mean_abs_predicted_measured=SQRT_2_OVER_PI * math.sqrt(var_meas))


# ---- the local controller, linearised ------------------------------------------------------------------
@dataclass(frozen=True)
class LinearController:
    """The local controller without saturation (conditional integration inactive) as a state space::

        u_k = Cc c_k + Dc y_k + Ec s_k,    c_{k+1} = Ac c_k + Bc y_k + Fc s_k      (s_k the setpoint, m)

    It mirrors ``twinsync.plant.controller`` (tests check it sample by sample)."""

    Ac: np.ndarray
    Bc: np.ndarray  # (nc,)
    Cc: np.ndarray  # (nc,)
    Dc: float
    Ec: float
    Fc: np.ndarray  # (nc,)

    @property
    def n(self) -> int:
        return self.Ac.shape[0]

    def initial_state(self, y0: float) -> np.ndarray:
        """The state the controller starts in when its first measurement is ``y0``."""
        return np.array([0.0, 0.0, y0]) if self.n == 3 else np.array([y0])


def linear_controller(controller: ControllerConfig, plant: PlantConfig) -> LinearController:
    """The local controller of ``plant`` (its sample period and the sign of its gain), linearised."""
    return linear_controller_for(controller, plant.Ts, math.copysign(1.0, plant.acceleration_gain))


def linear_controller_for(controller: ControllerConfig, Ts: float, sign: float) -> LinearController:
    """The local controller linearised at sample period ``Ts`` (s) for a plant whose gain has the sign ``sign``."""
    c = controller
    if c.structure == "pid":  # state [integral, filtered -dy/dt, y_prev]
        a = c.tf / (c.tf + Ts)
        g = (1.0 - a) / Ts
        return LinearController(
            Ac=np.array([[1.0, 0.0, 0.0], [0.0, a, g], [0.0, 0.0, 0.0]]),
            Bc=np.array([-Ts, -g, 1.0]),
            Cc=sign * np.array([c.ki, c.kd * a, c.kd * g]),
            Dc=sign * (-c.kp - c.kd * g),
            Ec=sign * c.kp,
            Fc=np.array([Ts, 0.0, 0.0]),
        )
    if c.structure == "pd-filtered":  # state [y_f previous]
        a = c.filter_tau / (c.filter_tau + Ts)
        h = c.kp + c.kd / Ts
        return LinearController(
            Ac=np.array([[a]]), Bc=np.array([1.0 - a]), Cc=sign * np.array([-h * a + c.kd / Ts]),
            Dc=sign * (-h * (1.0 - a)), Ec=sign * c.kp, Fc=np.array([0.0]),
        )
    raise ValueError(f"no linear form for controller structure {c.structure!r}")


def _closed_loop(A: np.ndarray, B: np.ndarray, C: np.ndarray, lc: LinearController):
    """Plant + controller: z = [x, c], z' = F z + E [w, v] + Bs s, y = H z + v."""
    b = B[:, 0]
    nx, nc = A.shape[0], lc.n
    F = np.zeros((nx + nc, nx + nc))
    F[:nx, :nx] = A + lc.Dc * np.outer(b, C[0])
    F[:nx, nx:] = np.outer(b, lc.Cc)
    F[nx:, :nx] = np.outer(lc.Bc, C[0])
    F[nx:, nx:] = lc.Ac
    E = np.zeros((nx + nc, 2))
    E[:nx, 0] = [0.0, 1.0]
    E[:nx, 1] = b * lc.Dc
    E[nx:, 1] = lc.Bc
    H = np.r_[C[0], np.zeros(nc)][None, :]
    Bs = np.r_[b * lc.Ec, lc.Fc]
    return F, E, H, Bs


def _closed_loop_optimum(A, B, C, lc: LinearController, q: float, R: float, D: int) -> float:
    """sigma of the exact optimal predictor of r_k from y_0..y_{k-D} for a twin that knows the plant, the noise
    and the (linearised) controller: the Kalman predictor of the closed loop (its process noise includes the
    fed-back measurement noise, hence correlated with it)."""
    F, E, H, _ = _closed_loop(A, B, C, lc)
    N = np.diag([q, R])
    W = E @ N @ E.T
    S = (E @ N)[:, 1:2]  # cross-covariance of the process noise with v_k
    n = F.shape[0]
    P = solve_discrete_are(F.T, H.T, W + 1e-15 * np.eye(n), np.array([[R]]), s=S)  # one-step predictor
    if D == 0:
        Pd = _posterior(P, H, R)
    else:
        FD = np.linalg.matrix_power(F, D - 1)
        Pd = FD @ P @ FD.T + _noise_over(F, W, D - 1)
    return math.sqrt(max(float((H @ Pd @ H.T)[0, 0]), 0.0))


def _joint(truth: tuple[np.ndarray, np.ndarray, np.ndarray], model: IdentifiedModel, lc: LinearController,
           design_q: float, design_R: float, D: int):
    """The closed loop of the plant ``truth`` = (A, B, C) (physical basis, velocity noise w, measurement noise v)
    and a Kalman predictor designed on ``model``: (F, E, b, bs, e_row, e_J) with s' = F s + E [w, v] + b +
    bs * setpoint and e = r - y' = e_row s + e_J [w, v] (see the module doc)."""
    A, B, C = truth
    Am, Bm, Cm = model.physical()
    Pm = _filter_dare(Am, Cm, np.diag([0.0, design_q]), design_R)
    Lm = (Pm @ Cm.T)[:, 0] / (float((Cm @ Pm @ Cm.T)[0, 0]) + design_R)
    F0, E0, _, Bs0 = _closed_loop(A, B, C, lc)
    nz, nh = F0.shape[0], max(D - 1, 0)
    iz, im = slice(0, nz), slice(nz, nz + 2)  # then the innovations nu_{k-1} .. nu_{k-D+1}
    n = nz + 2 + nh
    cm, bm = Cm[0], Bm[:, 0]
    # rows of the signals in terms of the state (and [w, v])
    y_row = np.zeros(n)
    y_row[:2] = C[0]
    nu_row = y_row.copy()
    nu_row[im] = -cm
    u_row = np.zeros(n)
    u_row[:2] = lc.Dc * C[0]
    u_row[2:nz] = lc.Cc
    F = np.zeros((n, n))
    E = np.zeros((n, 2))
    b = np.zeros(n)
    bs = np.zeros(n)  # the constant input per m of setpoint
    F[iz, iz], E[iz], bs[iz] = F0, E0, Bs0
    # m' = Am m + Am Lm nu + Bm (u - u0)
    AL = Am @ Lm
    F[im] = np.outer(AL, nu_row) + np.outer(bm, u_row)
    F[im, im] += Am
    E[im, 1] = AL + bm * lc.Dc
    bs[im] = bm * lc.Ec
    b[im] = -bm * model.u0
    if nh:
        F[nz + 2] = nu_row
        E[nz + 2, 1] = 1.0
        for i in range(1, nh):
            F[nz + 2 + i, nz + 2 + i - 1] = 1.0
    # the twin's output and the error e = r - y'
    out = np.zeros(n)
    J = np.zeros(2)
    if D == 0:
        out[im] = cm
        out += (cm @ Lm) * nu_row
        J[1] = cm @ Lm
    else:
        out[im] = cm
        Ai = Am.copy()
        for i in range(nh):
            out[nz + 2 + i] = -(cm @ Ai @ Lm)
            Ai = Am @ Ai
    return F, E, b, bs, y_row - out, -J


def mismatched(truth: tuple[np.ndarray, np.ndarray, np.ndarray], model: IdentifiedModel, lc: LinearController,
               q: float, R: float, design_q: float, design_R: float, D: int,
               ) -> tuple[float, float, float, float] | None:
    """(sigma m, bias m at setpoint 0, bias per m of setpoint, sigma vs measured m) of a Kalman predictor designed
    on ``model`` (with ``design_q``, ``design_R``) on the closed loop of the plant ``truth`` = (A, B, C) with velocity
    noise ``q`` and measurement noise ``R``; None if the joint system is not stable (no stationary error)."""
    F, E, b, bs, e_row, e_J = _joint(truth, model, lc, design_q, design_R, D)
    n = F.shape[0]
    if np.max(np.abs(np.linalg.eigvals(F))) >= 1.0 - 1e-12:
        return None
    N = np.diag([q, R])
    Sigma = solve_discrete_lyapunov(F, E @ N @ E.T)
    mu0, mu1 = e_row @ np.linalg.solve(np.eye(n) - F, np.column_stack([b, bs]))
    var = float(e_row @ Sigma @ e_row + e_J @ N @ e_J)
    e_J_meas = e_J + np.array([0.0, 1.0])
    var_meas = float(e_row @ Sigma @ e_row + e_J_meas @ N @ e_J_meas)
    return math.sqrt(max(var, 0.0)), float(mu0), float(mu1), math.sqrt(max(var_meas, 0.0))


def exact_model(plant: PlantConfig) -> IdentifiedModel:
    """The true linearised plant as an ARMAX model: A(q) = (1 - q^-1)^2, B(q) = K Ts^2/2 (q^-1 + q^-2)."""
    b = plant.acceleration_gain * plant.Ts**2 / 2.0
    return IdentifiedModel(Ts=plant.Ts, a=(-2.0, 1.0), b=(b, b), c=(0.0, 0.0), noise_var=0.0, method="exact")


def _run_sd(plant: PlantConfig, lc: LinearController, q: float, R: float, D: int, n: int) -> float:
    """The standard deviation of ONE run's mean |e| over n samples for the optimal predictor (a) in its steady
    state: from the error's autocovariance gamma_tau (the joint system with the true model), the covariance
    of |e_i|, |e_j| for zero-mean Gaussians, (2 gamma_0 / pi) (sqrt(1 - rho^2) + rho asin(rho) - 1), summed."""
    F, E, _, _, e_row, e_J = _joint(true_system(plant), exact_model(plant), lc, q, R, D)
    N = np.diag([q, R])
    Sigma = solve_discrete_lyapunov(F, E @ N @ E.T)
    g0 = float(e_row @ Sigma @ e_row + e_J @ N @ e_J)
    # Cov(e_{k+tau}, e_k) = e_row F^tau Sigma e_row^T + e_row F^(tau-1) E N e_J^T, for tau = 0 .. T-1 by doubling
    # blocks of powers (T grows until the correlation has died out, or reaches n)
    X = np.column_stack([Sigma @ e_row, E @ N @ e_J])[:, :, None]  # (state, 2, lags)
    Fp = F
    while True:
        X = np.concatenate([X, np.einsum("ij,jkl->ikl", Fp, X)], axis=2)
        T = X.shape[2]
        tail = np.abs(e_row @ X[:, 0, T // 2:]) / g0
        if T >= n or float(tail.max()) < 1e-7:
            break
        Fp = Fp @ Fp
    T = min(T, n)
    lags = e_row @ X[:, 0, 1:T] + e_row @ X[:, 1, : T - 1]  # tau = 1 .. T-1
    rho = np.clip(lags / g0, -1.0, 1.0)
    tau = np.arange(1, T)
    c = 2.0 * g0 / math.pi
    var = c * (math.pi / 2.0 - 1.0)  # the lag-0 term: Var|e| = gamma_0 (1 - 2/pi)
    var += float(np.sum(2.0 * (1.0 - tau / n) * c * (np.sqrt(1.0 - rho * rho) + rho * np.arcsin(rho) - 1.0)))
    return math.sqrt(max(var, 0.0) / n)


# ---- (c): intermittent observations ------------------------------------------------------------------
def _riccati_patterns(A: np.ndarray, q: float, R: float, D: int, P0: np.ndarray, arrived: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised over patterns: sigma of the twin's output vs the true and vs the measured position at ticks
    k = D .. D + steps - 1 (arrived: (steps, patterns) bool, sample j = k - D's fate), from P_{0|-1} = P0.
    A is the double integrator [[1, Ts], [0, 1]], Q = diag(0, q)."""
    steps, M = arrived.shape
    T = float(A[0, 1])
    gam = arrived.astype(float)
    f11, f12, f22 = (np.empty((steps, M)) for _ in range(3))
    s_prior = np.empty((steps, M))  # C P_{j|j-1} C^T + R
    p11 = np.full(M, P0[0, 0])
    p12 = np.full(M, P0[0, 1])
    p22 = np.full(M, P0[1, 1])
    tmp = np.empty(M)
    for j in range(steps):
        S = np.add(p11, R, out=s_prior[j])
        g = np.divide(gam[j], S, out=tmp)  # gamma / S
        F11, F12, F22 = f11[j], f12[j], f22[j]
        np.multiply(p12, g, out=F22)
        np.multiply(F22, p12, out=F22)
        np.subtract(p22, F22, out=F22)  # p22 - gamma p12^2 / S
        np.multiply(p11, g, out=g)  # gamma p11 / S
        np.multiply(p12, g, out=F12)
        np.subtract(p12, F12, out=F12)
        np.multiply(p11, g, out=F11)
        np.subtract(p11, F11, out=F11)
        # predict: P = A F A^T + Q
        p22 = F22 + q
        p12 = F12 + T * F22
        p11 = F11 + 2.0 * T * F12 + T * T * F22
    AD = np.linalg.matrix_power(A, D)
    (d11, d12), _ = AD
    QD = _noise_over(A, np.diag([0.0, q]), D)
    var = d11 * d11 * f11 + 2.0 * d11 * d12 * f12 + d12 * d12 * f22 + QD[0, 0]
    if D == 0:  # the filtered residual y_k - C x_{k|k} of a received sample has variance R^2 / S
        var_meas = np.where(arrived, R * R / s_prior, var + R)
    else:
        var_meas = var + R
    return np.sqrt(var), np.sqrt(var_meas)


def _prior_only(A: np.ndarray, q: float, R: float, P0: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """sigma (true, measured) at ticks 0..n-1 before any sample has arrived: the prior propagated."""
    Q = np.diag([0.0, q])
    out, P = np.empty(n), P0.copy()
    for k in range(n):
        out[k] = P[0, 0]
        P = A @ P @ A.T + Q
    return np.sqrt(out), np.sqrt(out + R)


@dataclass(frozen=True)
class Transient:
    """(c) from a twin's prior: the expected mean |e| at ticks 0, 1, ... (every sample of the first
    ``len(mean_abs)`` ticks, vs the true position), and over a run of ``n_samples`` samples."""

    P0: tuple[tuple[float, float], tuple[float, float]]
    Ts: float
    mean_abs: tuple[float, ...]  # m, E|e_k| for k = 0 .. (the transient and a margin)
    settle_s: float  # s, first time after which E|e_k| stays within 1 % of the steady figure
    n_samples: int
    run_mean_abs: float  # m, mean over k < n_samples of E|e_k| (vs true)
    run_mean_abs_se: float  # m, its Monte Carlo standard error
    run_mean_abs_measured: float  # m, the same vs the measured position

    def curve(self) -> tuple[np.ndarray, np.ndarray]:
        """(t s, E|e| m) of the transient, for a plot."""
        e = np.asarray(self.mean_abs)
        return np.arange(len(e)) * self.Ts, e


@dataclass(frozen=True)
class LossBound:
    """(c): the Kalman predictor (true model) with Bernoulli loss, expected E|e| in the steady regime."""

    loss: float
    mean_abs: float  # m, sqrt(2/pi) E[sigma_k]
    mean_abs_se: float  # m, Monte Carlo standard error
    rms: float  # m, sqrt(E[sigma_k^2])
    mean_abs_measured: float  # m, vs the measured position
    patterns: int
    steps: int  # ticks averaged per pattern
    transient: Transient | None = None

    @property
    def rel_se(self) -> float:
        return self.mean_abs_se / self.mean_abs if self.mean_abs > 0 else 0.0


def _transient_length(A: np.ndarray, q: float, R: float, P0: np.ndarray, cap: int) -> int:
    """Samples until the lossless Riccati from P0 has merged with the steady state (within 1e-4 in sigma)."""
    P_inf = _filter_dare(A, np.array([[1.0, 0.0]]), np.diag([0.0, q]), R)
    target = math.sqrt(P_inf[0, 0])
    P = P0.copy()
    Q = np.diag([0.0, q])
    for j in range(cap):
        if abs(math.sqrt(P[0, 0]) - target) <= 1e-4 * target and np.allclose(P, P_inf, rtol=1e-3, atol=0):
            return j
        S = P[0, 0] + R
        P = A @ (P - np.outer(P[:, 0], P[0, :]) / S) @ A.T + Q
    return cap


def loss_bound(plant: PlantConfig, noise: NoiseConfig, D: int, loss: float, rng: np.random.Generator,
               n_samples: int | None = None, prior_P0: np.ndarray | None = None, *, patterns: int = 256,
               steps: int = 300, burn_in: int = 200, target_rel_se: float = 0.002,
               max_patterns: int = 4096) -> LossBound:
    """(c), with the transient from ``prior_P0`` over ``n_samples`` if both are given (see the module doc).

    The steady figure averages ``steps`` ticks per pattern after the transient (or ``burn_in`` ticks from the
    lossless steady state); patterns double until the relative standard error is <= ``target_rel_se``."""
    A, _, _ = true_system(plant)
    q, R = noise.process_var, noise.measurement_var
    Q = np.diag([0.0, q])
    C = np.array([[1.0, 0.0]])
    if prior_P0 is not None:
        P0 = np.asarray(prior_P0, float).reshape(2, 2)
        # samples before the steady window: twice the lossless transient (loss lengthens it), at least burn_in
        lead = max(2 * _transient_length(A, q, R, P0, 100_000), burn_in)
    else:
        P0 = _filter_dare(A, C, Q, R)
        lead = burn_in
    k = SQRT_2_OVER_PI
    sig = sig_m = None
    M = patterns
    while True:
        arrived = rng.random((lead + steps, M)) >= loss
        s, sm = _riccati_patterns(A, q, R, D, P0, arrived)
        sig = s if sig is None else np.concatenate([sig, s], axis=1)
        sig_m = sm if sig_m is None else np.concatenate([sig_m, sm], axis=1)
        per = k * sig[lead:].mean(axis=0)
        mean = float(per.mean())
        se = float(per.std(ddof=1) / math.sqrt(per.size)) if per.size > 1 else 0.0
        if se <= target_rel_se * mean or sig.shape[1] >= max_patterns:
            break
        M = sig.shape[1]  # double
    steady = LossBound(loss=loss, mean_abs=mean, mean_abs_se=se, rms=float(np.sqrt(np.mean(sig[lead:] ** 2))),
                       mean_abs_measured=float(k * sig_m[lead:].mean()), patterns=sig.shape[1], steps=steps)
    if prior_P0 is None or n_samples is None:
        return steady
    # the transient: ticks 0..D-1 from the prior alone, then the patterns' recursion from P0
    pre, pre_m = _prior_only(A, q, R, P0, D)
    curve = np.r_[k * pre, k * sig.mean(axis=1)]  # E|e_k|, k = 0 .. D + lead + steps - 1
    steady_p = k * sig[lead:].mean(axis=0)  # per pattern
    steady_pm = k * sig_m[lead:].mean(axis=0)
    n = int(n_samples)
    head = min(n, D + lead)  # ticks of the transient inside the run
    pre_sum = float(k * pre[: min(n, D)].sum())
    pre_sum_m = float(k * pre_m[: min(n, D)].sum())
    nt = max(head - D, 0)  # recursion ticks inside the run's transient part
    tail = n - head
    per_p = (pre_sum + k * sig[:nt].sum(axis=0) + tail * steady_p) / n
    per_pm = (pre_sum_m + k * sig_m[:nt].sum(axis=0) + tail * steady_pm) / n
    within = np.abs(curve - mean) <= 0.01 * mean
    outside = np.flatnonzero(~within[: D + lead])
    settle = (int(outside[-1]) + 1) * plant.Ts if len(outside) else 0.0
    tr = Transient(
        P0=((float(P0[0, 0]), float(P0[0, 1])), (float(P0[1, 0]), float(P0[1, 1]))), Ts=plant.Ts,
        mean_abs=tuple(float(x) for x in curve[: D + lead]), settle_s=settle, n_samples=n,
        run_mean_abs=float(per_p.mean()),
        run_mean_abs_se=float(per_p.std(ddof=1) / math.sqrt(per_p.size)) if per_p.size > 1 else 0.0,
        run_mean_abs_measured=float(per_pm.mean()),
    )
    return replace(steady, transient=tr)


@dataclass(frozen=True)
class PatternBound:
    """(c) on arrival patterns (sample j arrived or not; the delay fixed at D samples): the Riccati recursion with
    the arrival indicator from the twin's prior, E|e_k| = sqrt(2/pi) sigma_k averaged over the run and over its
    steady part (t >= ``settle_s``), and over the patterns: a Monte Carlo over the link's own loss process
    (:func:`link_bound`) or one run's actual pattern (``patterns`` = 1, standard errors 0)."""

    patterns: int
    loss: float  # fraction of the samples that did not arrive
    settle_s: float  # s
    run_mean_abs: float  # m, over k < n
    run_mean_abs_se: float  # m, Monte Carlo standard error
    steady_mean_abs: float | None  # m, over t >= settle_s (None: the run is not that long)
    steady_mean_abs_se: float | None  # m


def _on_patterns(plant: PlantConfig, noise: NoiseConfig, D: int, P0: np.ndarray, arrived: np.ndarray,
                 settle_s: float) -> tuple[np.ndarray, np.ndarray | None]:
    """Per pattern of ``arrived`` ((n, patterns) bool), the run's and the steady part's mean E|e_k| (m)."""
    A, _, _ = true_system(plant)
    q, R = noise.process_var, noise.measurement_var
    n, M = arrived.shape
    pre, _ = _prior_only(A, q, R, P0, min(D, n))
    sig, _ = _riccati_patterns(A, q, R, D, P0, arrived[: max(n - D, 0)])
    e = SQRT_2_OVER_PI * np.vstack([np.repeat(pre[:, None], M, axis=1), sig])
    steady = np.arange(n) * plant.Ts >= settle_s  # as twinsync.scoring.metrics takes the steady part
    return e.mean(axis=0), e[steady].mean(axis=0) if steady.any() else None


def _se(x: np.ndarray) -> float:
    return float(x.std(ddof=1) / math.sqrt(x.size)) if x.size > 1 else 0.0


def pattern_bound(plant: PlantConfig, noise: NoiseConfig, D: int, P0: np.ndarray, arrived: np.ndarray,
                  settle_s: float) -> PatternBound:
    """(c) on the arrival patterns ``arrived`` ((n,) or (n, patterns) bool, sample j's fate), from the prior ``P0``."""
    arrived = np.asarray(arrived, bool).reshape(len(arrived), -1)
    run, steady = _on_patterns(plant, noise, D, np.asarray(P0, float).reshape(2, 2), arrived, settle_s)
    used = arrived[: max(len(arrived) - D, 1)]  # the samples due within the run
    return PatternBound(patterns=arrived.shape[1], loss=float(1.0 - used.mean()), settle_s=float(settle_s),
                        run_mean_abs=float(run.mean()), run_mean_abs_se=_se(run),
                        steady_mean_abs=None if steady is None else float(steady.mean()),
                        steady_mean_abs_se=None if steady is None else _se(steady))


def link_bound(plant: PlantConfig, noise: NoiseConfig, D: int, profile: NetemProfile, rng: np.random.Generator, n: int,
               P0: np.ndarray, settle_s: float, *, patterns: int = 32, target_rel_se: float = 0.005,
               max_patterns: int = 512) -> PatternBound:
    """(c) for the link ``profile`` (a :class:`~twinsync.link.netem.NetemProfile`) over a run of ``n`` samples: a
    Monte Carlo over the link's own loss process (:func:`twinsync.link.schedule.arrivals`, generators spawned
    from ``rng``), patterns doubling until the steady figure's (else the run's) relative standard error is
    <= ``target_rel_se`` or ``max_patterns`` are drawn."""
    from twinsync.link.schedule import arrivals

    got = np.zeros((n, 0), bool)
    M = patterns
    while True:
        got = np.concatenate([got, arrivals(profile, n, plant.Ts, rng, M)], axis=1)
        b = pattern_bound(plant, noise, D, P0, got, settle_s)
        mean, se = ((b.run_mean_abs, b.run_mean_abs_se) if b.steady_mean_abs is None
                    else (b.steady_mean_abs, b.steady_mean_abs_se))
        if se <= target_rel_se * mean or got.shape[1] >= max_patterns:
            return b
        M = got.shape[1]


# ---- the three figures together -------------------------------------------------------------------------
@dataclass(frozen=True)
class TrueBound:
    """(a): the optimal predictor with the true model (steady state)."""

    kalman: KalmanBound  # the Kalman predictor, inputs known
    sigma_closed_loop: float  # m, the exact optimum of a twin that also knows the (linearised) controller

    @property
    def mean_abs(self) -> float:
        return self.kalman.mean_abs_predicted


@dataclass(frozen=True)
class IdentifiedBound:
    """(b): the identified model's own figure (b1) and what its Kalman predictor makes on the true system (b2)."""

    claimed: KalmanBound  # b1: today's figure (kalman_bound)
    actual_sigma: float | None  # m, b2: the random part; None if the joint system is unstable
    actual_bias: float | None  # m, its constant part at the mean setpoint (model offset u0, poles off z = 1)
    actual_bias_max: float | None  # m, the largest |bias| over the setpoints
    actual_mean_abs: float | None  # m, E|N(bias, sigma^2)|, averaged over the setpoints
    actual_mean_abs_measured: float | None  # m


@dataclass(frozen=True)
class Bounds:
    """The three figures (a) ``true``, (b) ``identified`` (None without a model), (c) ``with_loss``."""

    delay_s: float
    delay_samples: int
    loss: float
    true: TrueBound
    identified: IdentifiedBound | None
    with_loss: LossBound
    # m, the sampling spread (standard deviation) of ONE run's mean |e| over n_samples for a twin at (a) in its
    # steady state: a run's ratio is uncertain by about run_sd / headline (None without n_samples)
    run_sd: float | None = None
    # (c) by Monte Carlo over the link's own loss process (None: the loss is independent, (c) above is exact), and
    # on the run's actual arrival pattern (None without a prior and a run length)
    link_mc: PatternBound | None = None
    pattern: PatternBound | None = None

    @property
    def headline(self) -> float:
        """The figure to compare a run's mean |e| with: (c) over the run (with the start-up transient) when a
        prior and a run length were given -- the link's Monte Carlo where its loss is not independent --, else
        (c)'s steady figure."""
        if self.link_mc is not None:
            return self.link_mc.run_mean_abs
        t = self.with_loss.transient
        return t.run_mean_abs if t is not None else self.with_loss.mean_abs

    def ratio(self, mean_abs: float) -> float:
        """A twin's mean |e| (vs the true position) over :attr:`headline` (1 = as good as possible)."""
        return mean_abs / self.headline

    @property
    def ratio_sd(self) -> float | None:
        """The sampling spread of one run's ratio (a twin at the bound scatters by this about 1)."""
        return None if self.run_sd is None else self.run_sd / self.headline

    def as_dict(self) -> dict:
        """Flat and JSON-ready: every value a number (so per-key means over seeds work). The old keys of
        :class:`KalmanBound` keep their old values (the identified model's claim; without a model, the true
        model's figure); the new ones are prefixed ``true_``, ``identified_``, ``with_loss_``, ``run_``."""
        a, c = self.true.kalman, self.with_loss
        old = self.identified.claimed if self.identified is not None else a
        d: dict = {k: v for k, v in old.as_dict().items()}
        d.update({
            "delay_s": self.delay_s,
            "loss": self.loss,
            "true_sigma_filtered": a.sigma_filtered,
            "true_mean_abs_filtered": a.mean_abs_filtered,
            "true_sigma_predicted": a.sigma_predicted,
            "true_mean_abs_predicted": a.mean_abs_predicted,
            "true_mean_abs_predicted_measured": a.mean_abs_predicted_measured,
            "true_mean_abs_closed_loop": SQRT_2_OVER_PI * self.true.sigma_closed_loop,
        })
        b = self.identified
        if b is not None:
            d["identified_mean_abs_predicted"] = b.claimed.mean_abs_predicted
            if b.actual_mean_abs is not None:
                d.update({"identified_actual_sigma": b.actual_sigma, "identified_actual_bias": b.actual_bias,
                          "identified_actual_bias_max": b.actual_bias_max,
                          "identified_actual_mean_abs": b.actual_mean_abs,
                          "identified_actual_mean_abs_measured": b.actual_mean_abs_measured})
        d.update({
            "with_loss_mean_abs": c.mean_abs,
            "with_loss_mean_abs_se": c.mean_abs_se,
            "with_loss_rms": c.rms,
            "with_loss_mean_abs_measured": c.mean_abs_measured,
            "with_loss_patterns": c.patterns,
            "with_loss_steps": c.steps,
        })
        if self.run_sd is not None:
            d["run_sd"] = self.run_sd
        t = c.transient
        if t is not None:
            d.update({
                "run_n_samples": t.n_samples,
                "run_mean_abs": t.run_mean_abs,
                "run_mean_abs_se": t.run_mean_abs_se,
                "run_mean_abs_measured": t.run_mean_abs_measured,
                "run_settle_s": t.settle_s,
                "run_P0_r": t.P0[0][0],
                "run_P0_v": t.P0[1][1],
            })
        for prefix, pb in (("link_mc_", self.link_mc), ("pattern_", self.pattern)):
            if pb is not None:
                d.update({f"{prefix}{k}": v for k, v in asdict(pb).items() if v is not None})
        return d


def bounds(plant: PlantConfig, noise: NoiseConfig, delay_s: float, loss: float, model: IdentifiedModel | None,
           rng: np.random.Generator, n_samples: int | None = None, prior_P0: np.ndarray | None = None, *,
           controller: ControllerConfig | None = None, setpoint: float | Sequence[float] | np.ndarray = 0.0,
           design_noise: NoiseConfig | None = None, patterns: int = 256, link: NetemProfile | None = None,
           arrived: np.ndarray | None = None, settle_s: float | None = None) -> Bounds:
    """The three figures for a plant, its noise, the uplink (delay s, loss probability) and, for (b), the
    identified ``model``. ``rng`` drives (c)'s Monte Carlo; with ``n_samples`` and ``prior_P0`` (the twin's
    initial error covariance in [r, r']) (c) also gives the start-up transient and the run's mean.
    ``controller`` (default: the project's default) closes the true loop for (b2) and the closed-loop optimum;
    ``setpoint`` (m) is (b2)'s operating point: a number, or the run's setpoint at every sample (the bias,
    linear in the setpoint, is then taken quasi-statically at each and E|e| averaged); ``design_noise`` the Q,
    R the twin's filter is designed with (default: ``noise``). With ``n_samples`` and ``prior_P0``: ``link`` (a
    :class:`~twinsync.link.netem.NetemProfile`) whose loss is not independent adds (c) by Monte Carlo over its
    loss process (:func:`link_bound`), ``arrived`` (bool per sample) (c) on that pattern; their steady part is
    t >= ``settle_s`` (default :data:`~twinsync.scoring.metrics.SETTLE_WINDOW_S`)."""
    from twinsync.link.impairment import delay_ticks
    from twinsync.link.netem import independent_loss
    from twinsync.scoring.metrics import SETTLE_WINDOW_S

    D = delay_ticks(delay_s, plant.Ts)
    q, R = noise.process_var, noise.measurement_var
    A, B, C = true_system(plant)
    lc = linear_controller(controller or ControllerConfig(), plant)
    a = TrueBound(kalman=_prediction_figure(A, C, np.diag([0.0, q]), R, D),
                  sigma_closed_loop=_closed_loop_optimum(A, B, C, lc, q, R, D))
    ident = None
    if model is not None:
        dn = design_noise or noise
        claimed = kalman_bound(model, dn.process_var, dn.measurement_var, D)
        mm = mismatched(true_system(plant), model, lc, q, R, dn.process_var, dn.measurement_var, D)
        if mm is None:
            ident = IdentifiedBound(claimed, None, None, None, None, None)
        else:
            s, mu0, mu1, sm = mm
            sp = np.atleast_1d(np.asarray(setpoint, float))
            mu = mu0 + mu1 * sp
            ident = IdentifiedBound(claimed, s, mu0 + mu1 * float(sp.mean()), float(np.max(np.abs(mu))),
                                    float(np.mean(gaussian_mean_abs(mu, s))),
                                    float(np.mean(gaussian_mean_abs(mu, sm))))
    c = loss_bound(plant, noise, D, loss, rng, n_samples, prior_P0, patterns=patterns)
    run_sd = _run_sd(plant, lc, q, R, D, int(n_samples)) if n_samples else None
    mc = pat = None
    if n_samples and prior_P0 is not None:
        settle = SETTLE_WINDOW_S if settle_s is None else settle_s
        if link is not None and not independent_loss(link):
            mc = link_bound(plant, noise, D, link, rng, int(n_samples), prior_P0, settle)
        if arrived is not None:
            pat = pattern_bound(plant, noise, D, prior_P0, arrived, settle)
    return Bounds(delay_s=float(delay_s), delay_samples=D, loss=float(loss), true=a, identified=ident, with_loss=c,
                  run_sd=run_sd, link_mc=mc, pattern=pat)


def bounds_for_run(cfg: RunConfig, model: IdentifiedModel | None, n_samples: int | None = None,
                   prior_P0: np.ndarray | None = None) -> Bounds:
    """:func:`bounds` for a run configuration: its plant, noise, uplink delay and loss, local controller and
    setpoint schedule (over ``n_samples``, default the scenario's length); (c)'s generator is the run seed's
    stream ``bound``, so the figures are reproducible. ``prior_P0``: the twin's initial error covariance in
    [r, r'] for the start-up transient (None: steady figures only); with it, (c) on the run's actual arrival
    pattern (the link's fates on the run seed, :func:`twinsync.link.schedule.schedule`: those the run saw unless
    the link was changed during it) and, for loss that is not independent, the link's Monte Carlo."""
    from twinsync.link.schedule import schedule
    from twinsync.seeds import rng_for

    n = cfg.n_samples if n_samples is None else int(n_samples)
    sp = cfg.scenario.setpoints(cfg.plant.Ts)[:n]
    net = cfg.network
    arrived = None
    if prior_P0 is not None:
        arrived = np.zeros(n, bool)
        arrived[schedule(cfg, np.arange(n) * cfg.plant.Ts).k] = True
    return bounds(cfg.plant, cfg.noise, net.mean_delay_s, net.loss_rate, model, rng_for(cfg.seed, "bound"),
                  n_samples=n, prior_P0=prior_P0, controller=cfg.controller,
                  setpoint=sp if len(sp) else 0.0, link=net.link(), arrived=arrived)


def ratio(best_mean_abs: float, b: Bounds) -> float:
    """The headline: the best twin's mean |e| (vs the true position) over (c) (:attr:`Bounds.headline`)."""
    return b.ratio(best_mean_abs)


def best_twin(architectures: dict[str, dict], key: str = "mean_abs_error_true") -> tuple[str, float]:
    """(name, mean |e|) of the architecture with the smallest ``key`` in a result's ``architectures``."""
    name = min(architectures, key=lambda a: architectures[a][key])
    return name, float(architectures[name][key])


__all__ = ["Bounds", "IdentifiedBound", "KalmanBound", "LinearController", "LossBound", "PatternBound",
           "SQRT_2_OVER_PI", "Transient", "TrueBound", "best_twin", "bounds", "bounds_for_run", "exact_model",
           "gaussian_mean_abs", "kalman_bound", "linear_controller", "linear_controller_for", "link_bound",
           "loss_bound", "mismatched", "pattern_bound", "ratio", "solve_discrete_are", "solve_discrete_lyapunov",
           "true_system"]
