import numpy as np
import pytest

from twinsync.scoring.metrics import error_metrics, moving_rms, settling_time

T = np.arange(0, 10, 0.01)


def test_constant_error():
    ref = np.ones_like(T)
    m = error_metrics(T, ref, ref - 0.01, after_s=5.0)
    assert m.mean_abs == pytest.approx(0.01)
    assert m.rms == pytest.approx(0.01)
    assert m.max_abs_after == pytest.approx(0.01)
    assert m.settling_time_s == pytest.approx(0.0)  # 1 % is inside the 2 % band from the start


def test_exponential_decay_settles_where_it_enters_the_band():
    ref = np.ones_like(T)
    e = 0.5 * np.exp(-T)  # |e| <= 0.02 from t = ln(25) = 3.219 s
    st = settling_time(T, e, ref)
    assert st == pytest.approx(np.log(25), abs=0.011)


def test_never_when_outside_in_the_final_second():
    ref = np.ones_like(T)
    e = np.zeros_like(T)
    e[-50] = 0.1
    assert settling_time(T, e, ref) is None


def test_robust_settling_ignores_a_single_spike():
    ref = np.ones_like(T)
    e = 0.5 * np.exp(-T)
    e[600] = 0.05  # one spike at t = 6 s
    m = error_metrics(T, ref, ref - e)
    assert m.settling_time_s == pytest.approx(6.01)
    assert m.settling_time_robust_s < 4.0


def test_moving_rms_of_a_constant_and_a_step():
    assert np.allclose(moving_rms(np.full(50, 3.0), 10), 3.0)
    x = np.r_[np.zeros(10), np.ones(10)]
    assert moving_rms(x, 10)[-1] == pytest.approx(1.0)
    assert moving_rms(x, 10)[14] == pytest.approx(np.sqrt(5 / 10))


def test_band_is_relative_to_the_reference():
    ref = np.full_like(T, 10.0)  # 2 % of 10 m = 0.2 m
    m = error_metrics(T, ref, ref - 0.15)
    assert m.settling_time_s == pytest.approx(0.0)
    m = error_metrics(T, ref, ref - 0.25)
    assert m.settling_time_s is None


def test_no_samples_is_an_error():
    with pytest.raises(ValueError):
        error_metrics(np.array([]), np.array([]), np.array([]))
