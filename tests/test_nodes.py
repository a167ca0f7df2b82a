"""The node cores (twinsync.nodes) without Zenoh: clocks, hold/deliver order, the twin's ticks, the
evaluator's completion rules; time is always injected (no wall-clock timing)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from tests.reference_links import FixedDelayBernoulli, LockstepLink
from twinsync.limits import StreamWindow
from twinsync.link.impairment import Fate, Packet
from twinsync.nodes import (
    EvaluatorNode,
    Lateness,
    LockstepClock,
    ProxyNode,
    RealtimeClock,
    Rejected,
    Sent,
    TwinNode,
    fell_behind,
)
from twinsync.seeds import rng_for
from twinsync.sysid.model import IdentifiedModel
from twinsync.twins import ARCHITECTURES, TwinContext, make_twin
from twinsync.wire.messages import (
    CloudFrame,
    Control,
    Delivered,
    ErrorSample,
    LinkEvent,
    TruthSample,
    TwinSample,
    UplinkSample,
    to_obj,
)

Ts = 0.01
MS = 1_000_000  # ns


class Scripted:
    """An impairment with a fate per sample index (default: delivered after ``delay_s``)."""

    def __init__(self, delays: dict[int, float] | None = None, lost: set[int] = frozenset(), delay_s: float = 0.0):
        self.delays, self.lost, self.delay_s = delays or {}, set(lost), delay_s
        self.drawn: list[int] = []

    def fate(self, k: int) -> Fate:
        self.drawn.append(k)
        return Fate(k in self.lost, self.delays.get(k, self.delay_s))


class Recorder:
    """A twin that logs what it is fed and steps to the sum of the sample indices it has received."""

    name = "recorder"

    def __init__(self) -> None:
        self.log: list[tuple[str, int]] = []
        self.total = 0

    def receive(self, pkt: Packet) -> None:
        assert type(pkt) is Packet
        self.log.append(("receive", pkt.k))
        self.total += pkt.k

    def step(self, k: int) -> float:
        self.log.append(("step", k))
        return float(self.total)

    def seen_at_step(self) -> dict[int, list[int]]:
        """For each step k, the packets received since the previous step."""
        out, pending = {}, []
        for what, k in self.log:
            if what == "receive":
                pending.append(k)
            else:
                out[k], pending = pending, []
        return out


class FakeTime:
    def __init__(self, t: int = 1_700_000_000 * 10**9) -> None:
        self.t = t

    def __call__(self) -> int:
        return self.t


def pkt(k: int) -> Packet:
    return Packet(k, k * Ts, 1e-4 * k, 0.01 * k)  # within the default limits for k < 5000


# --- clocks -------------------------------------------------------------------------------------------------


def test_lockstep_clock_counts_delays_in_whole_periods_rounded_up():
    c = LockstepClock(Ts)
    assert [c.after(7, d) for d in (0.0, 0.01, 0.025, 0.04)] == [7, 8, 10, 11]
    assert c.tick_due(12) == 12 and not c.realtime
    assert c.arrival_ns(11, 7, 1000) == 1000 + 4 * 10 * MS  # the lockstep proxy's link-event arrival
    assert c.arrival_ns(11, 7, None) is None


def test_realtime_clock_ticks_at_half_a_period_and_scales_delays():
    now = FakeTime(5_000)
    c = RealtimeClock(t0_ns=1_000_000_000, period_s=Ts, now_ns=now)
    assert c.realtime and c.now() == 5_000
    now.t = 9_999
    assert c.now() == 9_999  # reads the injected source every time
    assert [c.tick_due(k) for k in (0, 1, 250)] == [1_000_000_000 + 5 * MS, 1_000_000_000 + 15 * MS,
                                                   1_000_000_000 + 2505 * MS]
    assert c.after(123, 0.04) == 123 + 40 * MS and c.arrival_ns(77, 3, 1) == 77
    # a replay at --speed 2: the start message carries the wall period Ts / 2
    c.apply_start({"t0_ns": 2_000_000_000, "n": 10, "Ts": Ts / 2}, Ts)
    assert c.tick_due(0) == 2_000_000_000 + 2_500_000 and c.tick_due(4) == 2_000_000_000 + 22_500_000
    assert c.after(0, 0.04) == 20 * MS
    assert RealtimeClock.from_start({"t0_ns": 3, "Ts": Ts}, Ts).tick_due(1) == 3 + 15 * MS


# --- proxy --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("delay_s", [0.0, 0.01, 0.025, 0.04, 0.1234])
def test_proxy_node_lockstep_equals_lockstep_link(delay_s):
    n = 3000
    link = LockstepLink(FixedDelayBernoulli(rng_for(3, "link"), delay_s=delay_s, loss=0.3), Ts)
    node = ProxyNode(FixedDelayBernoulli(rng_for(3, "link"), delay_s=delay_s, loss=0.3), LockstepClock(Ts))
    for k in range(n):
        fate, tick = link.send(pkt(k))
        sent = node.on_uplink(pkt(k), k)
        assert isinstance(sent, Sent)
        assert (sent.fate.lost, sent.due) == (fate.lost, tick)
        assert sent.fate.delay_s == (0.0 if fate.lost else fate.delay_s)  # a lost packet has no delay
        expected = [(p.k, p.t, p.u, p.y) for p in link.deliver(k)]
        assert [(h.k, h.t, h.u, h.y) for h in node.release(k)] == expected
    assert (node.sent, node.lost) == (link.sent, link.lost) and 800 < node.lost < 1000
    assert node.delivered == n - node.lost - len(node)


def test_hold_order_ties_by_k_and_a_shorter_delay_overtakes():
    # 0 waits 5 ticks; 1 and 2 are both due at tick 4 (tie: k order); 3 (no delay) overtakes them all
    delays = {0: 0.05, 1: 0.03, 2: 0.02, 3: 0.0}
    node = ProxyNode(Scripted(delays), LockstepClock(Ts))
    link = LockstepLink(Scripted(delays), Ts)
    got, want = {}, {}
    for k in range(6):
        assert node.on_uplink(pkt(k), k).due == link.send(pkt(k))[1]
        got[k] = [h.k for h in node.release(k)]
        want[k] = [p.k for p in link.deliver(k)]
    assert got == want == {0: [], 1: [], 2: [], 3: [3], 4: [1, 2, 4], 5: [0, 5]}

    # realtime: the same in ns, from each packet's arrival at the proxy
    now = FakeTime(0)
    node = ProxyNode(Scripted(delays), RealtimeClock(0, Ts, now_ns=now))
    for k in range(4):
        node.on_uplink(pkt(k), k * 10 * MS)
    assert node.next_due() == 30 * MS  # packet 3, no delay
    assert [h.k for h in node.release(40 * MS - 1)] == [3]
    assert node.next_due() == 40 * MS
    assert [(h.k, h.due, h.arrival_ns) for h in node.release(50 * MS)] == [(1, 40 * MS, 40 * MS),
                                                                          (2, 40 * MS, 40 * MS),
                                                                          (0, 50 * MS, 50 * MS)]
    assert node.next_due() is None and node.release(10**18) == []


def test_realtime_proxy_scales_the_delay_with_the_replay_speed():
    clock = RealtimeClock(0, Ts)
    node = ProxyNode(Scripted(delay_s=0.04), clock)
    clock.apply_start({"t0_ns": 0, "Ts": Ts / 4}, Ts)  # --speed 4
    sent = node.on_uplink(UplinkSample("p0", 0, 0.0, 0.1, 0.2, 111), 1_000)
    assert sent.due == 1_000 + 10 * MS
    assert sent.held.sent_ns == 111 and sent.held.arrival_ns == sent.due


def test_realtime_proxy_counts_the_delay_from_the_plants_send_time_never_before_the_arrival():
    # the delay starts at the plant's send time (origin): the 0.3 ms transport to the proxy is part of it;
    # never due before the arrival (a transport slower than the delay); a send time in the future (a skewed clock)
    # or over a second old (a recording's, a hostile one) is no transport time: the delay starts at the arrival
    delay = 40 * MS
    cases = {  # (sent, arrival) -> due
        (0, 300_000): delay,
        (0, 50 * MS): 50 * MS,
        (10 * MS, 9 * MS): 9 * MS + delay,
        (0, 1_000 * MS + 1): 1_000 * MS + 1 + delay,
        (-(2**62), 1_000): 1_000 + delay,
    }
    for (sent_ns, arrival), due in cases.items():
        node = ProxyNode(Scripted(delay_s=0.04), RealtimeClock(0, Ts))
        got = node.on_uplink(UplinkSample("p0", 0, 0.0, 0.1, 0.2, sent_ns), arrival, sent_ns)
        assert (got.due, got.held.arrival_ns, got.held.sent_ns) == (due, due, sent_ns), (sent_ns, arrival)
    # the fates are the link's, in send order, whatever the origin: only the hold's start moves
    link = dict(delay_s=0.04, loss=0.3)
    a = ProxyNode(FixedDelayBernoulli(rng=rng_for(3, "link"), **link), RealtimeClock(0, Ts))
    b = ProxyNode(FixedDelayBernoulli(rng=rng_for(3, "link"), **link), RealtimeClock(0, Ts))
    for k in range(200):
        up = UplinkSample("p0", k, k * Ts, 0.0, 0.0, k * 10 * MS)
        fa, fb = a.on_uplink(up, k * 10 * MS + 500_000), b.on_uplink(up, k * 10 * MS + 500_000, up.sent_ns)
        assert fa.fate == fb.fate
        assert fb.due is None or fb.due == fa.due - 500_000
    assert a.lost == b.lost > 0


def test_duplicate_uplink_does_not_crash_the_proxy_and_draws_no_fate():
    for clock in (LockstepClock(Ts), RealtimeClock(0, Ts)):
        imp = Scripted(delay_s=0.02)
        node = ProxyNode(imp, clock)
        now = (lambda k: k) if not clock.realtime else (lambda k: 0)  # realtime: equal due times and k
        frames = []
        for k in (0, 1, 1, 2, 0, 3):
            s = UplinkSample("p0", k, k * Ts, 0.0, 0.0, 1000 + k)
            r = node.on_uplink(s, now(k))
            if isinstance(r, Rejected):
                assert f"k={k}" in r.reason
            frames += [h.k for h in node.release(now(k))]
        frames += [h.k for h in node.release(10**18)]
        assert imp.drawn == [0, 1, 2, 3]  # the fate stream is the send order without duplicates
        assert node.duplicates == 2 and node.sent == 4
        assert sorted(frames) == [0, 1, 2, 3]


def test_stream_window_is_exact_and_bounded():
    w = StreamWindow(8)
    assert w.admit(0) is None and w.admit(0).code == "duplicate"
    assert w.admit(9).code == "future" and w.admit(-1).code == "negative-index"
    for k in range(1, 5000, 3):
        assert w.admit(k) is None, k
    assert w.admit(4999 - 9).code == "too-old" and w.admit(4996).code == "duplicate"
    assert w.admit(4998) is None and w.admit(10**15).code == "future" and w.newest == 4999
    assert len(w) <= 2 * 8 + 3  # only the indices within the window are kept


# --- twin ---------------------------------------------------------------------------------------------------


def test_twin_node_lockstep_frames_in_tick_order():
    rec = Recorder()
    node = TwinNode(rec, LockstepClock(Ts), window=3)
    node.start(8)
    (t0,) = node.on_frame(0, [])
    assert (t0.k, t0.newest, t0.late_ns) == (0, None, None)
    (t1,) = node.on_frame(1, [pkt(0)])
    assert (t1.k, t1.y, t1.newest) == (1, 0.0, 0)
    assert node.on_frame(4, [pkt(1), pkt(3)]) == []  # ahead of tick 2: held, no step
    assert isinstance(node.on_frame(4, [pkt(2)]), Rejected)  # a second frame for a held tick
    assert isinstance(node.on_frame(6, []), Rejected) and node.k == 2  # beyond the window: refused
    assert [t.k for t in node.on_frame(2, [pkt(1)])] == [2]
    ticks = node.on_frame(3, [pkt(2)])  # tick 3 lets the held tick 4 step too, in order
    assert [(t.k, t.newest) for t in ticks] == [(3, 2), (4, 3)]
    assert rec.seen_at_step() == {0: [], 1: [0], 2: [1], 3: [2], 4: [1, 3]}
    steps = len(rec.log)
    for tick in (3, 4, None, 8, 99):  # past, None, beyond the run: refused, no step
        r = node.on_frame(tick, [pkt(2)])
        assert isinstance(r, Rejected) and "frame tick" in r.reason
    assert len(rec.log) == steps and node.k == 5 and not node.done
    for k in (5, 6, 7):
        node.on_frame(k, [])
    assert node.done and node.newest == 3


def test_proxy_node_refuses_indices_outside_its_window_without_drawing_a_fate():
    imp = FixedDelayBernoulli(np.random.default_rng(1), delay_s=0.02, loss=0.5)
    ref = FixedDelayBernoulli(np.random.default_rng(1), delay_s=0.02, loss=0.5)
    node = ProxyNode(imp, LockstepClock(Ts), window=10)
    for k, hostile in [(0, None), (-1, "outside"), (1, None), (10**12, "outside"), (12, "outside"), (1, "dup"),
                       (11, None)]:
        r = node.on_uplink(pkt(k), k)
        if hostile:
            assert isinstance(r, Rejected), (k, r)
        else:
            want = ref.fate(k)  # the accepted packets draw exactly the stream of a clean run
            assert r.fate.lost == want.lost and r.fate.delay_s == (0.0 if want.lost else want.delay_s)


def test_twin_node_realtime_a_late_packet_counts_at_the_next_tick():
    """The shell takes what arrives until tick k is due, then steps. A packet arriving 1 ns after tick 2's
    due time counts at tick 3; one arriving exactly at the due time counts at its tick."""
    now = FakeTime()
    t0 = now.t + 200 * MS
    clock = RealtimeClock.from_start({"t0_ns": t0, "n": 5, "Ts": Ts}, Ts, now_ns=now)
    rec = Recorder()
    node = TwinNode(rec, clock)
    node.start(5)
    assert node.due() == t0 + 5 * MS
    arrivals = [(clock.tick_due(1), 0), (clock.tick_due(2) + 1, 1), (clock.tick_due(2) + 2, 2),
                (clock.tick_due(4) - 1, 3)]
    jitter = [0, 2 * MS, 0, 7 * MS, 1 * MS]  # how late each tick runs
    ticks = []
    while not node.done:
        due = node.due()
        while arrivals and arrivals[0][0] <= due:  # the shell's receive loop until due
            now.t, k = arrivals.pop(0)
            node.receive([pkt(k)])
        now.t = due + jitter[node.k]
        ticks.append(node.tick(clock.now()))
    assert rec.seen_at_step() == {0: [], 1: [0], 2: [], 3: [1, 2], 4: [3]}
    assert [t.newest for t in ticks] == [None, 0, 0, 2, 3]
    assert [t.late_ns for t in ticks] == jitter
    s = node.lateness.summary()
    assert s["ticks"] == 5 and s["late_ticks"] == 1 and s["tolerance_ms"] == 5.0  # only the 7 ms tick
    assert s["max_ms"] == 7.0 and s["median_ms"] == 1.0


# --- lateness -----------------------------------------------------------------------------------------------


def test_lateness_statistics_on_known_inputs():
    lat = Lateness(10 * MS)  # tolerance: half a period
    for ms in range(100):  # 0 .. 99 ms
        lat.record(ms * MS)
    s = lat.summary()
    assert (s["ticks"], s["late_ticks"], s["late_fraction"]) == (100, 94, 0.94)  # 6 .. 99 ms
    assert s["median_ms"] == 49.5 and s["p99_ms"] == pytest.approx(98.01) and s["max_ms"] == 99.0
    assert s["exact"] and s["tolerance_ms"] == 5.0
    msg = fell_behind(s)
    assert msg and "94 of 100 ticks" in msg and "\n" not in msg and "in-process" in msg

    empty = Lateness(10 * MS).summary()
    assert empty["ticks"] == 0 and empty["median_ms"] is None and fell_behind(empty) is None


def test_fell_behind_rule():
    ok = Lateness(10 * MS)
    for i in range(1000):
        ok.record((6 if i < 10 else 1) * MS)  # exactly 1 % late, none beyond a period
    assert fell_behind(ok.summary()) is None
    ok.record(6 * MS)  # now more than 1 %
    assert fell_behind(ok.summary()) is not None
    spike = Lateness(10 * MS)
    for _ in range(1000):
        spike.record(0)
    spike.record(10 * MS + 1)  # one tick more than a period late
    assert spike.summary()["late_ticks"] == 1 and fell_behind(spike.summary()) is not None


def test_lateness_memory_is_bounded_beyond_capacity():
    lat = Lateness(10 * MS, tolerance_ns=3, capacity=64)
    for v in range(10_000):
        lat.record(v)
    s = lat.summary()
    assert len(lat._values) == 64 and not s["exact"]
    assert (s["ticks"], s["late_ticks"], s["max_ms"]) == (10_000, 10_000 - 4, 9_999 / 1e6)  # still exact
    assert 2_500 / 1e6 < s["median_ms"] < 7_500 / 1e6  # a uniform sample of 0 .. 9999


# --- evaluator ----------------------------------------------------------------------------------------------


def truth(k: int) -> TruthSample:
    return TruthSample("p0", k, k * Ts, 0.1 + 0.001 * k, 0.0, 0.0, 0.1 + 0.002 * k, 0.2, False)


def pipeline(clock_name: str, n: int, imp) -> tuple[list, EvaluatorNode]:
    """Plant -> proxy node -> twin node -> wire messages, in the order the services publish them, into an
    evaluator node; fake time throughout."""
    msgs = [Control("p0", "start", {"n": n, "Ts": Ts, "t0_ns": 0})]
    rec = Recorder()
    if clock_name == "lockstep":
        proxy, twin = ProxyNode(imp, LockstepClock(Ts)), TwinNode(rec, LockstepClock(Ts))
    else:
        proxy, twin = ProxyNode(imp, RealtimeClock(0, Ts)), TwinNode(rec, RealtimeClock(0, Ts))
    twin.start(n)

    def publish_twin(t):
        msgs.append(TwinSample("p0", rec.name, t.k, t.k * Ts, t.y, t.newest, 0))

    for k in range(n):
        sent_ns = k * 10 * MS
        up = UplinkSample("p0", k, k * Ts, 0.0, 0.01 * k, sent_ns)
        msgs += [up, truth(k)]
        r = proxy.on_uplink(up, k if clock_name == "lockstep" else sent_ns)
        msgs.append(LinkEvent("p0", k, k * Ts, r.fate.lost, r.fate.delay_s, sent_ns,
                              None if r.held is None else r.held.arrival_ns))
        if clock_name == "lockstep":
            frame = CloudFrame("p0", k, tuple(Delivered(h.k, h.t, h.u, h.y, h.sent_ns, 0) for h in proxy.release(k)))
            msgs.append(frame)
            for t in twin.on_frame(frame.tick, frame.packets):
                publish_twin(t)
        else:
            for h in proxy.release(twin.due()):
                frame = CloudFrame("p0", None, (Delivered(h.k, h.t, h.u, h.y, h.sent_ns, h.due),))
                msgs.append(frame)
                twin.receive(frame.packets)
            publish_twin(twin.tick(twin.due() + 1000))
    if clock_name == "realtime":  # the proxy goes on releasing after the twin's last tick
        msgs += [CloudFrame("p0", None, (Delivered(h.k, h.t, h.u, h.y, h.sent_ns, h.due),))
                 for h in proxy.release(10**18)]
    assert twin.done
    msgs.append(Control("p0", "end", {"n": n}))
    return msgs, EvaluatorNode(Ts, now=0.0)


@pytest.mark.parametrize("clock_name", ["lockstep", "realtime"])
@pytest.mark.parametrize("delay_s", [0.0, 0.02])
def test_evaluator_completes_when_the_last_packet_is_lost(clock_name, delay_s):
    n = 8
    msgs, ev = pipeline(clock_name, n, Scripted(lost={3, n - 1}, delay_s=delay_s))
    for i, m in enumerate(msgs):
        assert not ev.complete(clock_name)  # nothing is complete before the plant's end
        ev.record(m, now=float(i))
    assert ev.complete(clock_name)
    assert (ev.links, ev.lost, ev.uplinks, ev.logged["truth"], ev.logged["twin"]) == (n, 2, n, n, n)
    assert ev.score.samples == n and ev.counts()["lost"] == {"truth": 0, "uplink": 0}  # scored as they came
    assert ev.counts_line().startswith(f"counts: published {n} | logged truth {n} twin {n} uplink {n} link {n} |")
    if clock_name == "lockstep":
        assert ev.frames == n  # one per tick, also for the tick of the lost last sample
    else:
        assert ev.delivered == ev.links - ev.lost == n - 2
    if clock_name == "lockstep" and delay_s:  # packets due after the last tick never reach the cloud in lockstep,
        assert ev.delivered < ev.links - ev.lost and not ev.complete("realtime")  # so that rule is per clock


def test_evaluator_is_incomplete_without_a_frame_and_stalls_after_the_end():
    msgs, ev = pipeline("lockstep", 5, Scripted())
    frames = [m for m in msgs if isinstance(m, CloudFrame)]
    for m in msgs:
        if m is not frames[-1]:
            ev.record(m, now=1.0)
    assert not ev.complete("lockstep") and ev.frames == 4
    assert not ev.stalled(3.0, timeout_s=5.0) and ev.stalled(6.5, timeout_s=5.0)
    ev.record(frames[-1], now=7.0)
    assert ev.complete("lockstep")

    died = EvaluatorNode(Ts, now=0.0)  # no end: stalled after six times the timeout without truth
    died.record(Control("p0", "start", {"n": 5}), now=0.0)
    died.record(truth(0), now=1.0)
    assert not died.stalled(30.9, 5.0) and died.stalled(31.1, 5.0)


def test_evaluator_scores_aligned_samples_and_live_figures():
    ev = EvaluatorNode(Ts, now=0.0)
    assert ev.record(Control("p0", "start", {"n": 4}), 0.0) == []
    assert ev.record(TwinSample("p0", "kalman", 0, 0.0, 0.09, None, 0), 0.1) == []  # no truth yet
    (row,) = ev.record(truth(0), 0.2)
    assert row == ErrorSample(row.plant, 0, 0.0, 0.1 - 0.09, 0.1 - 0.09, 0.02 * 0.1)
    assert [k for k in to_obj(row) if k not in ("type", "v")] == ["plant", "k", "t", "e_true", "e_measured", "band"]
    ev.record(truth(1), 0.3)
    (row,) = ev.record(TwinSample("p0", "kalman", 1, Ts, 0.2, 0, 0), 0.4)
    assert row.k == 1 and row.e_true == truth(1).r - 0.2 and row.e_measured == truth(1).y - 0.2
    ev.record(LinkEvent("p0", 0, 0.0, True, 0.04, 0, None), 0.5)
    ev.record(LinkEvent("p0", 1, Ts, False, 0.04, 0, 1), 0.5)
    live = ev.live()
    assert live.scored == 2 and live.n == 4 and live.loss_seen == 0.5
    assert live.mean_abs_error == pytest.approx((0.01 + abs(truth(1).r - 0.2)) / 2)
    assert live.twin_lag_ms == pytest.approx(10.0)
    assert ev.live_line().startswith("progress samples 2/4 | mean|e| ") and "loss seen 50.0%" in ev.live_line()
    assert ev.score.samples == 2 and ev.score.twin.true.sum_abs == 0.1 - 0.09 + abs(truth(1).r - 0.2)
    for k in range(2, 250):  # the lag figure is the mean over the last 100 twin samples only
        ev.record(TwinSample("p0", "kalman", k, k * Ts, 0.0, k - 4, 0), 1.0)
    assert ev.live().twin_lag_ms == pytest.approx(40.0) and len(ev.lag) == 100
    assert ev.arch == "kalman"


# --- the in-process experiment, on the cores ------------------------------------------------------------


@pytest.mark.parametrize("arch", sorted(ARCHITECTURES))
def test_cores_reproduce_the_in_process_loop_bit_for_bit(arch):
    """ProxyNode + TwinNode on a LockstepClock give exactly the y' of the in-process loop (run_twin's body:
    LockstepLink.send, deliver, twin.receive, twin.step), for a real twin of every architecture."""
    model = IdentifiedModel(Ts=Ts, a=(-2.0, 1.0), b=(0.35 * Ts**2 / 2, 0.35 * Ts**2 / 2), c=(-0.9, 0.1),
                            noise_var=1e-3)
    n = 3000
    rng = np.random.default_rng(7)
    t = np.arange(n) * Ts
    u = 0.05 * np.sin(2 * np.pi * 0.3 * t) + 0.01 * rng.standard_normal(n)
    y = 0.25 + 0.1 * np.sin(2 * np.pi * 0.1 * t) + 0.03 * rng.standard_normal(n)

    ref_twin, link = make_twin(arch, TwinContext(model=model)), LockstepLink(
        FixedDelayBernoulli(rng_for(2, "link"), delay_s=0.025, loss=0.1), Ts)
    ref_y, ref_lost = np.empty(n), np.zeros(n, bool)
    for k in range(n):  # the in-process experiment's loop (twinsync.studies.experiment.run_twin)
        fate, _ = link.send(Packet(k, float(t[k]), float(u[k]), float(y[k])))
        ref_lost[k] = fate.lost
        for p in link.deliver(k):
            ref_twin.receive(p)
        ref_y[k] = ref_twin.step(k)

    proxy = ProxyNode(FixedDelayBernoulli(rng_for(2, "link"), delay_s=0.025, loss=0.1), LockstepClock(Ts))
    twin = TwinNode(make_twin(arch, TwinContext(model=model)), LockstepClock(Ts))
    twin.start(n)
    got_y, got_lost = np.empty(n), np.zeros(n, bool)
    for k in range(n):
        sent = proxy.on_uplink(Packet(k, float(t[k]), float(u[k]), float(y[k])), k)
        got_lost[k] = sent.fate.lost
        (tick,) = twin.on_frame(k, proxy.release(k))
        got_y[k] = tick.y
    assert twin.done and ref_lost.any()
    assert np.array_equal(got_lost, ref_lost)
    assert np.array_equal(got_y, ref_y)


def test_evaluator_refuses_well_formed_hostile_messages_before_they_count():
    ev = EvaluatorNode(Ts, now=0.0)
    assert ev.check(Control("p0", "start", {"n": "abc"})) is not None  # a mistyped start
    assert ev.check(Control("p0", "start", {"n": 4, "Ts": -1.0})) is not None
    start = Control("p0", "start", {"n": 4, "t0_ns": 0, "Ts": Ts})
    assert ev.check(start) is None
    ev.record(start, 0.0)
    assert ev.check(start) == "a second start message"
    hostile = [truth(-1), truth(4), truth(10**12), TwinSample("p0", "kalman", -1, 0.0, 0.1, None, 0),
               TwinSample("p0", "kalman", 1, 0.01, 1e300, None, 0),
               TruthSample("p0", 2, 0.02, 1e300, 0.0, 0.0, 0.1, 0.1, False)]
    for msg in hostile:
        assert ev.check(msg) is not None, msg
    ok = truth(0)
    assert ev.check(ok) is None
    ev.record(ok, 0.1)
    assert ev.check(truth(0)) == "duplicate TruthSample index k=0"
    assert ev.logged["truth"] == 1 and ev.scored == 0  # nothing hostile was counted
    assert ev.duplicates["truth"] == 1


_ODD = st.sampled_from([0.0, -0.0, 1e-300, 0.5, 0.5 + 2e-9, 2.0, 25.0, 25.0 + 1e-12, 50.0, 1e9, 1e300, math.inf,
                        -math.inf, math.nan])


@given(st.tuples(*[st.one_of(_ODD, st.floats(-100, 100)) for _ in range(6)]), st.integers(0, 50))
def test_evaluator_truth_verdict_is_that_of_the_limits(values, k):
    """The evaluator's fast path for a truth sample's values refuses exactly what Limits.values and .velocity
    refuse, with the same reason (hostile and borderline values: NaN, inf, just past each bound, t off k Ts)."""
    r, rdot, u, y, setpoint, dt = values
    node = EvaluatorNode(0.01, now=0.0, clock="lockstep")
    t = k * 0.01 + (dt * 1e-6 if math.isfinite(dt) else dt)
    msg = TruthSample("p0", k, t, r, rdot, u, y, setpoint, False)
    lim = node.limits
    expected = lim.values(k, t, u, y, r=r, setpoint=setpoint) or lim.velocity(k, rdot)
    got = node.check(msg, 0.0)
    assert (got is None) == (expected is None)
    if expected is not None:
        assert (got.code, str(got)) == (expected.code, str(expected))
