"""The fault detector (twinsync.monitor.fault): its core on known innovation sequences (white: false detections
within the stated bound; a step in mean or variance: detected within the computed number of samples), the scalar
detector against the batch core, the threshold's check, and /fault of a lockstep run equal to the in-process run's."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tests.system import one_line_error, run_system, twinsync
from twinsync.config import FaultConfig, PlantConfig, RunConfig, TwinConfig
from twinsync.logs.run_log import load_run
from twinsync.monitor.fault import (
    N_CUSUMS,
    VAR_RATIO,
    FaultDetector,
    cusum_batch,
    detection_samples,
    threshold_for,
)
from twinsync.studies.experiment import run_experiment
from twinsync.twins import linear2 as lin

H = TwinConfig().fault_threshold


def _edges(flag: np.ndarray) -> np.ndarray:
    return flag & ~np.concatenate([np.zeros((flag.shape[0], 1), bool), flag[:, :-1]], axis=1)


def test_the_default_threshold_is_the_stated_rate():
    assert H == pytest.approx(threshold_for(0.1, PlantConfig().Ts), abs=0.05)  # 0.1 false detections per hour
    assert threshold_for(1.0, 0.01) < H < threshold_for(0.01, 0.01)


@pytest.mark.parametrize("h", [4.0, 6.0, H])
def test_white_innovations_raise_no_more_than_the_bound(h):
    """Lorden: each CUSUM's mean run to a false alarm is at least e^h samples, so the three raise at most
    3 e^-h per sample; over 10^6 white N(0, 1) samples the count stays below it (at the default h: none)."""
    z = np.random.default_rng(11).standard_normal((100, 10_000))
    _, flag = cusum_batch(z, h)
    false = int(_edges(flag).sum())
    assert false <= z.size * N_CUSUMS * math.exp(-h)
    assert (false > 0) == (h < 8)  # a low threshold does raise: the count is a real count


@pytest.mark.parametrize("kind", ["mean", "variance"])
def test_a_step_is_detected_within_the_computed_samples(kind):
    rng = np.random.default_rng(5)
    b, j0, n = 200, 300, 600
    z = rng.standard_normal((b, n))
    if kind == "mean":
        z[:, j0:] += 1.0  # by one standard deviation
        expect = detection_samples(H, 1.0)
    else:
        z[:, j0:] *= 2.0  # variance x 4: the NIS CUSUM's drift (1 - 1/r) 4 / 2 - ln(r) / 2 per sample
        expect = H / (0.5 * (1 - 1 / VAR_RATIO) * 4.0 - 0.5 * math.log(VAR_RATIO))
    _, flag = cusum_batch(z, H)
    assert not flag[:, :j0].any()
    delay = np.argmax(flag[:, j0:], axis=1)
    assert flag[:, j0:].any(axis=1).all()
    assert np.median(delay) <= 1.25 * expect and delay.max() <= 3 * expect, (np.median(delay), expect)


def _double_integrator(Ts: float = 0.01, K: float = -0.21) -> lin.Coeffs:
    return lin.Coeffs(1.0, Ts, 0.0, 1.0, 0.5 * K * Ts * Ts, K * Ts, 1.0, 0.0, 0.0)


def test_the_scalar_detector_whitens_and_is_the_batch_core():
    """On the model's own data (process and sensor noise, 5 % lost, some packets late) the detector's
    innovations are white N(0, 1); its flag after each is the batch core's on those innovations."""
    rng = np.random.default_rng(2)
    m, q, r, n = _double_integrator(), 5e-6, 1e-3, 12_000
    det = FaultDetector(m, q, r, 6.0)  # low enough to raise now and then
    x0 = x1 = 0.0
    zs, flags = [], []
    late = None
    for k in range(n):
        u = 0.3 * math.sin(0.01 * k) + 2.0 * x0 + 4.0 * x1  # stable: the acceleration is K u, K < 0
        y = x0 + rng.normal(0, math.sqrt(r))
        if rng.random() < 0.05:
            late = (k, u, y)  # lost now; delivered after the next one (too old: not tested)
        else:
            zs.append(det.observe(k, u, y))
            flags.append(det.fault)
            if late is not None:
                assert det.observe(*late) is None
                late = None
        x0, x1 = lin.advance(x0, x1, u, m)
        x1 += rng.normal(0, math.sqrt(q))
    assert zs[0] is None and det.skipped > 0
    z = np.array(zs[1:], float)
    assert abs(z.mean()) < 0.05 and 0.94 < z.var() < 1.06
    _, flag = cusum_batch(z[None, :], 6.0)
    assert np.array_equal(flag[0], np.array(flags[1:])) and flag.any()


def test_a_threshold_not_above_zero_is_refused():
    one_line_error(twinsync("config", "show", "--set", "twin.fault_threshold=0"), "twin.fault_threshold", "> 0")
    with pytest.raises(ValueError, match="positive threshold"):
        FaultDetector(_double_integrator(), 5e-6, 1e-3, -1.0)


def test_lockstep_fault_events_equal_the_in_process_run(tmp_path, model_file, model_seed0):
    """A 0.3 m sensor bias at 2 s (a jump of ~9 innovation standard deviations): the lockstep services log /fault
    where the in-process run's detector changed, and the evaluator scores it as the in-process run does."""
    cfg = RunConfig.from_dict({"clock": "lockstep", "scenario": {"duration_s": 4.0}})
    cfg = RunConfig(**{**cfg.__dict__, "faults": (FaultConfig("sensor-bias", 2.0, 0.3),)})
    codes, _, log, _ = run_system(tmp_path, model_file, config=cfg)
    assert set(codes.values()) == {0}, codes
    ref = run_experiment(cfg, model_seed0, ("kalman",))
    fault = ref.runs["kalman"].fault
    changes = np.flatnonzero(fault != np.concatenate([[False], fault[:-1]]))
    run = load_run(log)
    events = [(o["k"], o["raised"]) for _, _, o in run.log.messages("/fault")]
    assert events == [(int(k), bool(fault[k])) for k in changes] and events and events[0][1]
    assert np.array_equal(run.fault, fault)
    keys = ("detections", "false_detections", "fault_free_hours", "detection_latency_s", "missed_detection")
    got, want = run.result().architectures["kalman"], ref.metrics["kalman"]
    assert [got[k] for k in keys] == [want[k] for k in keys] and want["detection_latency_s"] < 0.2
