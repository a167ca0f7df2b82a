"""The streaming scorer (one sample at a time, O(1) state) gives the batch score exactly: random series
(hypothesis) and real runs (a fault run, a run with run-time link changes, a lossy run)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from twinsync.config import RunConfig
from twinsync.experiment import first_fault_s, run_experiment, score
from twinsync.run_log import RunMeta, link_periods, run_result
from twinsync.scenario import PAPER
from twinsync.scoring import LinkPeriods, RunScore, TwinScore

THETA_MAX = 0.5


def stream_score(t, r, y, y_twin, fault_t=None, alarm=None) -> dict:
    s = TwinScore(fault_t, alarm is not None)
    for i in range(len(t)):
        s.add(float(t[i]), float(r[i]), float(y[i]), float(y_twin[i]), bool(alarm[i]) if alarm is not None else False)
    return s.metrics()


def stream_run(t, r, y, u, off, y_twin, alarm, Ts, fault_t, changes):
    s = RunScore(Ts, THETA_MAX, fault_t)
    for k0, label in changes:
        s.links.change(k0, label)
    for i in range(len(t)):
        s.add(float(t[i]), float(r[i]), float(y[i]), float(u[i]), bool(off[i]), float(y_twin[i]), bool(alarm[i]))
    return s.scored()


def assert_same(got: dict, want: dict) -> None:
    assert got == want
    for key, v in want.items():  # == holds for 0.0 == -0.0 and ints against floats: the types must agree too
        assert type(got[key]) is type(v), key


@st.composite
def series(draw):
    n = draw(st.integers(1, 400))
    Ts = draw(st.sampled_from([0.01, 0.02, 0.1]))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    t = np.arange(n) * Ts
    r = rng.uniform(-1, 1, n) * 10.0 ** rng.integers(-6, 1, n)
    y = r + rng.standard_normal(n) * draw(st.sampled_from([0.0, 1e-3, 0.1]))
    scale = draw(st.sampled_from([0.0, 1e-4, 1e-2, 1.0]))
    y_twin = r + rng.standard_normal(n) * scale * np.exp(-t / max(t[-1], Ts))  # some settle, some do not
    alarm = rng.random(n) < draw(st.sampled_from([0.0, 0.05, 0.5, 1.0]))
    if draw(st.booleans()):  # runs of alarm
        alarm = np.repeat(alarm[::10], 10)[:n]
    fault_t = draw(st.one_of(st.none(), st.floats(0, float(t[-1]) + 1.0)))
    return t, r, y, y_twin, alarm, fault_t


@settings(max_examples=150, deadline=None)
@given(series())
def test_the_stream_scores_random_series_like_the_batch(s):
    t, r, y, y_twin, alarm, fault_t = s
    assert_same(stream_score(t, r, y, y_twin, fault_t, alarm), score(t, r, y, y_twin, fault_t, alarm))
    assert_same(stream_score(t, r, y, y_twin, fault_t), score(t, r, y, y_twin, fault_t))


@settings(max_examples=60, deadline=None)
@given(series(), st.lists(st.tuples(st.integers(0, 500), st.sampled_from(["a", "b", "c"])), max_size=5))
def test_the_stream_splits_link_periods_like_the_batch(s, changes):
    t, r, _, y_twin, _, _ = s
    Ts = float(t[1] - t[0]) if len(t) > 1 else 0.01
    lp = LinkPeriods(Ts)
    for k0, label in changes:
        lp.change(k0, label)
    for i in range(len(t)):
        lp.add(float(t[i]), float(r[i]) - float(y_twin[i]))
    assert lp.periods() == link_periods(t, r, y_twin, Ts, changes)


@pytest.fixture(scope="module")
def real_runs(model_seed0):
    """Three real in-process runs (the kalman and the controller-copy twin): a plant fault, a lossy netem link, the
    default link (2.5 % loss); 12 s each."""
    base = RunConfig(seed=5, scenario=PAPER.with_duration(12.0))
    cfgs = {
        "fault": base.with_overrides({"faults": [{"kind": "mass", "t_s": 6.0, "value": 2.0}]}),
        "loss": base.with_overrides({"network.loss": 0.3}),
        "netem": base.with_network_profile("wifi-bursty"),
    }
    return {name: (cfg, run_experiment(cfg, model_seed0, ("kalman", "controller-copy"))) for name, cfg in cfgs.items()}


@pytest.mark.parametrize("name", ["fault", "loss", "netem"])
def test_the_stream_scores_real_runs_like_the_batch(real_runs, model_seed0, name):
    cfg, ref = real_runs[name]
    tr, Ts = ref.trace, cfg.plant.Ts
    changes = [(0, "start")] + ([(300, "bad"), (700, "good"), (700, "better")] if name == "netem" else [])
    for arch, run in ref.runs.items():
        got = stream_run(tr.t, tr.r, tr.y, tr.u, tr.off_beam, run.y_twin, run.alarm, Ts, first_fault_s(cfg), changes)
        assert_same(got.metrics, ref.metrics[arch])  # the in-process experiment's numbers, exactly
        want = run_result(RunMeta(config=cfg, arch=arch), model_seed0, arch, tr.t, tr.r, tr.y, tr.u, tr.off_beam,
                          run.y_twin, 0, alarm=run.alarm, net_changes=changes)
        assert want["architectures"][arch] == got.metrics
        assert want["plant"] == {"saturation_fraction": got.saturation_fraction, **got.beam}
        assert want["samples"] == got.samples == len(tr.t)
        assert want.get("link_periods", got.link_periods[:1]) == got.link_periods
    if name == "fault":
        assert ref.metrics["kalman"]["resync_time_s"] is not None or ref.metrics["kalman"]["lost_sync_s"] is None
    if name == "loss":
        assert ref.runs["kalman"].lost.mean() > 0.2
