"""Lockstep flow control (twinsync.nodes.credit) and the lockstep batch and credit messages (twinsync.wire.messages)."""

from __future__ import annotations

import json

import pytest

from twinsync.config import ConfigError, RunConfig
from twinsync.nodes.credit import CreditGate, CreditGrant
from twinsync.wire.messages import (
    MAX_BATCH,
    Keys,
    UplinkSample,
    WireError,
    decode,
    decode_batch,
    decode_credit,
    encode,
    encode_batch,
    encode_credit,
)


def test_the_gate_holds_the_plant_to_its_grant_and_a_later_grant_supersedes_a_lost_one():
    gate = CreditGate(window=8, stall_s=1.0)
    assert gate.may_send(8, now=0.0) and not gate.may_send(9, now=0.0)  # W samples before any grant
    gate.grant(20, now=0.1)  # the grant for 16 was lost: this one covers it
    assert gate.may_send(16, 0.1) and gate.may_send(20, 0.1) and not gate.may_send(21, 0.1)
    gate.grant(12, now=0.2)  # an older grant, late: changes nothing
    assert gate.granted == 20 and gate.stalls == 0


def test_a_gate_without_a_new_grant_for_stall_s_goes_on_by_one_batch_and_counts_it():
    gate = CreditGate(window=4, stall_s=1.0)
    assert not gate.may_send(8, now=10.0)  # waiting from 10.0
    gate.grant(6, now=10.6)  # a grant, not enough: the wait starts again from it
    assert not gate.may_send(8, now=11.2) and gate.stalls == 0
    assert gate.may_send(8, now=11.6) and gate.stalls == 1 and gate.granted == 8  # 1 s without a grant
    assert not gate.may_send(12, now=11.7)  # the next batch waits again


def test_the_grant_follows_progress_plus_the_window_and_repeats_on_a_timer():
    grants = CreditGrant(window=100, regrant_s=0.25)
    assert grants.due(0, now=0.0) == 100
    assert grants.due(0, now=0.1) is None  # nothing new, not yet time to repeat
    assert grants.due(64, now=0.2) == 164  # grown: at once
    assert grants.due(10, now=0.3) is None  # a lower progress never lowers a grant
    assert grants.due(10, now=0.5) == 164  # repeated after regrant_s (a lost grant is made good)


def test_a_batch_carries_each_message_as_its_own_bytes():
    ups = [encode(UplinkSample("p0", k, k * 0.01, 0.1 * k, 0.2, 7 + k)) for k in range(5)]
    batch = decode_batch(encode_batch("p0", "uplink", ups))
    assert batch.plant == "p0" and batch.stream == "uplink"
    assert [bytes(raw) for raw in batch.items] == ups  # what the evaluator logs: byte for byte the single messages
    assert [decode(bytes(raw), UplinkSample) for raw in batch.items] == [decode(p) for p in ups]


@pytest.mark.parametrize("payload, pattern", [
    (b"not json", "not JSON"),
    (b"{}", "missing required field"),
    (b'{"type":"batch","plant":"p0","stream":"error","items":[],"v":1}', "stream"),
    (b'{"type":"batch","plant":"p0","stream":"uplink","items":[],"v":2}', "version"),
    (b'{"type":"batch","plant":"p0","stream":"uplink","items":[]}', "version"),
    (b'{"type":"batch","plant":"p0","stream":"uplink","items":[],"v":1,"x":0}', "unknown field"),
    (b'{"type":"batch","plant":"p0","stream":"uplink","items":{},"v":1}', "Expected `array`"),
    (b'{"type":"batch","plant":"p0","stream":"uplink","items":[' + b",".join([b"1"] * (MAX_BATCH + 1)) + b'],"v":1}',
     "length"),
])
def test_a_malformed_batch_envelope_is_refused_in_one_line(payload, pattern):
    with pytest.raises(WireError, match=pattern) as e:
        decode_batch(payload)
    assert "\n" not in str(e.value)


def test_credit_round_trip_and_refusals():
    assert decode_credit(encode_credit("p0", 640)).upto == 640
    for bad in (b"[]", b'{"type":"credit","plant":"p0","upto":-1,"v":1}', b'{"type":"credit","plant":"p0","v":1}',
                b'{"type":"credit","plant":"p0","upto":1.5,"v":1}', b'{"type":"credit","plant":"p0","upto":3}'):
        with pytest.raises(WireError):
            decode_credit(bad)


def test_batch_and_window_come_from_the_configuration_validated():
    cfg = RunConfig().with_overrides({"lockstep.batch": 8, "lockstep.window": 8})
    assert (cfg.lockstep.batch, cfg.lockstep.window) == (8, 8)
    assert RunConfig.from_dict(json.loads(cfg.to_json())) == cfg
    for bad, key in (({"lockstep.batch": 0}, "lockstep.batch"), ({"lockstep.batch": MAX_BATCH + 1}, "lockstep.batch"),
                     ({"lockstep.batch": 64, "lockstep.window": 63}, "lockstep.window")):
        with pytest.raises(ConfigError, match=key):
            RunConfig().with_overrides(bad)
    keys = Keys("ns", "p0")
    assert keys.batch("truth") == "ns/p0/batch/truth" and keys.credit == "ns/p0/credit"
    with pytest.raises(ValueError):
        keys.batch("error")


def test_the_evaluators_credit_follows_the_twin_and_the_truth_once_the_twin_is_silent():
    from twinsync.nodes import EvaluatorNode
    from twinsync.wire.messages import Control, TruthSample, TwinSample

    ev = EvaluatorNode(0.01, now=0.0, clock="lockstep", arch="kalman")
    ev.record(Control("p0", "start", {"n": 100, "t0_ns": 0, "clock": "lockstep"}), 0.0)
    assert ev.credit_progress(0.0, 2.0) == 0  # nothing of the twin yet: nothing beyond W is granted
    for k in range(10):
        ev.record(TruthSample("p0", k, k * 0.01, 0.5, 0.0, 0.0, 0.5, 0.5, False), 0.0)
    for k in range(3):
        ev.record(TwinSample("p0", "kalman", k, k * 0.01, 0.5, k, 1), 0.5)
    assert ev.credit_progress(2.0, 2.0) == 3  # the twin's output: three samples
    assert ev.credit_progress(2.5, 2.0) == 10  # silent for 2 s (a proxy outage stopped it): the truth's
