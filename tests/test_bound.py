"""The three bound figures (twinsync.scoring.bound): each against an independent seeded Monte Carlo, their order, and
the old API's numbers.

Every Monte Carlo comparison uses its own standard error (the spread of independent chains' time means) and
a 4-sigma tolerance."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from twinsync.config import ControllerConfig, NoiseConfig, PlantConfig
from twinsync.plant.controller import make_controller
from twinsync.scoring.bound import (
    SQRT_2_OVER_PI,
    KalmanBound,
    best_twin,
    bounds,
    kalman_bound,
    linear_controller,
    link_bound,
    loss_bound,
    ratio,
    true_system,
)
from twinsync.sysid.model import IdentifiedModel

PLANT, NOISE = PlantConfig(), NoiseConfig()
TS, K = PLANT.Ts, PLANT.acceleration_gain
Q, R = NOISE.process_var, NOISE.measurement_var
TWIN_P0 = np.diag([1e-3, 1e-4])  # architecture II's prior

# the model identified on seed 0 (its cached fit when this test was written)
SEED0 = IdentifiedModel(Ts=TS, a=(-1.9997797236489314, 0.9997793878077356),
                        b=(-3.2283312274439436e-05, 1.119120068299977e-05),
                        c=(-1.9624938765375626, 0.9631724625883284), noise_var=0.0010455521783290993,
                        u0=0.017340093727306456)
# identify(26)'s old failure: A(q) = (1 - q^-1)(1 + 0.86 q^-1), gain +56.5 (tests/test_sysid.py)
BAD = IdentifiedModel(Ts=TS, a=(-0.13976, -0.86013), b=(-0.0031942, 0.0029000), c=(-0.0373, -0.7984),
                      noise_var=1e-3)


def double_integrator(gain: float, u0: float = 0.0) -> IdentifiedModel:
    """The exact ZOH double integrator with acceleration gain ``gain`` as an ARMAX model."""
    b = gain * TS * TS / 2.0
    return IdentifiedModel(Ts=TS, a=(-2.0, 1.0), b=(b, b), c=(0.0, 0.0), noise_var=R, u0=u0)


def se_of_chains(per_chain: np.ndarray) -> tuple[float, float]:
    return float(per_chain.mean()), float(per_chain.std(ddof=1) / math.sqrt(per_chain.size))


def riccati_gain(A: np.ndarray, n: int = 20000) -> tuple[np.ndarray, np.ndarray]:
    """Steady-state a-priori covariance and gain by iterating the Riccati recursion (independent of the DARE)."""
    P = np.eye(2)
    C = np.array([[1.0, 0.0]])
    Qm = np.diag([0.0, Q])
    for _ in range(n):
        S = float(P[0, 0]) + R
        P = A @ (P - np.outer(P[:, 0], P[0, :]) / S) @ A.T + Qm
    return P, (P @ C.T)[:, 0] / (float(P[0, 0]) + R)


# ---- the old API -----------------------------------------------------------------------------------------
# kalman_bound() before this change: (model, D) -> (sigma_filtered, sigma_predicted, mean_abs_predicted_measured)
OLD = {
    ("seed0", 0): (0.00605866989311461, 0.00605866989311461, 0.025690240958107128),
    ("seed0", 4): (0.00605866989311461, 0.00652864639038408, 0.025763434540664633),
    ("seed0", 10): (0.00605866989311461, 0.007292924388130949, 0.025893619032156704),
    ("bad", 0): (0.0005709655635905218, 0.0005709655635905218, 0.025235437612206927),
    ("bad", 4): (0.0005709655635905218, 0.0005713367424295783, 0.025235442960355993),
    ("bad", 10): (0.0005709655635905218, 0.0005718926780379195, 0.02523545097708144),
}


@pytest.mark.parametrize("name,D", sorted(OLD))
def test_old_api_gives_the_old_numbers(name, D):
    b = kalman_bound({"seed0": SEED0, "bad": BAD}[name], Q, R, D)
    sf, sd, meas = OLD[(name, D)]
    assert isinstance(b, KalmanBound) and b.delay_samples == D
    assert b.sigma_filtered == pytest.approx(sf, rel=1e-12)
    assert b.sigma_predicted == pytest.approx(sd, rel=1e-12)
    assert b.mean_abs_predicted_measured == pytest.approx(meas, rel=1e-12)
    assert b.mean_abs_filtered == pytest.approx(SQRT_2_OVER_PI * sf, rel=1e-12)
    assert b.mean_abs_predicted == pytest.approx(SQRT_2_OVER_PI * sd, rel=1e-12)


def test_as_dict_keeps_the_old_keys_and_is_json():
    b = bounds(PLANT, NOISE, 0.04, 0.025, SEED0, np.random.default_rng(0), n_samples=5000, prior_P0=TWIN_P0,
               setpoint=np.full(100, 1.0))
    d = b.as_dict()
    old = kalman_bound(SEED0, Q, R, 4).as_dict()
    assert {k: d[k] for k in old} == old
    assert all(isinstance(v, int | float) and math.isfinite(v) for v in d.values())
    json.dumps(d, allow_nan=False)
    for key in ("true_mean_abs_predicted", "identified_actual_mean_abs", "with_loss_mean_abs", "run_mean_abs"):
        assert d[key] > 0
    assert d["delay_samples"] == 4 and d["loss"] == 0.025


# ---- (a): the optimal predictor on the true linear system -------------------------------------------------
def simulate_predictor(D: int, rng: np.random.Generator, chains: int = 400, steps: int = 4000):
    """Seeded Monte Carlo of the true LINEAR plant (a known random input, velocity noise, position noise) and
    the steady-state Kalman filter on it (gain by iterating the Riccati recursion), its D-step prediction with
    the inputs known being the twin's output at tick k. The estimate's error starts from its stationary
    covariance (no transient). Per chain, the time mean of |r_k - y'_k| and of |y_k - y'_k| over k >= D."""
    A, B, C = true_system(PLANT)
    b = B[:, 0]
    P_ss, L = riccati_gain(A)
    x = np.zeros((chains, 2))
    xh = x - rng.multivariate_normal(np.zeros(2), P_ss, size=chains)  # a-priori estimate at k = 0
    post, inputs = [], []
    abs_true, abs_meas = np.zeros(chains), np.zeros(chains)
    for k in range(steps):
        y = x[:, 0] + rng.normal(0.0, math.sqrt(R), chains)
        u = rng.normal(0.0, 0.2, chains)  # applied, and known to the twin
        xh = xh + np.outer(y - xh[:, 0], L)
        post.append(xh)
        inputs.append(u)
        if k >= D:  # x_{k|k-D}, propagated with the known inputs
            pred = post[k - D]
            for i in range(D):
                pred = pred @ A.T + np.outer(inputs[k - D + i], b)
            abs_true += np.abs(x[:, 0] - pred[:, 0])
            abs_meas += np.abs(y - pred[:, 0])
        x = x @ A.T + np.outer(u, b)
        x[:, 1] += rng.normal(0.0, math.sqrt(Q), chains)
        xh = xh @ A.T + np.outer(u, b)
        if k > D:
            post[k - D - 1] = inputs[k - D - 1] = None
    return abs_true / (steps - D), abs_meas / (steps - D)


@pytest.mark.parametrize("D", [0, 4, 10])
def test_true_bound_matches_a_monte_carlo_of_the_optimal_predictor(D):
    b = bounds(PLANT, NOISE, D * TS, 0.0, None, np.random.default_rng(1))
    assert b.delay_samples == D
    per_true, per_meas = simulate_predictor(D, np.random.default_rng(100 + D))
    m, se = se_of_chains(per_true)
    assert abs(m - b.true.kalman.mean_abs_predicted) <= 4 * se, (m, se, b.true.kalman.mean_abs_predicted)
    m, se = se_of_chains(per_meas)
    assert abs(m - b.true.kalman.mean_abs_predicted_measured) <= 4 * se
    # one run's mean |e| scatters by run_sd: the chains' spread (sd of a sample sd: sd / sqrt(2 (n - 1)))
    sd = bounds(PLANT, NOISE, D * TS, 0.0, None, np.random.default_rng(1), n_samples=4000 - D).run_sd
    assert abs(per_true.std(ddof=1) - sd) <= 4 * sd / math.sqrt(2 * (per_true.size - 1)), (per_true.std(), sd)
    # the old key (sigma + R, also at D = 0) is kept for the identified model; the true figure is exact at D = 0
    if D == 0:
        assert b.true.kalman.mean_abs_predicted_measured < SQRT_2_OVER_PI * math.sqrt(
            b.true.kalman.sigma_predicted**2 + R)


def test_true_bound_is_the_exact_double_integrator_and_the_closed_loop_optimum_is_barely_below():
    A, B, C = true_system(PLANT)
    assert np.allclose(A, [[1.0, TS], [0.0, 1.0]]) and np.allclose(B[:, 0], [K * TS**2 / 2, K * TS])
    for D in (0, 4, 10):
        b = bounds(PLANT, NOISE, D * TS, 0.0, None, np.random.default_rng(0))
        a = b.true.kalman.sigma_predicted
        assert b.true.sigma_closed_loop <= a * (1 + 1e-6)
        assert b.true.sigma_closed_loop >= a * (1 - 0.005)  # the unreceived inputs' information: < 0.5 %


# ---- (b): the identified model's claim, and its predictor on the true closed loop -------------------------
def test_the_true_model_as_identified_model_gives_the_true_figure():
    for D in (0, 4, 10):
        b = bounds(PLANT, NOISE, D * TS, 0.0, double_integrator(K), np.random.default_rng(0), setpoint=1.0)
        assert b.identified.actual_mean_abs == pytest.approx(b.true.mean_abs, rel=1e-6)
        assert b.identified.claimed.mean_abs_predicted == pytest.approx(b.true.mean_abs, rel=1e-6)
        assert abs(b.identified.actual_bias) < 1e-9


@pytest.mark.parametrize("model", [double_integrator(1.2 * K), double_integrator(0.8 * K, u0=0.01), BAD, SEED0],
                         ids=["gain+20%", "gain-20%,u0", "seed26-like", "seed0"])
@pytest.mark.parametrize("D", [4, 10])
def test_a_is_below_b_for_wrong_models(model, D):
    b = bounds(PLANT, NOISE, D * TS, 0.0, model, np.random.default_rng(0), setpoint=1.0)
    assert b.true.mean_abs <= b.identified.actual_mean_abs
    assert b.true.kalman.mean_abs_predicted_measured <= b.identified.actual_mean_abs_measured


def test_the_seed26_like_model_claims_far_less_than_possible_and_achieves_far_more():
    b = bounds(PLANT, NOISE, 0.04, 0.0, BAD, np.random.default_rng(0))
    assert b.identified.claimed.mean_abs_predicted < 0.2 * b.true.mean_abs  # the old, wrong bound
    assert b.identified.actual_mean_abs > 3 * b.true.mean_abs


def test_linear_controller_is_the_controller():
    rng = np.random.default_rng(3)
    for cc in (ControllerConfig(), ControllerConfig(structure="pd-filtered", kp=10.0, ki=0.0, kd=10.0,
                                                     filter_tau=0.05)):
        lc = linear_controller(cc, PLANT)
        ctl = make_controller(cc, replace(PLANT, theta_max=1e9))  # no saturation
        y = 0.5 + 0.01 * rng.standard_normal(300)
        sp = 0.5 + 0.1 * (np.arange(300) > 100)
        c = lc.initial_state(y[0])
        for k in range(300):
            u_lin = lc.Cc @ c + lc.Dc * y[k] + lc.Ec * sp[k]
            c = lc.Ac @ c + lc.Bc * y[k] + lc.Fc * sp[k]
            assert ctl.step(sp[k], y[k]) == pytest.approx(u_lin, rel=1e-9, abs=1e-12)


def simulate_mismatched(model: IdentifiedModel, D: int, setpoint: float, rng: np.random.Generator,
                        chains: int = 200, burn: int = 4000, steps: int = 4000) -> np.ndarray:
    """Seeded Monte Carlo of the true LINEAR plant under the (unsaturated) local controller at ``setpoint``, and a
    Kalman filter designed on ``model`` fed with the measured y and the applied u (minus the model's u0), whose
    D-step prediction with the inputs known is the twin's output. Per chain, the time mean of |r_k - y'_k|."""
    A, B, C = true_system(PLANT)
    b = B[:, 0]
    Am, Bm, Cm = model.physical()
    bm = Bm[:, 0]
    _, L = riccati_gain(Am)
    lc = linear_controller(ControllerConfig(), PLANT)
    x = np.tile([setpoint, 0.0], (chains, 1))
    c = np.tile(lc.initial_state(setpoint), (chains, 1))
    xh = np.tile([setpoint, 0.0], (chains, 1))  # the twin's a-priori estimate (its position state is y)
    post, inputs = [], []
    total = np.zeros(chains)
    for k in range(burn + steps):
        y = x[:, 0] + rng.normal(0.0, math.sqrt(R), chains)
        u = c @ lc.Cc + lc.Dc * y + lc.Ec * setpoint
        c = c @ lc.Ac.T + np.outer(y, lc.Bc) + lc.Fc * setpoint
        xh = xh + np.outer(y - xh @ Cm[0], L)
        post.append(xh)
        inputs.append(u - model.u0)
        if k >= burn:
            pred = post[k - D]
            for i in range(D):
                pred = pred @ Am.T + np.outer(inputs[k - D + i], bm)
            total += np.abs(x[:, 0] - pred @ Cm[0])
        x = x @ A.T + np.outer(u, b)
        x[:, 1] += rng.normal(0.0, math.sqrt(Q), chains)
        xh = xh @ Am.T + np.outer(u - model.u0, bm)
        if k > D + 1:
            post[k - D - 1] = inputs[k - D - 1] = None
    return total / steps


@pytest.mark.parametrize("model,D,sp", [(double_integrator(1.2 * K), 4, 0.5),
                                        (double_integrator(0.8 * K, u0=0.01), 10, 0.5),
                                        (BAD, 4, 0.0), (SEED0, 4, 1.0)],
                         ids=["gain+20%", "gain-20%,u0", "seed26-like", "seed0"])
def test_identified_actual_matches_a_monte_carlo_of_the_mismatched_twin(model, D, sp):
    b = bounds(PLANT, NOISE, D * TS, 0.0, model, np.random.default_rng(0), setpoint=sp)
    m, se = se_of_chains(simulate_mismatched(model, D, sp, np.random.default_rng(7 + D)))
    assert abs(m - b.identified.actual_mean_abs) <= 4 * se, (m, se, b.identified.actual_mean_abs)


# ---- (c): intermittent observations ------------------------------------------------------------------------
def test_with_loss_grows_with_loss_and_equals_a_without_loss():
    rng = np.random.default_rng(5)
    figs = [loss_bound(PLANT, NOISE, 4, p, rng) for p in (0.0, 0.025, 0.1, 0.3)]
    a = bounds(PLANT, NOISE, 0.04, 0.0, None, np.random.default_rng(0)).true.mean_abs
    assert abs(figs[0].mean_abs - a) <= max(4 * figs[0].mean_abs_se, 1e-6 * a)
    for lo, hi in zip(figs, figs[1:], strict=False):
        assert hi.mean_abs - lo.mean_abs > 4 * math.hypot(lo.mean_abs_se, hi.mean_abs_se)
    assert figs[2].mean_abs > a and figs[2].loss == 0.1
    assert all(f.rel_se < 0.01 for f in figs)


@pytest.mark.parametrize("D,loss", [(4, 0.1), (0, 0.1), (10, 0.3)])
def test_with_loss_matches_a_monte_carlo_of_the_kalman_filter_with_loss(D, loss):
    """The figure sqrt(2/pi) E[sigma_k] against the realised errors of a time-varying filter (steady regime:
    a long run from the stationary lossless covariance; the first 300 ticks dropped in both)."""
    c = loss_bound(PLANT, NOISE, D, loss, np.random.default_rng(11))
    P_ss, _ = riccati_gain(true_system(PLANT)[0])
    # the steady regime: simulate from P_ss and score after a burn-in as loss_bound does
    per_true = simulate_steady_with_loss(D, loss, P_ss, np.random.default_rng(12 + D))
    m, se = se_of_chains(per_true)
    assert abs(m - c.mean_abs) <= 4 * math.hypot(se, c.mean_abs_se), (m, se, c.mean_abs)


def simulate_steady_with_loss(D, loss, P_ss, rng, chains=400, burn=300, steps=2000):
    per_all, _ = simulate_predictor_run(D, loss, P_ss, rng, chains, burn + steps, score_from=burn + D)
    return per_all


def simulate_predictor_run(D, loss, P0, rng, chains, steps, score_from=0, arrived=None):
    """The time-varying filter with loss from prior P0 (initial error ~ N(0, P0)), the twin's D-step
    prediction; per chain the mean |r_k - y'_k| over ticks score_from .. steps - 1 (and vs measured). Sample k
    arrives with probability 1 - loss, independently, or where ``arrived[k]`` ((steps, chains) bool) says."""
    A, B, C = true_system(PLANT)
    x = np.zeros((chains, 2))
    xh = x - rng.multivariate_normal(np.zeros(2), P0, size=chains)
    P = np.broadcast_to(P0, (chains, 2, 2)).copy()
    prior_pred = xh.copy()  # x_{k|-1}
    post = []
    tot, tot_m = np.zeros(chains), np.zeros(chains)
    for k in range(steps):
        y = x[:, 0] + rng.normal(0.0, math.sqrt(R), chains)
        got = rng.random(chains) >= loss if arrived is None else arrived[k]
        S = P[:, 0, 0] + R
        L = P[:, :, 0] / S[:, None] * got[:, None]
        xh = xh + L * (y - xh[:, 0])[:, None]
        P = P - L[:, :, None] * P[:, None, 0, :]
        post.append(xh.copy())
        if k >= D:
            pred = post[k - D]
            for _ in range(D):
                pred = pred @ A.T
        else:
            pred = prior_pred
        if k >= score_from:
            tot += np.abs(x[:, 0] - pred[:, 0])
            tot_m += np.abs(y - pred[:, 0])
        x = x @ A.T
        x[:, 1] += rng.normal(0.0, math.sqrt(Q), chains)
        xh = xh @ A.T
        prior_pred = prior_pred @ A.T
        P = A @ P @ A.T + np.diag([0.0, Q])
        if k > D:
            post[k - D - 1] = None
    n = steps - score_from
    return tot / n, tot_m / n


@pytest.mark.parametrize("P0,loss", [(TWIN_P0, 0.025), (np.diag([1.0, 1.0]), 0.1)], ids=["twin-prior", "diffuse"])
def test_the_run_mean_with_the_start_up_transient_matches_a_monte_carlo(P0, loss):
    n = 600
    c = loss_bound(PLANT, NOISE, 4, loss, np.random.default_rng(21), n_samples=n, prior_P0=P0)
    t = c.transient
    assert t is not None and t.n_samples == n and t.run_mean_abs > c.mean_abs
    per_true, per_meas = simulate_predictor_run(4, loss, P0, np.random.default_rng(22), 2000, n)
    m, se = se_of_chains(per_true)
    assert abs(m - t.run_mean_abs) <= 4 * math.hypot(se, t.run_mean_abs_se), (m, se, t.run_mean_abs)
    m, se = se_of_chains(per_meas)
    assert abs(m - t.run_mean_abs_measured) <= 4 * math.hypot(se, t.run_mean_abs_se)
    # the curve starts at the prior and settles onto the steady figure
    tt, e = t.curve()
    assert e[0] == pytest.approx(SQRT_2_OVER_PI * math.sqrt(P0[0, 0]), rel=1e-9)
    assert abs(e[-50:].mean() - c.mean_abs) <= 0.01 * c.mean_abs and t.settle_s < tt[-1]


def test_a_long_run_converges_to_the_steady_figure_and_the_twin_prior_transient_is_small():
    c = loss_bound(PLANT, NOISE, 4, 0.025, np.random.default_rng(2), n_samples=5000, prior_P0=TWIN_P0)
    assert c.mean_abs < c.transient.run_mean_abs < 1.02 * c.mean_abs
    long = loss_bound(PLANT, NOISE, 4, 0.025, np.random.default_rng(2), n_samples=10**7, prior_P0=TWIN_P0)
    assert long.transient.run_mean_abs == pytest.approx(long.mean_abs, rel=1e-3)


# ---- (c) over the link's own loss process, and on a run's pattern ------------------------------------------
HONEST_P0 = np.diag([R, 1.0])  # the honest Kalman twin's prior (twinsync.studies.experiment.twin_prior)


def test_the_link_monte_carlo_for_independent_loss_agrees_with_the_analytic_bound():
    """A Bernoulli netem link through the link core: its Monte Carlo gives (c)'s steady figure and its run mean."""
    from twinsync.link.netem import NetemProfile

    n = 1000
    mc = link_bound(PLANT, NOISE, 4, NetemProfile(delay_s=0.04, loss=0.2), np.random.default_rng(5), n, HONEST_P0,
                    5.0, patterns=128, max_patterns=128)
    c = loss_bound(PLANT, NOISE, 4, 0.2, np.random.default_rng(6), n_samples=n, prior_P0=HONEST_P0)
    assert c.transient.settle_s < 5.0 and mc.patterns == 128 and abs(mc.loss - 0.2) < 0.01
    assert abs(mc.steady_mean_abs - c.mean_abs) <= 4 * math.hypot(mc.steady_mean_abs_se, c.mean_abs_se)
    assert abs(mc.run_mean_abs - c.transient.run_mean_abs) <= 4 * math.hypot(mc.run_mean_abs_se,
                                                                            c.transient.run_mean_abs_se)


def test_gilbert_elliott_bound_matches_a_monte_carlo_of_the_optimal_predictor():
    """(c) for bursty loss (Gilbert-Elliott, mean burst 10 packets, 1/6 lost) against the realised errors of the
    Kalman filter with intermittent observations on the noisy linear model, its arrivals drawn by the link core on
    other generators; and clearly above (c) for independent loss at the same rate (burstiness costs)."""
    from twinsync.link.netem import NetemProfile, expected_loss_rate
    from twinsync.link.schedule import arrivals

    ge = NetemProfile(delay_s=0.04, loss_model="gemodel", gemodel_p=0.02, gemodel_r=0.1)
    n, settle = 1000, 500  # ticks; the steady part t >= 5 s
    mc = link_bound(PLANT, NOISE, 4, ge, np.random.default_rng(7), n, HONEST_P0, settle * TS, patterns=256,
                    max_patterns=256)
    arrived = arrivals(ge, n, TS, np.random.default_rng(8), 1000)
    per, _ = simulate_predictor_run(4, None, HONEST_P0, np.random.default_rng(9), 1000, n, settle, arrived)
    m, se = se_of_chains(per)
    assert abs(m - mc.steady_mean_abs) <= 4 * math.hypot(se, mc.steady_mean_abs_se), (m, se, mc)
    indep = loss_bound(PLANT, NOISE, 4, expected_loss_rate(ge), np.random.default_rng(10))
    assert mc.steady_mean_abs - indep.mean_abs > 4 * math.hypot(mc.steady_mean_abs_se, indep.mean_abs_se)


def test_a_run_reports_its_link_monte_carlo_and_its_own_pattern_and_the_headline_takes_the_monte_carlo():
    from twinsync.config import RunConfig
    from twinsync.link.schedule import schedule
    from twinsync.scoring.bound import bounds_for_run, pattern_bound
    from twinsync.scoring.headline import run_bound, steady_bound

    n = 700
    for net, independent in (("paper", True), ("wifi-bursty", False)):
        cfg = RunConfig.from_dict({"network": {"profile": net}, "seed": 4})
        b = bounds_for_run(cfg, SEED0, n_samples=n, prior_P0=HONEST_P0)
        d = b.as_dict()
        arrived = np.zeros(n, bool)
        arrived[schedule(cfg, np.arange(n) * TS).k] = True
        assert b.pattern == pattern_bound(PLANT, NOISE, b.delay_samples, HONEST_P0, arrived, 5.0)
        assert d["pattern_patterns"] == 1 and d["pattern_run_mean_abs"] == b.pattern.run_mean_abs
        if independent:
            assert b.link_mc is None and not any(k.startswith("link_mc_") for k in d)
            assert b.headline == b.with_loss.transient.run_mean_abs and steady_bound(d) == d["with_loss_mean_abs"]
        else:
            assert b.link_mc.patterns >= 32 and b.headline == b.link_mc.run_mean_abs == run_bound(d)
            assert steady_bound(d) == d["link_mc_steady_mean_abs"] != d["with_loss_mean_abs"]
        assert all(isinstance(v, int | float) for v in d.values())  # per-key means over seeds work


# ---- the headline ------------------------------------------------------------------------------------------
def test_ratio_and_best_twin():
    b = bounds(PLANT, NOISE, 0.04, 0.025, SEED0, np.random.default_rng(0), n_samples=5000, prior_P0=TWIN_P0)
    archs = {"kalman": {"mean_abs_error_true": 0.0064}, "pid-tracking": {"mean_abs_error_true": 0.0070}}
    name, best = best_twin(archs)
    assert name == "kalman" and best == 0.0064
    assert ratio(best, b) == pytest.approx(0.0064 / b.with_loss.transient.run_mean_abs)
    no_run = bounds(PLANT, NOISE, 0.04, 0.025, SEED0, np.random.default_rng(0))
    assert no_run.headline == no_run.with_loss.mean_abs and ratio(best, no_run) > 1.0
    assert no_run.run_sd is None and no_run.ratio_sd is None
    assert 0.0 < b.ratio_sd == b.run_sd / b.headline < 0.2


def test_the_monte_carlo_is_reproducible_from_the_generator():
    one = bounds(PLANT, NOISE, 0.1, 0.1, SEED0, np.random.default_rng(9), n_samples=5000, prior_P0=TWIN_P0)
    two = bounds(PLANT, NOISE, 0.1, 0.1, SEED0, np.random.default_rng(9), n_samples=5000, prior_P0=TWIN_P0)
    assert one.as_dict() == two.as_dict()
    assert one.with_loss.rel_se < 0.01 and one.with_loss.transient.run_mean_abs_se < 0.01 * one.headline


def test_the_cached_bound_is_the_bound_read_back_exactly(tmp_path, monkeypatch):
    """The evaluator's bound from the model cache: equal to bounds_for_run (every field, float64 exact), stored
    on a miss, read on a hit, a corrupt entry computed afresh, keyed by what it depends on (not the namespace)."""
    from twinsync.config import RunConfig
    from twinsync.scoring.bound import bounds_for_run
    from twinsync.studies.model_cache import bounds_path, cached_bounds

    monkeypatch.setenv("TWINSYNC_CACHE", str(tmp_path))
    cfg = RunConfig(seed=3).with_overrides({"scenario.duration_s": 2.0})
    ref = bounds_for_run(cfg, SEED0, n_samples=150, prior_P0=TWIN_P0)
    path = bounds_path(cfg, SEED0, 150, TWIN_P0)
    assert not path.exists()
    assert cached_bounds(cfg, SEED0, 150, TWIN_P0) == ref and path.is_file()  # a miss: computed, stored
    hit = cached_bounds(cfg, SEED0, 150, TWIN_P0)
    assert hit == ref and json.dumps(hit.as_dict()) == json.dumps(ref.as_dict())
    assert hit.ratio(0.01) == ref.ratio(0.01) and hit.ratio_sd == ref.ratio_sd
    path.write_text('{"delay_s": "no"}')
    assert cached_bounds(cfg, SEED0, 150, TWIN_P0) == ref  # corrupt: computed afresh
    assert bounds_path(replace(cfg, namespace="elsewhere"), SEED0, 150, TWIN_P0) == path
    assert len({path, bounds_path(replace(cfg, seed=4), SEED0, 150, TWIN_P0), bounds_path(cfg, SEED0, 151, TWIN_P0),
                bounds_path(cfg, SEED0, 150, None), bounds_path(cfg, replace(SEED0, noise_var=2e-6), 150, TWIN_P0),
                bounds_path(cfg.with_overrides({"network.loss": 0.1}), SEED0, 150, TWIN_P0)}) == 6
