"""The services' signal handling: a SIGTERM never cuts a critical section (an MCAP chunk being closed)."""

import json
import os
import signal
import time

import pytest

from twinsync.services.runtime.shell import Interrupts, Shutdown


@pytest.fixture()
def interrupts():
    old = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    it = Interrupts()
    it.install()
    yield it
    signal.signal(signal.SIGTERM, old[0])
    signal.signal(signal.SIGINT, old[1])


def test_a_signal_outside_a_critical_section_raises_at_once(interrupts):
    with pytest.raises(Shutdown, match="SIGTERM"):
        os.kill(os.getpid(), signal.SIGTERM)
        for _ in range(1000):  # the handler runs at the next bytecode boundary
            pass


def test_a_signal_inside_a_critical_section_waits_for_its_end(interrupts):
    done = []
    with pytest.raises(Shutdown, match="SIGINT"):
        with interrupts.critical():
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(1000):
                pass
            with interrupts.critical():  # nested sections too
                done.append("inner")
            done.append("outer")  # still runs: the signal is pending
    assert done == ["inner", "outer"]


def test_after_the_first_signal_further_ones_are_ignored(interrupts):
    with pytest.raises(Shutdown):
        with interrupts.critical():
            os.kill(os.getpid(), signal.SIGTERM)
            for _ in range(1000):
                pass
            os.kill(os.getpid(), signal.SIGTERM)  # ignored now: does not kill the test process
            for _ in range(1000):
                pass
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_IGN


def test_a_sigterm_while_a_failed_session_open_is_said_ends_the_service_quietly(monkeypatch, capsys):
    # `up` stops the others when one cannot reach its peers: the SIGTERM came while the evaluator was saying its own
    # failure (here: as the error's text is read), and the Shutdown left a traceback
    import zenoh

    from twinsync.services.runtime import shell
    from twinsync.services.single import evaluator

    class Failed(zenoh.ZError):
        sent = False

        def __str__(self) -> str:
            if not Failed.sent:  # (once: a traceback's report reads it again)
                Failed.sent = True
                os.kill(os.getpid(), signal.SIGTERM)
                for _ in range(1000):  # the handler runs at the next bytecode boundary
                    pass
            return "Unable to connect to any of [tcp/127.0.0.1:9]!"

    def no_session(*_a, **_k):
        raise Failed()

    old = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    monkeypatch.setattr(shell, "Shell", no_session)
    try:
        assert shell.run_service("evaluator", evaluator.parser(), None, ["--insecure"]) == 143
    finally:
        signal.signal(signal.SIGTERM, old[0])
        signal.signal(signal.SIGINT, old[1])
    assert "Traceback" not in capsys.readouterr().err


