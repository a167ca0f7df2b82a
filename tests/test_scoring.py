"""The streaming scorer (one sample at a time, O(1) state) gives the batch score exactly: random series
(hypothesis) and real runs (a fault run, a run with run-time link changes, a lossy run)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from twinsync.config import RunConfig
from twinsync.logs.run_log import RunMeta, link_periods, run_result
from twinsync.nodes import EvaluatorNode
from twinsync.plant.faults import first_fault_s
from twinsync.plant.scenario import PAPER
from twinsync.scoring.metrics import score
from twinsync.scoring.streaming import LinkPeriods, RunScore, TwinScore
from twinsync.studies.experiment import run_experiment
from twinsync.wire.messages import Control, TruthSample, TwinSample

THETA_MAX = 0.5


def stream_score(t, r, y, y_twin, fault_t=None, alarm=None, fault=None) -> dict:
    s = TwinScore(fault_t, alarm is not None, detector=fault is not None)
    for i in range(len(t)):
        s.add(float(t[i]), float(r[i]), float(y[i]), float(y_twin[i]), bool(alarm[i]) if alarm is not None else False,
              bool(fault[i]) if fault is not None else False)
    return s.metrics()


def stream_run(t, r, y, u, off, y_twin, alarm, Ts, fault_t, changes, fault):
    s = RunScore(Ts, THETA_MAX, fault_t, detector=True)
    for k0, label in changes:
        s.links.change(k0, label)
    for i in range(len(t)):
        s.add(float(t[i]), float(r[i]), float(y[i]), float(u[i]), bool(off[i]), float(y_twin[i]), bool(alarm[i]),
              bool(fault[i]))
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
    fault = np.roll(alarm, 3)  # a fault detector's flag: another bool series
    assert_same(stream_score(t, r, y, y_twin, fault_t, alarm, fault), score(t, r, y, y_twin, fault_t, alarm, fault))


@settings(max_examples=60, deadline=None)
@given(series(), st.lists(st.tuples(st.integers(0, 500), st.sampled_from(["a", "b", "c"]), st.integers(0, 400)),
                          max_size=5), st.integers(1, 40))
def test_the_stream_splits_link_periods_like_the_batch(s, changes, delay):
    """Changes arrive during the run (at sample ``at``), some later than their k0: taken while no sample from
    k0 on was counted yet (``delay`` samples after scoring), refused after that."""
    t, r, _, y_twin, _, _ = s
    Ts = float(t[1] - t[0]) if len(t) > 1 else 0.01
    lp = LinkPeriods(Ts, delay)
    taken = []
    for i in range(len(t) + 1):
        for k0, label, at in changes:
            if at == i or (i == len(t) and at > i):
                if lp.accepts(k0):
                    lp.change(k0, label)
                    taken.append((k0, label))
                else:
                    assert lp.counted_k >= k0
        if i < len(t):
            lp.add(float(t[i]), float(r[i]) - float(y_twin[i]))
    assert lp.periods() == link_periods(t, r, y_twin, Ts, taken)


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
        got = stream_run(tr.t, tr.r, tr.y, tr.u, tr.off_beam, run.y_twin, run.alarm, Ts, first_fault_s(cfg), changes,
                         run.fault)
        assert_same(got.metrics, ref.metrics[arch])  # the in-process experiment's numbers, exactly
        want = run_result(RunMeta(config=cfg, arch=arch), model_seed0, arch, tr.t, tr.r, tr.y, tr.u, tr.off_beam,
                          run.y_twin, 0, alarm=run.alarm, net_changes=changes, fault=run.fault)
        assert want["architectures"][arch] == got.metrics
        assert want["plant"] == {"saturation_fraction": got.saturation_fraction, **got.beam}
        assert want["samples"] == got.samples == len(tr.t)
        assert want.get("link_periods", got.link_periods[:1]) == got.link_periods
    if name == "fault":
        assert ref.metrics["kalman"]["resync_time_s"] is not None or ref.metrics["kalman"]["lost_sync_s"] is None
    if name == "loss":
        assert ref.runs["kalman"].lost.mean() > 0.2


def _truth(k: int, rng) -> TruthSample:
    r = 0.3 + 0.1 * math.sin(0.05 * k)
    y = r + 0.01 * float(rng.standard_normal())
    return TruthSample("p0", k, k * 0.01, r, 0.0, float(rng.uniform(-0.6, 0.6)), y, 0.3, bool(rng.random() < 0.01))


def _twin(k: int, rng) -> TwinSample:
    y = 0.3 + 0.1 * math.sin(0.05 * k) + 0.02 * float(rng.standard_normal())
    return TwinSample("p0", "kalman", k, k * 0.01, y, k, 0, alarm=bool(rng.random() < 0.2))


def test_the_evaluator_pairs_in_bounded_memory_and_scores_what_the_log_holds():
    """Truth and twin output shuffled within a few samples, twin outputs missing (a gap of 300: a dead twin),
    duplicates and late copies: the node holds at most pair_window + reorder samples, refuses what it can no
    longer pair, and its streamed score is the batch score of the truth/twin pairs it took (what the log holds)."""
    rng = np.random.default_rng(11)
    n, W, R = 3000, 200, 8
    ev = EvaluatorNode(0.01, now=0.0, clock="lockstep", pair_window=W, reorder=R)
    ev.record(Control("p0", "start", {"n": n, "Ts": 0.01, "t0_ns": 0}), 0.0)
    msgs = []
    for k in range(n):
        msgs.append((k + rng.uniform(0, 4), _truth(k, rng)))
        if not (1000 <= k < 1300 or rng.random() < 0.02):
            msgs.append((k + rng.uniform(0, 4), _twin(k, rng)))
        if rng.random() < 0.01:
            msgs.append((k + rng.uniform(0, 30), msgs[-1][1]))  # a duplicate, maybe late
    msgs.append((n + 100, _twin(1100, rng)))  # its index long given up
    taken_truth, taken_twin, refused = {}, {}, 0
    for _, m in sorted(msgs, key=lambda x: x[0]):
        if ev.check(m) is not None:
            refused += 1
            continue
        (taken_truth if isinstance(m, TruthSample) else taken_twin)[m.k] = m
        ev.record(m, 1.0)
        assert len(ev._truth_wait) + len(ev._twin_wait) <= 2 * (W + R)
    assert refused >= 1 and ev.too_late >= 1 and sum(ev.duplicates.values()) >= 1
    got = ev.finish()
    ks = sorted(taken_truth.keys() & taken_twin.keys())
    t = np.array([taken_truth[k].t for k in ks])
    r, y, u = (np.array([getattr(taken_truth[k], f) for k in ks]) for f in ("r", "y", "u"))
    y_twin = np.array([taken_twin[k].y for k in ks])
    alarm = np.array([taken_twin[k].alarm for k in ks])
    assert got.samples == len(ks) < n and ev.unpaired == n - len(ks)
    assert_same(got.metrics, score(t, r, y, y_twin, None, alarm))
    assert ev.held_max <= 2 * (W + R) and ev.counts()["scored"] == len(ks)
