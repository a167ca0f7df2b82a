"""The plant's own stream going on after a gap longer than the window (an edge's source back after an outage): the
evaluator's and the proxy's cores take it again -- authenticated at once, otherwise once the stream was silent
RESUME_SILENCE_S -- and refuse a far-ahead index while the stream flows (a forgery). Pure cores, no Zenoh."""

from __future__ import annotations

import pytest

from tests.reference_links import FixedDelayBernoulli
from twinsync.limits import RESUME_SILENCE_S
from twinsync.nodes import EvaluatorNode, LockstepClock, ProxyNode
from twinsync.nodes.clock import Rejected
from twinsync.seeds import rng_for
from twinsync.wire.messages import Control, TruthSample, UplinkSample

Ts, N, W = 0.01, 1000, 64


def _uplink(k: int) -> UplinkSample:
    return UplinkSample("p0", k, k * Ts, 0.01, 0.1, 10**9 + k)


def _truth(k: int) -> TruthSample:
    return TruthSample("p0", k, k * Ts, 0.1, 0.0, 0.01, 0.1, 0.1, False)


@pytest.mark.parametrize("make", [_uplink, _truth])
@pytest.mark.parametrize("authenticated", [False, True])
def test_the_evaluator_takes_the_plants_stream_again_after_a_gap(make, authenticated):
    node = EvaluatorNode(Ts, now=0.0, clock="realtime", authenticated=authenticated)
    node.record(Control("p0", "start", {"n": N, "Ts": Ts, "t0_ns": 0, "clock": "realtime"}), 0.0)
    for k in range(100):
        assert node.check(make(k), 1.0) is None
        node.record(make(k), 1.0)
    ahead = make(100 + 3 * W)  # beyond the window
    why = node.check(ahead, 1.0 + RESUME_SILENCE_S / 2)  # the stream flowing still
    assert (why is None) == authenticated  # a MAC proves it the plant's; else a forgery ahead of a flowing stream
    assert node.check(ahead, 1.0 + RESUME_SILENCE_S) is None  # silent long enough: the plant going on
    assert node.check(make(N), 1.0 + RESUME_SILENCE_S).code == "outside-run"  # never beyond the run


@pytest.mark.parametrize("authenticated", [False, True])
def test_the_proxy_takes_the_plants_stream_again_after_a_gap(authenticated):
    proxy = ProxyNode(FixedDelayBernoulli(rng_for(1, "link"), 0.02, 0.0), LockstepClock(Ts), W)
    for k in range(100):
        assert not isinstance(proxy.on_uplink(_uplink(k), k), Rejected)
    k = 100 + 3 * W
    flowing = proxy.go_on_to(N, authenticated, RESUME_SILENCE_S / 2)
    assert (flowing is not None) == authenticated
    refused = proxy.on_uplink(_uplink(k), k, go_on=None)
    assert isinstance(refused, Rejected) and refused.reason.code == "future"
    sent = proxy.on_uplink(_uplink(k), k, go_on=proxy.go_on_to(N, authenticated, RESUME_SILENCE_S))
    assert not isinstance(sent, Rejected) and proxy.newest == k
    assert isinstance(proxy.on_uplink(_uplink(N + W), N + W, go_on=proxy.go_on_to(N, True, 9.0)), Rejected)
    assert proxy.go_on_to(0, True, 9.0) is None  # no run yet: nowhere to go on to


def test_a_fate_that_overtakes_the_first_sample_after_a_gap_is_taken():
    """The proxy's link fate of the plant's first sample after a gap may reach the evaluator before that sample does
    (it comes straight from the plant): with the uplink silent RESUME_SILENCE_S it is taken (authenticated); while
    the uplink flows, a fate beyond it (+ W) is ``future`` as ever."""
    from twinsync.wire.messages import LinkEvent

    def link(k: int) -> LinkEvent:
        return LinkEvent("p0", k, k * Ts, False, 0.02, 10**9 + k, 10**9 + k + 2 * 10**7)

    node = EvaluatorNode(Ts, now=0.0, clock="realtime", authenticated=True)
    node.record(Control("p0", "start", {"n": N, "Ts": Ts, "t0_ns": 0, "clock": "realtime"}), 0.0)
    for k in range(100):
        node.record(_uplink(k), 1.0)
        node.record(link(k), 1.0)
    ahead = link(100 + 3 * W)
    assert node.check(ahead, 1.0 + RESUME_SILENCE_S / 2).code == "future"  # the plant flowing: not yet sent
    assert node.check(ahead, 1.0 + RESUME_SILENCE_S) is None  # the plant silent: back, its sample on the way


def test_twin_outputs_for_a_gap_that_come_after_it_are_logged_not_refused():
    """Lockstep: the twin steps through a plant's gap (the proxy frames each tick), and its outputs for those ticks
    reach the evaluator after the plant's stream has gone on. The indices had no reference: taken (logged), never
    scored, not counted as refused; an output for an index given up with its reference there is ``too-old``."""
    from twinsync.wire.messages import TwinSample

    def twin(k: int) -> TwinSample:
        return TwinSample("p0", "kalman", k, k * Ts, 0.1, k, 10**9 + k, 0.5, 0.001, False, False)

    node = EvaluatorNode(Ts, now=0.0, clock="lockstep", arch="kalman", reference="measured", authenticated=True)
    node.record(Control("p0", "start", {"n": N, "Ts": Ts, "t0_ns": 0, "clock": "lockstep"}), 0.0)
    for k in [*range(100), *range(300, 500)]:  # the plant back after a gap of 200 samples
        assert node.check(_uplink(k), 3.0) is None
        node.record(_uplink(k), 3.0)
    for k in [*range(400), *range(410, 500)]:  # the twin's outputs, the gap's too; none for 400..409
        assert node.check(twin(k), 3.0) is None, k
        node.record(twin(k), 3.0)
    why = node.check(twin(405), 3.0)  # given up with its reference there (the twin 64 past it): as ever
    assert why is not None and why.code == "too-old"
    node.finish()
    assert node.scored == 100 + 100 + 90 and node.unpaired == 200 + 10 and node.too_late == 1
    assert node.logged["twin"] == 490


def test_the_gaps_remembered_are_bounded_to_the_newest():
    from twinsync.nodes.evaluator_node import UNREFERENCED_KEPT

    node = EvaluatorNode(Ts, now=0.0)
    for g in range(3 * UNREFERENCED_KEPT):  # that many gaps of two samples, one sample apart
        node._unreference(3 * g)
        node._unreference(3 * g + 1)
    kept = node._unreferenced
    assert kept.n_windows == UNREFERENCED_KEPT and len(kept) == 2 * UNREFERENCED_KEPT
    assert 3 * (3 * UNREFERENCED_KEPT - 1) in kept and 0 not in kept  # the newest kept, the oldest forgotten