def test_the_waits_for_a_due_time_end_at_it_not_before_and_take_what_arrives():
    import queue
    import time

    from twinsync.services.runtime.shell import SPIN_LEAD_NS, arrivals_until, get_until

    q: queue.Queue = queue.Queue()
    for lead in (3 * SPIN_LEAD_NS, SPIN_LEAD_NS // 2, -1):  # a blocking wait then the poll; the poll alone; past
        due = time.time_ns() + lead
        assert get_until(q, due) is None and time.time_ns() >= due
    assert get_until(q, None, 0.001) is None
    # what is queued, and what arrives before the due time, is taken; the wait ends at the due time
    q.put("queued")
    due = time.time_ns() + 500 * SPIN_LEAD_NS
    items = arrivals_until(q, due)
    assert next(items) == "queued"
    q.put("arrived")
    assert list(items) == ["arrived"] and time.time_ns() >= due
    q.put("next")
    assert get_until(q, time.time_ns() + 10**9) == "next"


def test_a_tick_takes_what_was_queued_at_its_due_time_and_not_before_it():
    import threading
    import time

    from twinsync.services.runtime.shell import queued_at
    from twinsync.transport.inbox import Inbox

    q = Inbox(16)
    q.put("queued")
    due = time.time_ns() + 50_000_000
    later = threading.Timer(0.02, q.put, ("arrived while it slept",))  # before the due time, from another thread
    later.start()
    items = queued_at(q, due)
    assert next(items) == "queued" and time.time_ns() >= due  # nothing is taken before the due time
    assert list(items) == ["arrived while it slept"]
    later.join()
    q.put("after")
    assert list(queued_at(q, time.time_ns() - 1)) == ["after"]  # a due time past: what is queued, at once
    assert list(queued_at(q, time.time_ns() - 1)) == []


def test_the_stage_trace_is_off_unless_asked_for_and_round_trips(tmp_path):
    from twinsync.diagnostics.stage_trace import TRACE_ENV, read_traces, stage_trace

    assert stage_trace("proxy", ("k", "cb"), env={}) is None
    trace = stage_trace("proxy", ("k", "cb"), env={TRACE_ENV: str(tmp_path / "t")})
    trace.add(0, 10)
    trace.add(1, None)
    trace.close()
    assert read_traces(tmp_path / "t") == {"proxy": [{"k": 0, "cb": 10}, {"k": 1, "cb": None}]}


def test_the_startup_timeline_is_off_unless_asked_for_keeps_first_stamps_and_round_trips(tmp_path):
    from twinsync.diagnostics.startup_trace import (
        STARTUP_TRACE_ENV,
        NoTimeline,
        Timeline,
        read_timelines,
        startup_timeline,
    )

    off = startup_timeline("plant", env={})
    assert type(off) is NoTimeline
    off.mark("session")
    off.close()
    assert not list(tmp_path.iterdir())
    tl = startup_timeline("plant", env={STARTUP_TRACE_ENV: str(tmp_path / "t")})
    assert isinstance(tl, Timeline)
    tl.mark("python", 5)
    tl.mark("session")
    first = tl.stamps["session"]
    tl.mark("session")  # a moment met again keeps its first stamp
    tl.mark("python", 7)
    tl.close()
    assert read_timelines(tmp_path / "t") == {"plant": {"python": 5, "session": first}}
    cpu = read_timelines(tmp_path / "t", "cpu")["plant"]
    assert set(cpu) == {"session"} and cpu["session"] > 0  # no CPU time for a stamp given from elsewhere


def test_a_subscription_can_wake_a_loop_blocked_on_another_queue():
    import argparse

    from twinsync.config import RunConfig
    from twinsync.services.runtime.shell import Shell
    from twinsync.transport.zenoh_session import endpoint, free_port
    from twinsync.wire.messages import Control

    args = argparse.Namespace(listen=[endpoint(free_port())], connect=[], zenoh_config=None, ready_timeout=1.0,
                              peer_grace=5.0, insecure=True)
    sh = Shell("proxy", args, RunConfig(namespace="wake"), open_at_once=True)
    try:
        data = sh.subscribe(sh.keys.uplink)
        ctl = sh.subscribe(sh.keys.control_all, wake=data)
        sh.publish(sh.keys.control("done"), Control(sh.keys.plant, "done", {}))
        assert data.get(timeout=10.0) is None  # the wake-up (queue.Empty, were there none)
        key, payload, _ = ctl.get(timeout=10.0)
        assert key == sh.keys.control("done") and sh.decode(key, payload, Control).kind == "done"
    finally:
        sh.close()


def test_a_reporting_service_holds_its_rejections_until_the_evaluator_is_alive():
    """A refusal reported before the evaluator is up would reach no one (and the next report of its kind comes a
    second later at the soonest): the twin holds its reports until it has seen the evaluator, then sends them."""
    import argparse

    import zenoh

    from twinsync.config import RunConfig
    from twinsync.services.runtime.shell import Shell
    from twinsync.transport.zenoh_session import announce, endpoint, free_port
    from twinsync.wire.messages import Rejection, decode

    ep = endpoint(free_port())
    args = argparse.Namespace(listen=[ep], connect=[], zenoh_config=None, ready_timeout=10.0, peer_grace=5.0,
                              insecure=True)
    sh = Shell("twin", args, RunConfig(namespace="held"), open_at_once=True)
    conf = zenoh.Config()
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([ep]))
    try:
        with zenoh.open(conf) as evaluator:
            got = evaluator.declare_subscriber(sh.keys.rejected("twin"))
            probe = Rejection(sh.keys.plant, "twin", "probe", "probe", "", None, 1)
            deadline = time.monotonic() + 10
            while got.try_recv() is None:  # until the twin's session knows the subscription: a put now arrives
                assert time.monotonic() < deadline, "the subscription never reached the twin"
                sh.publish(sh.keys.rejected("twin"), probe)
                time.sleep(0.05)
            while got.try_recv() is not None:  # (probes still on their way)
                time.sleep(0.1)
            sh.count_bad(sh.keys.cloud, "malformed: not json")
            time.sleep(0.3)
            assert got.try_recv() is None  # held: the evaluator is not alive yet
            token = announce(evaluator, sh.keys, "evaluator")
            sh.wait_for({"evaluator"})
            sample = got.recv()  # released once it is seen
            msg = decode(sample.payload.to_bytes(), Rejection)
            assert (msg.service, msg.key, msg.count) == ("twin", sh.keys.cloud, 1)
            sh.count_bad(sh.keys.cloud, "malformed: not json")
            assert decode(got.recv().payload.to_bytes(), Rejection).count == 2  # and the next ones at once
            token.undeclare()
            got.undeclare()
    finally:
        sh.close()
