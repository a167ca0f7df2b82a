"""The grey-box UKF twin (twinsync.twins.ukf): tracking, a gain step, determinism, hostile packets, the experiment."""

import math

import numpy as np
import pytest
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

from twinsync.link.impairment import Packet
from twinsync.sysid.model import IdentifiedModel
from twinsync.twins import TwinContext, make_twin
from twinsync.twins.noise_model import steady_state
from twinsync.twins.ukf import UKFTwin, _factor_rows, robust_sqrt

TS = 0.01
K_TRUE = -0.21
Q, R = 5e-6, 1e-3


def honest_double_integrator(gain: float = K_TRUE, q: float = Q, r: float = R) -> IdentifiedModel:
    """An exact ZOH double integrator whose ARMAX noise model is the innovations form of (q, r): what an ideal
    identification would return (so the honest twins derive q, r from it)."""
    a = (-2.0, 1.0)
    b = (gain * TS**2 / 2, gain * TS**2 / 2)
    A_c = np.array([[-a[0], 1.0], [-a[1], 0.0]])
    C_c = np.array([[1.0, 0.0]])
    T = np.vstack([C_c, (C_c @ A_c - C_c) / TS])
    A = T @ A_c @ np.linalg.inv(T)
    _, K, S = steady_state(A, C_c @ np.linalg.inv(T), q, r)
    K_c = np.linalg.solve(T, K)
    return IdentifiedModel(Ts=TS, a=a, b=b, c=(K_c[0] + a[0], K_c[1] + a[1]), noise_var=S)


