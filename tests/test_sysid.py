import json

import numpy as np
import pytest

from twinsync.config import PlantConfig, RunConfig
from twinsync.plant.loop import LocalLoop, simulate
from twinsync.studies.identification import identify
from twinsync.sysid.armax import (
    CheckLimits,
    IdentificationError,
    IdentifiedModel,
    check_model,
    fit_armax,
    identify_model,
)

TRUE_GAIN = PlantConfig().acceleration_gain  # -0.2100 m/s^2/rad
TS = 0.01


def closed_loop_double_integrator(seed: int, n: int = 30000, gain: float = TRUE_GAIN, dither: float = 0.3,
                                  noise_factor_after: tuple[float, float] | None = None) -> tuple[np.ndarray, ...]:
    """(u rad, y m) of an exact ZOH double integrator r'' = gain * u under a PD (derivative filtered) at 0.5 m
    plus a +-``dither`` rad PRBS (0.1 s hold), saturated at 0.5 rad; the plant's noise levels (velocity
    5e-6 (m/s)^2 per sample, position 1e-3 m^2). ``noise_factor_after = (f, x)``: measurement noise x times
    larger from fraction f of the record on."""
    rng = np.random.default_rng(seed)
    kp, kd, tf, lim, hold, sp = 1.0, 3.5, 0.7, 0.5, 10, 0.5
    w = rng.normal(0.0, np.sqrt(5e-6), n)
    m = rng.normal(0.0, np.sqrt(1e-3), n)
    if noise_factor_after is not None:
        m[int(noise_factor_after[0] * n):] *= noise_factor_after[1]
    flips = rng.random(n // hold + 1) < 0.5
    u, y = np.empty(n), np.empty(n)
    r, v, y_prev, dy, alpha = sp, 0.0, sp, 0.0, tf / (tf + TS)
    for k in range(n):
        y[k] = r + m[k]
        dy = alpha * dy + (1 - alpha) * (y[k] - y_prev) / TS
        y_prev = y[k]
        d = dither if flips[k // hold] else -dither
        u[k] = min(max(np.sign(gain) * (kp * (sp - y[k]) - kd * dy) + d, -lim), lim)
        r, v = r + TS * v + 0.5 * TS * TS * gain * u[k], v + TS * gain * u[k] + w[k]
    return u, y


@pytest.fixture(scope="module")
def di_data():
    return closed_loop_double_integrator(0)


def one_line_refusal(exc: pytest.ExceptionInfo) -> str:
    msg = str(exc.value)
    assert msg.startswith("identification refused: ") and "\n" not in msg, msg
    return msg


def test_identification_recovers_the_acceleration_gain_within_5_percent(model_seed0):
    assert abs(model_seed0.acceleration_gain / TRUE_GAIN - 1) < 0.05
    assert np.all(np.abs(model_seed0.poles - 1.0) < 0.01)  # a (near) double integrator


def test_pem_recovers_a_known_armax_system_on_synthetic_data():
    rng = np.random.default_rng(3)
    n = 20000
    a, b, c = (-1.5, 0.7), (0.5, 0.25), (-0.6, 0.1)
    u = rng.choice([-1.0, 1.0], n)
    e = rng.normal(0, 0.1, n)
    y = np.zeros(n)
    for k in range(2, n):
        y[k] = -a[0] * y[k - 1] - a[1] * y[k - 2] + b[0] * u[k - 1] + b[1] * u[k - 2] + e[k] + c[0] * e[k - 1] \
            + c[1] * e[k - 2]
    m = fit_armax(u, y, 1.0, limits=None)  # not a double integrator: the ball-and-beam checks do not apply
    assert np.allclose(m.a, a, atol=0.02) and np.allclose(m.b, b, atol=0.02) and np.allclose(m.c, c, atol=0.03)
    assert m.noise_var == pytest.approx(0.01, rel=0.05)


def test_the_stated_gain_standard_error_covers_the_true_gain_on_short_records():
    """Ten 30 s records of a known ARMAX system (the ZOH double integrator in closed loop): the gain's stated standard
    error (refused fits included: their check holds it) covers the true gain at the normal rates, within binomial
    tolerance (at least 8 of 10 within 2 SE, 4 of 10 within 1 SE), and is neither understated nor far overstated."""
    z = []
    for seed in range(100, 110):
        u, y = closed_loop_double_integrator(seed, n=3000)
        try:
            model, check = identify_model(u, y, TS)
        except IdentificationError as exc:
            model, check = exc.model, exc.check
        z.append((model.acceleration_gain - TRUE_GAIN) / check.gain_se)
    z = np.abs(np.array(z))
    assert np.sum(z <= 2.0) >= 8 and np.sum(z <= 1.0) >= 4, z
    assert 0.2 <= float(np.mean(z**2)) <= 2.0, z


def test_a_synthetic_double_integrator_is_recovered_and_passes_every_check(di_data):
    u, y = di_data
    model, check = identify_model(u, y, TS)
    assert check.ok and check.failed == ()
    assert abs(model.acceleration_gain / TRUE_GAIN - 1) < 0.15  # 3 standard errors (~5 % over 30,000 samples)
    assert check.gain == model.acceleration_gain and check.data_gain * check.gain > 0
    assert check.gain_se < 0.1 * abs(check.gain)
    assert np.all(np.abs(np.array(check.poles) - 1.0) < 0.01)
    assert 0.8 < check.val_var_ratio < 1.25 and 0 < check.val_fit_pct < 100
    assert check.excitation > 0.1 and check.off_beam == 0.0
    assert fit_armax(u, y, TS) == model


def test_a_positive_gain_plant_is_identified_not_refused():
    """The sign check is against the data's own fit, not a hard-coded sign."""
    u, y = closed_loop_double_integrator(1, gain=-TRUE_GAIN)
    model, check = identify_model(u, y, TS)
    assert check.ok and abs(model.acceleration_gain / -TRUE_GAIN - 1) < 0.15


def test_a_wrongly_signed_gain_is_refused_against_the_data(di_data):
    u, y = di_data
    good = fit_armax(u, y, TS)
    flipped = IdentifiedModel(Ts=good.Ts, a=good.a, b=(-good.b[0], -good.b[1]), c=good.c, noise_var=good.noise_var,
                              u0=good.u0, n_samples=good.n_samples)
    check = check_model(flipped, u, y)
    assert check.gain == pytest.approx(-good.acceleration_gain) and check.data_gain < 0 < check.gain
    assert check.failed and check.failed[0].startswith("gain sign")
    with pytest.raises(IdentificationError) as exc:
        check.raise_if_failed(flipped)
    assert "gain sign" in one_line_refusal(exc) and exc.value.model is flipped and exc.value.check is check


def test_the_reported_failure_model_is_refused_for_its_pole(di_data):
    """identify(26) used to converge to A(q) = (1 - q^-1)(1 + 0.86 q^-1) with a gain of +56.5: that model."""
    u, y = di_data
    bad = IdentifiedModel(Ts=TS, a=(-0.13976, -0.86013), b=(-0.0031942, 0.0029000), c=(-0.0373, -0.7984),
                          noise_var=1e-3)
    assert bad.acceleration_gain == pytest.approx(56.5, rel=0.01)
    check = check_model(bad, u, y)
    assert check.failed[0].startswith("pole at z = -0.860 (a double integrator has both poles near z = 1")
    assert any(f.startswith("gain sign") for f in check.failed)


@pytest.mark.parametrize("seed", [26, 29])
def test_identify_seeds_26_and_29_are_no_silent_failures(seed):
    """They converged to a pole at z = -0.86 with a positive gain; now the gain is right, or the fit is refused."""
    try:
        model, _ = identify(RunConfig(seed=seed))
    except IdentificationError as exc:
        msg = str(exc)
        assert msg.startswith("identification refused: ") and "\n" not in msg
        return
    assert abs(model.acceleration_gain / TRUE_GAIN - 1) < 0.15
    assert np.all(np.abs(model.poles - 1.0) < 0.05)


def test_paper_scenario_data_is_refused_with_a_reason():
    """A normal 50 s paper run (setpoint 1.0 m, no dither): u = -PID(y) only, and the ball runs off the beam."""
    cfg = RunConfig(seed=0)
    trace = simulate(LocalLoop.of_run(cfg), cfg.n_samples)
    assert len(trace.u) == 5000 >= 20 * 80  # not short: the sample minimum is 1,600
    with pytest.raises(IdentificationError) as exc:
        fit_armax(trace.u, trace.y, TS)
    assert "the input has no excitation beyond the feedback" in one_line_refusal(exc)
    check = exc.value.check
    assert check.excitation < 1e-6  # the PID explains the input to rounding
    assert any(f.startswith("the ball is off the beam") for f in check.failed) and check.off_beam > 0.5
    assert exc.value.model is None  # refused before fitting


def test_a_constant_input_is_refused():
    rng = np.random.default_rng(0)
    y = 0.5 + rng.normal(0, 0.03, 3000)
    for u in (np.full(3000, 0.1), 0.1 + 1e-12 * rng.normal(size=3000)):
        for limits in (CheckLimits(), None):  # refused even without the plausibility checks
            with pytest.raises(IdentificationError) as exc:
                fit_armax(u, y, TS, limits=limits)
            assert "the input has no excitation (std " in one_line_refusal(exc)


def test_an_input_at_its_limit_almost_all_the_time_is_refused():
    rng = np.random.default_rng(0)
    u = np.where(rng.random(3000) < 0.95, 0.5, rng.uniform(-0.5, 0.5, 3000))
    with pytest.raises(IdentificationError) as exc:
        fit_armax(u, 0.5 + rng.normal(0, 0.03, 3000), TS)
    assert "the input sits at its +-0.5 rad limit for 95% of the samples" in one_line_refusal(exc)


def test_too_few_samples_are_refused(di_data):
    u, y = di_data
    with pytest.raises(IdentificationError) as exc:
        fit_armax(u[:1000], y[:1000], TS)
    assert "too few samples to identify (1000; need >= 1600)" in one_line_refusal(exc)
    with pytest.raises(ValueError, match="same length"):  # IdentificationError is a ValueError
        fit_armax(u, y[:-1], TS)


def test_a_record_whose_last_part_is_different_fails_validation():
    u, y = closed_loop_double_integrator(2, noise_factor_after=(0.7, 3.0))
    with pytest.raises(IdentificationError) as exc:
        identify_model(u, y, TS)
    assert "validation: the one-step prediction error variance on the last 30 %" in one_line_refusal(exc)
    assert exc.value.check.val_var_ratio > 4 and exc.value.model is not None


def test_identification_is_deterministic(di_data):
    u, y = di_data
    (m1, c1), (m2, c2) = identify_model(u, y, TS), identify_model(u.copy(), y.copy(), TS)
    assert m1 == m2 and json.dumps(c1.as_dict()) == json.dumps(c2.as_dict())


def test_model_json_roundtrip_and_statespace(tmp_path, model_seed0):
    path = tmp_path / "model.json"
    model_seed0.save(path)
    loaded = IdentifiedModel.load(path)
    assert loaded == model_seed0
    ss = loaded.to_statespace()
    A, B, C = loaded.physical()
    assert np.allclose(ss.A, A) and np.allclose(ss.B, B) and ss.dt == loaded.Ts
    # the physical basis: y = first state
    assert np.allclose(C, [[1.0, 0.0]])


@pytest.mark.parametrize(
    "content, message",
    [("{not json", "not valid JSON"), ("[1, 2]", "JSON object"), (json.dumps({"format": "x"}), "not a twinsync model"),
     (json.dumps({"format": "twinsync-model/1", "Ts": 0.01}), "bad model field")],
)
def test_corrupt_model_files_are_rejected_with_a_reason(tmp_path, content, message):
    path = tmp_path / "m.json"
    path.write_text(content)
    with pytest.raises(ValueError, match=message):
        IdentifiedModel.load(path)


def test_missing_model_file(tmp_path):
    with pytest.raises(ValueError, match="not found"):
        IdentifiedModel.load(tmp_path / "nope.json")
