"""The twins' health test and sync alarm (twinsync.monitor.health): the pure monitor on synthetic residuals, hostile
input, and the alarm over a real run with a plant fault."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from twinsync.config import load_config
from twinsync.monitor.health import CLIP, SyncMonitor, Z
from twinsync.scoring.metrics import alarm_metrics
from twinsync.studies.experiment import run

R = 1e-3  # m^2, the paper's sensor noise
TS = 0.01


def feed(mon: SyncMonitor, truth: np.ndarray, y_twin: np.ndarray, rng: np.random.Generator, delay: int = 4):
    """Tick by tick: the twin shows y'_k, the measurement of sample k arrives ``delay`` ticks later."""
    y = truth + rng.normal(0.0, math.sqrt(R), len(truth))
    out = []
    for k in range(len(truth)):
        if k - delay >= 0:
            mon.observe(k - delay, float(y[k - delay]))
        out.append(mon.output(k, float(y_twin[k])))
    return out


def test_in_sync_no_alarm_and_an_offset_raises_then_clears():
    rng = np.random.default_rng(1)
    n, j0, j1, offset = 6000, 2000, 4000, 0.06  # an offset of 6 cm on a ball at 1 m (band 2 cm) from j0 to j1
    truth = np.ones(n)
    twin = truth.copy()
    twin[j0:j1] -= offset
    mon = SyncMonitor(R, TS)
    hs = feed(mon, truth, twin, rng)
    alarm = np.array([h.alarm for h in hs])
    assert not alarm[:j0].any() and not alarm[j1 + 2 * mon.n_window:].any()
    raised = int(np.argmax(alarm))
    # e^ crosses b + Z sigma_m once that share of the window holds the offset (4 ticks of delay first)
    needed = (0.02 + Z * math.sqrt(R / mon.n_window)) / offset
    assert j0 + 4 <= raised <= j0 + 4 + math.ceil(needed * mon.n_window) + 25
    assert alarm[raised:j1].all()  # held while out of sync
    cleared = j1 + int(np.argmin(alarm[j1:]))
    assert j1 < cleared <= j1 + 4 + mon.n_window
    est = np.array([h.sync_est for h in hs[j0 + 300:j1]])
    assert abs(est.mean() - offset) < 3 * math.sqrt(R / mon.n_window)  # the estimate is the offset


@pytest.mark.parametrize("delay", [0, 1, 7])
def test_the_residual_is_against_the_output_of_the_packets_own_tick(delay):
    mon = SyncMonitor(R, TS, window_s=0.05, keep=16)  # 5 samples in the window, 16 past outputs kept
    for k in range(10):
        if k - delay >= 0:
            mon.observe(k - delay, 2.0 * (k - delay))  # y_k = 2k
        h = mon.output(k, 2.0 * k - 0.5)  # y'_k = 2k - 0.5: every residual is +0.5 m (within the clip)
    assert h.sync_est == pytest.approx(min(0.5, CLIP * math.sqrt(R)))
    assert mon.newest == 9 - delay


def test_hostile_samples_are_counted_and_cannot_raise_or_mask_the_alarm():
    rng = np.random.default_rng(2)
    mon = SyncMonitor(R, TS)
    feed(mon, np.ones(300), np.ones(300), rng)
    before = mon.status(299)
    for bad in (math.nan, math.inf, 1e9):
        mon.observe(290, bad)  # not finite / absurd
    mon.observe(280, 1.0)  # a duplicate of an arrived sample
    mon.observe(10**9, 1.0)  # from far beyond the next tick
    mon.observe(10, 1.0)  # older than the outputs kept
    assert mon.rejected == {"bad-value": 3, "duplicate": 1, "future": 1, "too-old": 1}
    assert mon.status(299) == before
    # a huge but finite value for a sample not yet arrived moves the estimate by at most (clip sqrt(R) + the
    # genuine residual) / n from where a genuine value would have left it
    benign = copy.deepcopy(mon)
    benign.observe(299, 1.0)
    mon.observe(299, 1e5)
    h, ok = mon.status(299), benign.status(299)
    assert abs(h.sync_est - ok.sync_est) <= (CLIP + 4) * math.sqrt(R) / mon.n_window and not h.alarm


def test_an_outage_makes_the_health_unknown_and_keeps_the_alarm():
    mon = SyncMonitor(R, TS)
    for k in range(200):  # out of sync by 10 cm
        mon.observe(k, 1.0)
        h = mon.output(k, 0.9)
    assert h.alarm and h.health > 1
    for k in range(200, 200 + mon.keep + 1):  # nothing arrives
        h = mon.output(k, 0.9)
    assert h.health is None and h.sync_est is None and h.alarm


def test_bad_settings_are_refused():
    for r_var in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="sensor-noise variance"):
            SyncMonitor(r_var, TS)


def test_alarm_metrics_on_a_known_series():
    t = np.arange(0, 50, TS)
    ref = np.ones_like(t)
    err = np.where(t < 2.0, 0.1, 0.0) + np.where((t >= 30.0) & (t < 40.0), 0.05, 0.0)  # start-up, then a fault
    alarm = ((t >= 0.5) & (t < 2.5)) | ((t >= 10.0) & (t < 10.2)) | ((t >= 31.0) & (t < 41.0))
    m = alarm_metrics(t, err, ref, alarm, t_fault=30.0)
    assert m["alarms_raised"] == 3 and m["false_alarms"] == 1  # the start-up alarm is not false; the one at 10 s is
    # in sync (the 1 s RMS within 2 cm) from 2.95 s to the fault + 16 samples, and again from 40.84 s; an edge is
    # false once a whole window (1 s) of it has passed
    assert m["in_sync_hours"] == pytest.approx(((30.16 - 3.95) + (50.0 - 41.84)) / 3600, abs=0.015 / 3600)
    # lost sync when the 1 s RMS of 5 cm passes 2 cm: 17 samples in
    assert m["alarm_latency_s"] == pytest.approx(1.0) and m["lost_sync_s"] == pytest.approx(0.16, abs=0.011)
    assert not m["missed_alarm"]
    quiet = alarm_metrics(t, err, ref, np.zeros_like(alarm), t_fault=30.0)
    assert quiet["alarm_latency_s"] is None and quiet["missed_alarm"] and quiet["false_alarms_per_hour"] == 0


def test_a_stuck_actuator_raises_the_alarm_of_a_twin_that_loses_sync(tmp_path):
    """The in-process run of configs/fault-actuator-stuck.toml: before the fault no false alarm; every linear
    twin that loses sync after it (by the truth) raises its alarm, and not before it lost sync."""
    cfg = load_config("configs/fault-actuator-stuck.toml").with_overrides({"scenario.duration_s": 40.0})
    res = run(cfg, archs=("kalman-nowcast", "pid-feedforward"))
    for arch, m in res.metrics.items():
        assert m["false_alarms"] == 0, arch
        if m["lost_sync_s"] is not None:
            assert m["alarm_latency_s"] is not None and m["alarm_latency_s"] >= m["lost_sync_s"], (arch, m)
        h = res.runs[arch].health
        assert np.isnan(h[:50]).all() and np.isfinite(h[200:]).all()  # unknown until half a window arrived