def simulate(n: int = 6000, seed: int = 0, gain_after: float = K_TRUE, step_k: int | None = None):
    """A double integrator r'' = K u under a PD law on its true state plus a +-0.3 rad dither (held 0.1 s) and
    setpoint steps between 0.3 and 0.7 m every 10 s; K changes to ``gain_after`` at sample ``step_k``.
    Returns (packets, true positions, true gains)."""
    rng = np.random.default_rng(seed)
    wn, zeta = 1.0, 0.8
    r, v = 0.5, 0.0
    pkts, truth, gains = [], np.empty(n), np.empty(n)
    dither = 0.0
    for k in range(n):
        K = gain_after if step_k is not None and k >= step_k else K_TRUE
        sp = 0.3 if (k // 1000) % 2 == 0 else 0.7
        if k % 10 == 0:
            dither = 0.3 * rng.choice((-1.0, 1.0))
        u = float(np.clip((wn**2 * (sp - r) - 2 * zeta * wn * v) / K_TRUE + dither, -0.5, 0.5))
        y = r + rng.normal(0.0, math.sqrt(R))
        pkts.append(Packet(k, k * TS, u, float(y)))
        truth[k], gains[k] = r, K
        r, v = r + TS * v + TS**2 / 2 * K * u, v + TS * K * u + rng.normal(0.0, math.sqrt(Q))
    return pkts, truth, gains


def run(arch: str, pkts, model=None, ctx=None):
    twin = make_twin(arch, ctx or TwinContext(model=model or honest_double_integrator()))
    out = np.empty(len(pkts))
    for p in pkts:
        twin.receive(p)
        out[p.k] = twin.step(p.k)
    return twin, out


def test_tracks_a_double_integrator_like_the_kalman_twin():
    pkts, truth, _ = simulate(n=3000)
    ukf, y_u = run("ukf", pkts)
    _, y_k = run("kalman-nowcast", pkts)
    e_u, e_k = np.abs(y_u - truth)[500:].mean(), np.abs(y_k - truth)[500:].mean()
    assert e_u < 0.01  # 1 cm against the 3.2 cm measurement noise
    assert e_u < 1.15 * e_k  # the gain state costs little when the gain is right
    assert ukf.gain == pytest.approx(K_TRUE, rel=0.1)
    assert ukf.noise_fit is not None and ukf.noise_fit.q == pytest.approx(Q, rel=1e-3)  # honest q, r
    assert ukf.noise_fit.r == pytest.approx(R, rel=1e-3)


def test_with_the_gain_held_it_is_the_kalman_twin():
    """q_K = 0 and a zero prior variance on K: the UKF of a linear model is the Kalman filter (to rounding)."""
    pkts, _, _ = simulate(n=800)
    model = honest_double_integrator()
    ukf = make_twin("ukf", TwinContext(model=model))
    ukf.ukf.Q[2, 2] = 0.0
    ukf.P0 = ukf.P0.copy()
    ukf.P0[2, 2] = 0.0
    kal = make_twin("kalman-nowcast", TwinContext(model=model))
    for p in pkts:
        for tw in (ukf, kal):
            tw.receive(p)
        assert ukf.step(p.k) == pytest.approx(kal.step(p.k), abs=1e-9)


def test_follows_a_gain_step_better_than_the_kalman_twin():
    """The gain drops by 30 % halfway: the estimated K moves to the new gain, and after the step the UKF's error
    against the truth is smaller than the Kalman twin's (which keeps the identified gain): over seeds 0-2 by at
    least 3 %, on no seed worse by more than 2 % (seed 1 is a tie: its gain error costs the Kalman twin little)."""
    old_gain, new_gain = K_TRUE, 0.7 * K_TRUE
    ratios = []
    for seed in range(3):
        pkts, truth, _ = simulate(n=6000, seed=seed, gain_after=new_gain, step_k=3000)
        twin = make_twin("ukf", TwinContext(model=honest_double_integrator()))
        y_u, gain = np.empty(len(pkts)), np.empty(len(pkts))
        for p in pkts:
            twin.receive(p)
            y_u[p.k], gain[p.k] = twin.step(p.k), twin.gain
        _, y_k = run("kalman-nowcast", pkts)
        after = slice(3500, 6000)  # from 5 s after the step
        ratios.append(np.abs(y_u - truth)[after].mean() / np.abs(y_k - truth)[after].mean())
        g = gain[4000:].mean()  # the estimate's mean from 10 s after the step
        assert abs(g - new_gain) < abs(g - old_gain) and abs(g - new_gain) < 0.15 * abs(new_gain), (seed, g)
    assert max(ratios) < 1.02 and np.mean(ratios) < 0.97, ratios


def test_deterministic():
    pkts, _, _ = simulate(n=1500, seed=3)
    (a, ya), (b, yb) = run("ukf", pkts), run("ukf", pkts)
    assert np.array_equal(ya, yb) and np.array_equal(a.ukf.x, b.ukf.x)


def test_rejects_hostile_packets_through_the_gate():
    pkts, _, _ = simulate(n=600, seed=1)
    clean, y_clean = run("ukf", pkts)
    twin = make_twin("ukf", TwinContext(model=honest_double_integrator()))
    out = np.empty(len(pkts))
    for p in pkts:
        twin.receive(p)
        if p.k == 300:
            for bad in (Packet(301, 0.0, math.nan, 0.1), Packet(301, 0.0, 0.1, math.inf),
                        Packet(301, 0.0, 0.1, 1e9), Packet(-1, 0.0, 0.1, 0.1), Packet(10**12, 0.0, 0.1, 0.1),
                        Packet(300, 0.0, 0.4, 0.9), p, Packet(100, 0.0, 0.4, 0.9)):
                twin.receive(bad)
        out[p.k] = twin.step(p.k)
    assert twin.rejected == {"non-finite": 2, "out-of-range": 1, "negative-index": 1, "future": 1,
                             "conflict": 1, "duplicate": 1, "too-old": 1}  # (another 300; 300 again, alike)
    assert np.array_equal(out, y_clean)


def test_late_packets_are_refiltered_exactly():
    """A reordered packet within the window rewinds and re-filters: the estimate is the in-order batch's."""
    pkts, _, _ = simulate(n=400, seed=2)
    ref, _ = run("ukf", pkts)
    twin = make_twin("ukf", TwinContext(model=honest_double_integrator()))
    order = list(pkts)
    order[200], order[205] = order[205], order[200]  # 205 arrives at tick 200, 200 at tick 205
    for tick, p in enumerate(order):
        twin.receive(p)
        twin.step(tick)
    assert twin.refiltered > 0
    assert np.allclose(twin.ukf.x, ref.ukf.x, rtol=1e-12, atol=1e-15)
    assert np.allclose(twin.ukf.P, ref.ukf.P, rtol=1e-9, atol=1e-18)


def test_lost_packets_are_bridged_and_it_now_casts():
    pkts, _, _ = simulate(n=300, seed=4)
    twin = make_twin("ukf", TwinContext(model=honest_double_integrator()))
    for p in pkts[:200]:
        twin.receive(p)
        twin.step(p.k)
    held = twin.step(199)
    later = twin.step(230)  # 30 samples with nothing new: predicted forward with u held
    assert twin.newest == 199 and later != held and math.isfinite(later)
    twin.receive(pkts[240])  # 200..239 lost
    assert math.isfinite(twin.step(240)) and twin.newest == 240


def test_an_honest_context_never_reads_the_plant():
    """The honest twin needs no noise or r0 (an honest context cannot carry them); the oracle one uses them."""
    model = honest_double_integrator()
    honest = make_twin("ukf", TwinContext(model=model))
    oracle = make_twin("ukf", TwinContext.oracle_of(model, r0=0.5))
    assert honest.noise_fit is not None and oracle.noise_fit is None
    assert oracle.q == Q and oracle.r == R
    pkts, truth, _ = simulate(n=500)
    _, y = run("ukf", pkts, ctx=TwinContext.oracle_of(model, r0=0.5))
    assert np.abs(y - truth)[200:].mean() < 0.01


def test_runs_in_the_in_process_experiment():
    from twinsync.config import RunConfig
    from twinsync.studies.experiment import run_experiment
    from twinsync.studies.model_cache import cached_model

    cfg = RunConfig().with_overrides({"scenario.duration_s": 10.0})
    model = cached_model(cfg)[0]
    res = run_experiment(cfg, model, ("ukf",))
    y = res.runs["ukf"].y_twin
    assert np.all(np.isfinite(y))
    assert res.metrics["ukf"]["mean_abs_error_true"] < 0.02


# ---- the hand-written unscented step against filterpy's UnscentedKalmanFilter (the implementation it replaced) ----
class FilterpyReference(UKFTwin):
    """The twin with its predict / update done by filterpy (MerweScaledSigmaPoints(3, 1, 2, 0) with robust_sqrt,
    the grey box as fx and hx), as the twin did before the rewrite; gate, ring and nowcast are the twin's."""

    calls = 0  # filterpy steps taken by any reference (proves the reference ran)

    def __init__(self, ctx):
        super().__init__(ctx)
        points = MerweScaledSigmaPoints(3, alpha=1.0, beta=2.0, kappa=0.0, sqrt_method=robust_sqrt)
        self.ref = UnscentedKalmanFilter(dim_x=3, dim_z=1, dt=self.Ts, hx=self.hx, fx=self.fx, points=points)

    def fx(self, x, dt, du=0.0):
        (a00, a01, a10, a11), (b0, b1) = self._a, self._b
        r, v, K = float(x[0]), float(x[1]), float(x[2])
        Ku = K * du
        return np.array([a00 * r + a01 * v + b0 * Ku, a10 * r + a11 * v + b1 * Ku, K])

    def hx(self, x):
        return np.array([self._c[0] * x[0] + self._c[1] * x[1]])

    def _load(self, x, P):
        FilterpyReference.calls += 1
        self.ref.x, self.ref.P = np.array(x), np.array(P).reshape(3, 3)

    def _out(self):
        return tuple(self.ref.x.tolist()), tuple(self.ref.P.reshape(9).tolist())

    def _predict(self, x, P, du, Q):
        self._load(x, P)
        self.ref.Q = np.array(Q).reshape(3, 3)
        self.ref.predict(du=du)
        return self._out()

    def _update(self, x, P, y, R):
        self._load(x, P)  # update() uses the sigma points predict() drew at the prior: draw them here
        self.ref.sigmas_f = self.ref.points_fn.sigma_points(self.ref.x, self.ref.P)
        self.ref.update(np.array([y]), R=np.array([[R]]))
        return self._out()


def feed(twin, order, ticks=None):
    out = []
    for i, p in enumerate(order):
        twin.receive(p)
        out.append((twin.step(p.k if ticks is None else ticks[i]), twin.gain))
    return np.array(out)


def assert_same(a, b, new, ref):
    assert np.allclose(a, b, rtol=1e-9, atol=1e-12)
    assert np.allclose(new.ukf.x, ref.ukf.x, rtol=1e-9, atol=1e-12)
    assert np.allclose(new.ukf.P, ref.ukf.P, rtol=1e-9, atol=1e-18)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_filterpy_on_the_gain_step(seed):
    pkts, _, _ = simulate(n=2500, seed=seed, gain_after=0.7 * K_TRUE, step_k=1200)
    ctx = TwinContext(model=honest_double_integrator())
    new, ref = make_twin("ukf", ctx), FilterpyReference(ctx)
    assert_same(feed(new, pkts), feed(ref, pkts), new, ref)


@pytest.mark.parametrize("oracle", [False, True])
def test_matches_filterpy_with_loss_reordering_and_a_late_start(oracle):
    """Lost samples (predict-only bridges), a swap (rewind + re-filter), a first packet at k = 5 (the oracle's
    predict from sample 0), a hostile packet, and a held-gain model whose singular P takes the clipping path."""
    pkts, _, _ = simulate(n=800, seed=5)
    order = [p for p in pkts if p.k % 17 != 3][5:]
    order[100], order[104] = order[104], order[100]
    order.insert(300, Packet(order[299].k, 0.0, 0.1, 0.9))  # a duplicate index: refused
    ticks = [i + 5 for i in range(len(order))]
    model = honest_double_integrator()
    ctx = TwinContext.oracle_of(model, r0=0.5) if oracle else TwinContext(model=model)
    new, ref = make_twin("ukf", ctx), FilterpyReference(ctx)
    assert_same(feed(new, order, ticks), feed(ref, order, ticks), new, ref)
    assert new.refiltered == ref.refiltered > 0 and new.rejected == ref.rejected
    held = []
    for tw in (make_twin("ukf", ctx), FilterpyReference(ctx)):  # q_K = 0 and no prior on K: P is singular
        tw.ukf.Q[2, 2] = 0.0
        tw.P0 = tw.P0.copy()
        tw.P0[2, 2] = 0.0
        held.append((tw, feed(tw, order[:300], ticks[:300])))
    assert_same(held[0][1], held[1][1], held[0][0], held[1][0])


def test_matches_filterpy_on_the_paper_run(monkeypatch):
    from twinsync import twins
    from twinsync.config import RunConfig
    from twinsync.studies.experiment import run_experiment
    from twinsync.studies.model_cache import cached_model

    cfg = RunConfig().with_overrides({"scenario.duration_s": 10.0})
    model = cached_model(cfg)[0]
    y_new = run_experiment(cfg, model, ("ukf",)).runs["ukf"].y_twin
    make_twin("ukf", TwinContext(model=model))  # registered
    monkeypatch.setitem(twins.REGISTRY, "ukf", FilterpyReference)
    before = FilterpyReference.calls
    y_ref = run_experiment(cfg, model, ("ukf",)).runs["ukf"].y_twin
    assert FilterpyReference.calls > before + len(y_ref)  # the reference did run
    assert np.all(np.isfinite(y_new)) and np.allclose(y_new, y_ref, rtol=1e-9, atol=1e-12)


def test_factor_matches_scipy_and_falls_back_like_robust_sqrt():
    rng = np.random.default_rng(0)
    mats = [(lambda A: A @ A.T + 1e-6 * np.eye(3))(rng.normal(size=(3, 3))) for _ in range(20)]
    mats += [np.diag([1e-3, 1.0, 0.0]), np.array([[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]])]
    for P in mats:
        U = np.array(_factor_rows(tuple(P.reshape(9).tolist())))
        assert np.allclose(U, robust_sqrt(3.0 * P), rtol=1e-12, atol=1e-14)
