"""A run whose plant has no truth (a PLC's edge: u and y alone) scored against its measured y: the evaluator's core
(EvaluatorNode, reference "measured") pairs the twin's output with the uplink, one by one and in lockstep batches,
with the numbers of the batch scoring on r := y; a truth sample in such a run is refused; the run is complete
without one; the result says what it was scored against and has no bound. Pure cores, no Zenoh."""

from __future__ import annotations

import numpy as np
import pytest

from tests.test_evaluator_batch import T0, Ts, streams
from twinsync.config import EdgeConfig, OpcuaEdgeConfig, RunConfig
from twinsync.nodes import EvaluatorNode
from twinsync.report.table import format_table
from twinsync.scoring.metrics import score
from twinsync.scoring.result import to_json
from twinsync.wire.messages import Control, ErrorSample, TruthSample

N = 600


def _node(reference: str = "measured") -> EvaluatorNode:
    node = EvaluatorNode(Ts, now=0.0, clock="lockstep", arch="kalman", reference=reference)
    node.record(Control("p0", "start", {"n": N, "Ts": Ts, "t0_ns": T0, "clock": "lockstep"}), 0.0)
    return node


def _take(node: EvaluatorNode, msgs: list, batch: bool) -> list:
    """Each message checked and recorded (or the batch taken whole); the error samples derived."""
    if batch:
        got = node.take_batch(msgs, 1.0, T0)
        assert got is not None  # the usual course of a run: taken as a whole
        if got.errors is None:
            return []
        return list(zip(got.errors.k, got.errors.e_true, got.errors.e_measured, strict=True))
    out = []
    for m in msgs:
        assert node.check(m, 1.0) is None
        out += [(d.k, d.e_true, d.e_measured) for d in node.record(m, 1.0, T0) if type(d) is ErrorSample]
    return out


@pytest.mark.parametrize("batch", [False, True])
def test_the_twin_is_scored_against_the_measured_y(batch):
    s = streams(N, seed=4, alarm_ks={100, 350}, lost={7, 8, 300})
    node = _node()
    errors = []
    for a in range(0, N, 100):  # the plant's uplink a batch ahead of the twin's output, as in a run
        errors += _take(node, s["uplink"][a:a + 100], batch)
        errors += _take(node, s["twin"][a:a + 100], batch)
    for m in s["link"] + s["cloud"]:
        node.record(m, 1.0, T0)
    node.record(Control("p0", "end", {"n": N}), 2.0)
    y = np.array([m.y for m in s["uplink"]])
    y_twin = np.array([m.y for m in s["twin"]])
    assert [k for k, _, _ in errors] == list(range(N))
    assert [e for _, e, _ in errors] == (y - y_twin).tolist() == [e for _, _, e in errors]
    assert node.complete("lockstep")  # no truth came, none was awaited
    assert node.logged["truth"] == 0 and node.counts()["lost"] == {"uplink": 0}
    assert "lost uplink 0 |" in node.counts_line()
    got = node.finish().metrics
    t = np.arange(N) * Ts
    want = score(t, y, y, y_twin, None, np.array([m.alarm for m in s["twin"]]),
                 np.array([m.fault for m in s["twin"]]))
    assert got.mean_abs_error_true == want.mean_abs_error_true == got.mean_abs_error_measured
    assert got.settling_time_s == want.settling_time_s and got.rms_error_true == want.rms_error_true


def test_a_truth_sample_in_a_run_without_truth_is_refused():
    node = _node()
    truth = TruthSample("p0", 3, 3 * Ts, 0.1, 0.0, 0.0, 0.1, 0.1, False)
    why = node.check(truth, 1.0)
    assert why is not None and why.code == "no-truth" and "measured y" in why
    assert _node("truth").check(truth, 1.0) is None  # the same sample in a run with truth: taken
    with pytest.raises(ValueError, match="reference"):
        EvaluatorNode(Ts, reference="estimated")


def test_a_run_with_truth_still_waits_for_it():
    s = streams(50, seed=1, alarm_ks=set(), lost=set())
    node = EvaluatorNode(Ts, now=0.0, clock="lockstep", arch="kalman")
    node.record(Control("p0", "start", {"n": 50, "Ts": Ts, "t0_ns": T0, "clock": "lockstep"}), 0.0)
    for m in s["uplink"] + s["twin"] + s["link"] + s["cloud"]:
        node.record(m, 1.0, T0)
    node.record(Control("p0", "end", {"n": 50}), 2.0)
    assert not node.complete("lockstep") and node.scored == 0  # the truth is the reference: nothing paired


def test_the_configuration_says_the_reference_and_the_result_says_it_too(model_seed0):
    plc = RunConfig(edge=EdgeConfig(OpcuaEdgeConfig()))  # u and y alone
    sim = RunConfig(edge=EdgeConfig(OpcuaEdgeConfig(**{s: f"ns=2;s=twinsync.{s}" for s in
                                                       ("r", "rdot", "setpoint", "off_beam")})))
    assert plc.reference == "measured" and sim.reference == "truth" == RunConfig().reference
    assert EvaluatorNode.of_run(plc).reference == "measured"
    from twinsync.logs.run_log import RunMeta, result_of

    node = _node()
    s = streams(200, seed=2, alarm_ks=set(), lost=set())
    for m in s["uplink"][:200] + s["twin"][:200]:
        node.record(m, 1.0, T0)
    model = model_seed0
    res = result_of(RunMeta(config=plc, arch="kalman"), model, "kalman", node.finish(), 0)
    obj = to_json(res)
    assert obj["reference"] == "measured" and obj["bound"] == {}
    assert "bound_ratio" not in obj and "headline" not in obj  # no bound is this plant's: no ratio to it
    table = format_table(obj)
    assert "mean|e| vs y" in table and "scored against the measured y" in table and "bound (c)" not in table
    res_sim = result_of(RunMeta(config=sim, arch="kalman"), model, "kalman", node.finish(), 0)
    assert "reference" not in to_json(res_sim) and to_json(res_sim)["bound"]  # with truth: as before
