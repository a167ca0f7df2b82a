"""Crash and restart (issue 11 item 4): the pure cores (outage windows, gaps, segment names, a twin rejoining)
and real processes killed with SIGKILL mid-run under the launcher's restart policy. Real-time runs can be slowed
by a busy host: the system tests assert on counts, segments, exit codes and flags, never on timing."""

from __future__ import annotations

import json
import os
import signal
import sys
import time

import numpy as np
import pytest

from tests.system import SERVICES, argv_for, in_fresh_namespace, twinsync, wait_scored
from twinsync.config import RunConfig
from twinsync.logs.mcap_log import read_log
from twinsync.logs.segment_paths import next_segment, segment_path, segments_of
from twinsync.nodes import LockstepClock, RealtimeClock, TwinNode
from twinsync.nodes.outage import KWindows, OutageTracker
from twinsync.scoring.recovery import gaps
from twinsync.services.runtime.launcher import RESTART_PEER_GRACE_S, Launcher, mesh_flags


# ------------------------------------------------------------------------------------------- pure cores
def test_kwindows_keeps_runs_of_indices_and_splits_them():
    w = KWindows()
    for k in [5, 3, 4, 9, 10, 6]:
        assert w.add(k)
    assert not w.add(4)
    assert w.windows() == [(3, 6), (9, 10)] and len(w) == 6
    assert w.discard(4) and not w.discard(4) and 4 not in w and 5 in w
    assert w.windows() == [(3, 3), (5, 6), (9, 10)]
    assert w.summary(0.01)[1] == {"first_k": 5, "last_k": 6, "samples": 2, "from_s": 0.05, "to_s": 0.06,
                                  "seconds": 0.02}


def test_outage_tracker_counts_uplink_samples_no_proxy_drew_a_fate_for():
    tr = OutageTracker(horizon=10)
    for k in range(100):
        tr.uplink(k)
        if not 40 <= k < 60:  # the proxy was down for samples 40..59
            tr.link(k)
    tr.link(99)
    assert tr.unfated.windows() == [(40, 59)] and tr.lost == 20
    tr.link(45)  # a late link event takes its sample back
    assert tr.unfated.windows() == [(40, 44), (46, 59)]
    tr.uplink(100)  # the end: what waits is unfated
    tr.settle(final=True)
    assert tr.lost == 20 and tr.unfated.windows()[-1] == (100, 100)


def test_gaps_and_segment_names(tmp_path):
    assert gaps(np.array([0, 1, 2, 7, 8, 12])) == [(3, 6), (9, 11)] and gaps(np.array([4])) == []
    base = tmp_path / "x.mcap"
    assert next_segment(base) == base
    base.write_bytes(b"")
    assert next_segment(base) == tmp_path / "x.seg1.mcap"
    segment_path(base, 1).write_bytes(b"")
    assert next_segment(base) == tmp_path / "x.seg2.mcap"
    assert segments_of(base) == [base, tmp_path / "x.seg1.mcap"]
    assert segments_of(tmp_path / "x.seg1.mcap") == [tmp_path / "x.seg1.mcap"]  # a segment alone


def test_realtime_clock_says_where_a_late_node_joins():
    c = RealtimeClock(t0_ns=1_000_000_000, period_s=0.01)
    assert c.tick_at(0) == 0 and c.sample_at(0) == -1
    assert c.tick_at(1_000_000_000 + 250_000_000) == 25  # tick 24 was due at 245 ms, tick 25 at 255 ms
    assert c.sample_at(1_000_000_000 + 250_000_000) == 25


def test_a_resumed_twin_starts_at_its_tick_and_flags_stale_output(model_seed0):
    from twinsync.monitor.health import SyncMonitor
    from twinsync.twins import TwinContext, make_twin
    from twinsync.wire.messages import Delivered

    cfg = RunConfig(clock="lockstep")
    ctx = TwinContext.of_run(cfg, model_seed0)
    node = TwinNode(make_twin("kalman", ctx), LockstepClock(0.01), 64, SyncMonitor.of_context(ctx), stale_after=5)
    node.start(1000)
    node.resume(500)
    assert node.k == node.first_k == 500
    ticks = node.on_frame(500, [Delivered(500, 5.0, 0.0, 0.4, 0, 0)])
    assert [t.k for t in ticks] == [500] and node.newest == 500  # packet taken: not "future"
    stale = [node.on_frame(k, []) for k in range(501, 510)]
    assert [t[0].stale for t in stale] == [False] * 5 + [True] * 4  # no packet for more than 5 ticks
    assert node.on_frame(510, [Delivered(510, 5.1, 0.0, 0.4, 0, 0)])[0].stale is False
    from twinsync.twins import ARCHITECTURES

    for arch in sorted(ARCHITECTURES):  # every architecture can join late: its packets are taken from there
        node = TwinNode(make_twin(arch, ctx), LockstepClock(0.01), 64, SyncMonitor.of_context(ctx))
        node.start(1000)
        node.resume(300)
        out = [node.on_frame(k, [Delivered(k, k * 0.01, 0.0, 0.4, 0, 0)])[0] for k in range(300, 320)]
        assert node.received == 20 and all(np.isfinite(t.y) for t in out), arch


def test_recovery_measures_each_resync_up_to_the_next_incident():
    from twinsync.scoring.recovery import recovery

    Ts = 0.01
    k = np.array([*range(0, 100), *range(150, 1000)])  # the twin was down for samples 100..149
    t = k * Ts
    r = np.full(len(k), 0.5)
    y_twin = r.copy()
    y_twin[(k >= 150) & (k < 160)] += 0.2  # back at 150, off for 0.1 s
    y_twin[(k >= 850) & (k < 860)] += 0.2  # after an outage at 600..649, off again late in the run
    out = recovery(k, t, r, y_twin, Ts, [{"first_k": 600, "last_k": 649}])
    g = out["twin_gaps"][0]
    assert (g["first_k"], g["last_k"]) == (100, 149) and g["seconds"] == pytest.approx(0.5)
    # measured up to the outage, so the late disturbance does not hide it: in sync once the 1 s RMS is
    assert g["resync_s"] == pytest.approx(1.1, abs=0.02)
    assert out["outages"][0]["resync_s"] is None  # out of band within the run's last second: not for good


@pytest.mark.parametrize("seed", range(4))
def test_the_evaluators_streamed_recovery_equals_the_batch_one(seed):
    """The evaluator's RecoveryStream (bounded: samples reach its trackers a delay after they are scored, when
    the outage windows before them are known) gives recovery()'s figures exactly: gaps in the twin's output,
    outages reported by an outage tracker as the uplink runs on, disturbances between them."""
    from twinsync.scoring.recovery import RecoveryStream, recovery

    rng = np.random.default_rng(seed)
    Ts, n, horizon = 0.01, 3000, 200
    missing = np.zeros(n, bool)
    for a in rng.integers(100, n - 100, 3):  # the twin's gaps
        missing[a:a + rng.integers(1, 80)] = True
    unfated = np.zeros(n, bool)
    for a in rng.integers(100, n - 300, 2):  # proxy outages (no fate drawn)
        unfated[a:a + rng.integers(5, 150)] = True
    r = 0.5 + 0.1 * np.sin(np.arange(n) * Ts)
    y_twin = r + rng.normal(0, 0.002, n)
    for a in rng.integers(0, n - 50, 6):  # disturbances
        y_twin[a:a + 40] += rng.uniform(0.02, 0.2)
    tracker = OutageTracker(horizon)
    stream = RecoveryStream(Ts, 2 * horizon, tracker.unfated)
    for k in range(n):
        tracker.uplink(k)
        if not unfated[k]:
            tracker.link(k)
        if not missing[k]:
            stream.sample(k, k * Ts, float(r[k]), float(y_twin[k]))
    tracker.settle(final=True)
    ks = np.flatnonzero(~missing)
    want = recovery(ks, ks * Ts, r[ks], y_twin[ks], Ts, tracker.unfated.summary(Ts))
    assert stream.result(tracker.unfated.summary(Ts)) == want
    assert want["twin_gaps"] and want["outages"]  # both kinds of incident were there
    assert any(g["resync_s"] is not None for g in want["twin_gaps"] + want["outages"])


def test_an_authenticated_stream_that_resumes_beyond_the_window_is_followed_with_bounded_memory():
    """A restarted proxy's link events resume ~0.8 s on (beyond W = 64 samples, before RESUME_SILENCE_S), where the
    uplink is: an authenticated evaluator takes them (its window follows the sender's stream), then refuses a
    duplicate and one before the moved window as ever, holding at most 2 W + 2 indices, and an index beyond what
    the plant has sent (W past the uplink) as ``future``; without authentication the resumed ones are ``future``."""
    from twinsync.nodes import EvaluatorNode
    from twinsync.nodes.evaluator_node import RESUME_SILENCE_S
    from twinsync.wire.messages import LinkEvent, UplinkSample

    def link(k):
        return LinkEvent("p0", k, k * 0.01, False, 0.02, 10**9 + k, 10**9 + k + 2 * 10**7)

    for authenticated in (True, False):
        ev = EvaluatorNode(0.01, now=0.0, authenticated=authenticated)
        W = ev.limits.window
        first = 99 + W + 80
        now = 0.99 + 0.8 * RESUME_SILENCE_S  # the restart's silence: under RESUME_SILENCE_S
        for k in range(first + 3 * W):  # the plant's uplink, on and on (up to now)
            ev.record(UplinkSample("p0", k, k * 0.01, 0.0, 0.1, 10**9 + k), now=min(now, k * 0.01))
        for k in range(100):
            assert ev.check(link(k), now=k * 0.01) is None
            ev.record(link(k), now=k * 0.01)
        why = ev.check(link(first), now=now)
        if not authenticated:
            assert why.code == "future"
            continue
        assert why is None
        for k in range(first, first + 3 * W):
            assert ev.check(link(k), now=now) is None, k
            ev.record(link(k), now=now)
        assert ev.check(link(first + 3 * W - 1), now=now).code == "duplicate"
        assert ev.check(link(first), now=now).code == "too-old"
        assert ev.check(link(first + 4 * W), now=now).code == "future"  # beyond what the plant has sent (+ W)
        assert len(ev._windows[LinkEvent]) <= 2 * W + 2 and ev.logged["link"] == 100 + 3 * W


def test_a_twin_behind_its_clock_holds_a_frame_it_has_not_reached_and_its_gate_refusals_are_handed_on(
        model_seed0):
    from twinsync.monitor.health import SyncMonitor
    from twinsync.nodes.twin_node import GATE_REFUSALS
    from twinsync.twins import TwinContext, make_twin
    from twinsync.wire.messages import Delivered

    cfg = RunConfig(clock="realtime")
    ctx = TwinContext.of_run(cfg, model_seed0)
    t0, P = 10**18, 10**7  # ns: the run's t0 and period
    node = TwinNode(make_twin("kalman", ctx), RealtimeClock(t0_ns=t0, period_s=0.01), 64, SyncMonitor.of_context(ctx))
    node.start(1000)
    for k in range(10):
        node.receive([Delivered(k, k * 0.01, 0.0, 0.4, t0 + k * P, 0)])
        node.tick()
    now = t0 + 310 * P  # resumed 3 s on: the plant has sent samples up to 310
    assert not node.early([Delivered(40, 0.4, 0.0, 0.4, now, 0)], now)  # within the window: taken now
    assert node.early([Delivered(300, 3.0, 0.0, 0.4, now, 0)], now)  # ahead of the twin, sent by the plant
    assert not node.early([Delivered(400, 4.0, 0.0, 0.4, now, 0)], now)  # beyond what the plant sent: refused
    assert node.gate_refusals() == []
    node.receive([Delivered(9, 0.09, 0.0, 0.4, now, 0)] * 2 + [Delivered(9, 0.09, 0.0, 0.5, now, 0)])
    node.tick()
    assert node.gate_refusals() == [("duplicate", 2), ("conflict", 1)] and node.gate_refusals() == []
    assert {"duplicate", "conflict", "future"} <= set(GATE_REFUSALS) and "too-old" not in GATE_REFUSALS


def test_launcher_restarts_up_to_the_cap_never_a_bad_input_and_never_the_plant(tmp_path):
    py = sys.executable
    flaky = tmp_path / "count.txt"
    launcher = Launcher(colour=False, restart="on-failure", max_restarts=2, backoff_s=0.0, out=open(os.devnull, "w"))
    launcher.start("plant", [py, "-c", "import time; time.sleep(60)"])
    launcher.start("twin", [py, "-c", f"open({str(flaky)!r}, 'a').write('x'); raise SystemExit(1)"])
    launcher.start("proxy", [py, "-c", "raise SystemExit(2)"])
    launcher.start("evaluator", [py, "-c", "raise SystemExit(3)"])
    deadline = time.monotonic() + 60
    while len(launcher.left_down) < 2 or launcher.children["evaluator"].proc.poll() is None:
        assert not launcher.poll() and time.monotonic() < deadline, launcher.events  # the plant runs on
        time.sleep(0.02)
    assert launcher.children["plant"].proc.poll() is None  # never stopped for a cloud service
    launcher.stop()
    codes = {n: c.proc.poll() for n, c in launcher.children.items()}
    assert codes == {"plant": -signal.SIGTERM, "twin": 1, "proxy": 2, "evaluator": 3}, codes
    assert flaky.read_text() == "xxx" and launcher.children["twin"].restarts == 2  # ran 3 times: 2 restarts
    assert launcher.left_down == {"twin": 1, "proxy": 2}  # the evaluator ended by itself (incomplete)
    assert sum("leaving it down" in e for e in launcher.events) == 2, launcher.events
    dead = Launcher(colour=False, restart="on-failure", out=open(os.devnull, "w"))
    dead.start("plant", [py, "-c", "raise SystemExit(1)"])
    dead.start("twin", [py, "-c", "import time; time.sleep(60)"])
    assert dead.wait(60)["twin"] is not None and "the plant exited with exit 1; the run ends" in dead.events[0]


# ------------------------------------------------------------------------------------------- real processes
def _start(tmp_path, model_file, cfg, restart, extra=None):
    mesh = mesh_flags(SERVICES)
    launcher = Launcher(colour=False, restart=restart, backoff_s=0.2)
    log = tmp_path / "run.mcap"
    for name in SERVICES:  # a peer's restart takes seconds on a busy host: as `twinsync up` does, wait longer
        launcher.start(name, argv_for(name, cfg, model=model_file, log=log, mesh=mesh,
                                      extra=["--peer-grace", str(RESTART_PEER_GRACE_S), *(extra or {}).get(name, [])]))
    return launcher, log


def _wait_line(child, needle, timeout_s=60.0, launcher=None):
    """Wait for a line of ``child`` holding ``needle`` (``launcher``: applying its restart policy meanwhile)."""
    deadline = time.monotonic() + timeout_s
    while not any(needle in ln for ln in child.lines):
        assert time.monotonic() < deadline, f"no {needle!r} from the {child.name}: {child.lines[-5:]}"
        if launcher is not None:
            assert not launcher.poll(), launcher.events
        time.sleep(0.05)


def _realtime(duration):
    return in_fresh_namespace(RunConfig(clock="realtime", seed=2).with_overrides({"scenario.duration_s": duration}))


def test_killed_twin_and_proxy_are_restarted_the_plant_keeps_its_count(tmp_path, model_file):
    """kill -9 the twin, then the proxy, mid-run: the launcher restarts each; the plant sends every sample;
    the twin rejoins and its samples resume; the proxy's outage is counted as loss with its window; the twin
    flagged its output stale meanwhile; the run is incomplete (the twin's gap): exit 3."""
    # stale after 0.1 s without packets: a proxy restarted 0.2 s after its kill is back within ~0.4 s on a quiet host
    cfg = _realtime(8.0).with_overrides({"twin.stale_after_s": 0.1})
    launcher, log = _start(tmp_path, model_file, cfg, "on-failure", {"evaluator": ["--stall-timeout", "1"]})
    try:
        ev = launcher.children["evaluator"]
        wait_scored(ev, 100)
        os.kill(launcher.children["twin"].proc.pid, signal.SIGKILL)
        _wait_line(launcher.children["twin"], "joined the run under way", launcher=launcher)
        before = len(launcher.children["proxy"].lines)
        os.kill(launcher.children["proxy"].proc.pid, signal.SIGKILL)
        codes = launcher.wait(120)
    finally:
        launcher.stop()
    out = "".join(ev.lines)
    assert codes["plant"] == 0, codes
    assert launcher.children["twin"].restarts == 1 and launcher.children["proxy"].restarts == 1, launcher.events
    assert launcher.children["twin"].exits == [-signal.SIGKILL] and launcher.children["proxy"].exits == [-9]
    assert any("joined the run under way" in ln for ln in launcher.children["proxy"].lines[before:])
    assert codes["evaluator"] == 3 and codes["twin"] == 0 and codes["proxy"] == 0, (codes, out[-2000:])
    data = read_log(str(log))
    n = cfg.n_samples
    assert data.counts["/plant/truth"] == n and data.counts["/plant/uplink"] == n  # the plant never stopped
    twin_ks = [o["k"] for _, _, o in data.messages("/twin")]
    assert twin_ks[-1] == n - 1 and len(twin_ks) < n  # resumed to the end, with a gap
    result = json.loads(data.metadata["summary"]["json"])
    assert "rejected" not in result, result["rejected"]  # not one genuine message refused, by any service
    c = result["counts"]  # every sample a service sent is logged: the link fates but those no proxy drew
    assert c["logged"]["link"] + result["packets_unfated"] == n and c["logged"]["twin"] == len(twin_ks)
    assert len(result["twin_gaps"]) == 1, result["twin_gaps"]
    assert result["packets_unfated"] > 0 and result["outages"], result.get("outages")
    w = result["outages"][0]
    assert w["samples"] == w["last_k"] - w["first_k"] + 1 and w["seconds"] > 0
    assert result["packets_lost"] >= result["packets_unfated"]
    stale = [o["k"] for _, _, o in data.messages("/twin") if o.get("stale")]
    assert stale and any(w["first_k"] <= k <= w["last_k"] + 60 for k in stale)  # stale during the outage
    assert result["twin_stale"]["samples"] == len(stale)


def test_killed_evaluator_appends_a_segment_and_report_stitches_them(tmp_path, model_file):
    """kill -9 the evaluator: the restarted one writes run.seg1.mcap (the first is kept, cut short); `report`
    stitches both, counting the segments and the gap between them."""
    cfg = _realtime(12.0)  # long enough for a restart on a busy host (Python and its imports take seconds)
    extra = {"evaluator": ["--stall-timeout", "1"]}
    launcher, log = _start(tmp_path, model_file, cfg, "on-failure", extra)
    try:
        wait_scored(launcher.children["evaluator"], 100)
        size = log.stat().st_size
        os.kill(launcher.children["evaluator"].proc.pid, signal.SIGKILL)
        codes = launcher.wait(120)
    finally:
        launcher.stop()
    assert codes["plant"] == 0 and launcher.children["evaluator"].restarts == 1, (codes, launcher.events)
    seg = tmp_path / "run.seg1.mcap"
    assert seg.exists() and log.stat().st_size >= size  # nothing overwritten
    assert codes["evaluator"] == 3  # the second segment alone is incomplete
    r = twinsync("report", str(log), "--json")
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    s = res["segments"]
    assert s["count"] == 2 and s["recovered"] == [str(log)] and s["paths"] == [str(log), str(seg)]
    n = cfg.n_samples
    held = n - sum(g["samples"] for g in s["gaps"])
    assert res["samples"] <= held and res["samples"] > read_log(str(seg)).counts["/error"]
    assert "stitched from 2 segments" in r.stderr
    assert "rejected" not in json.loads(read_log(str(seg)).metadata["summary"]["json"])  # nothing genuine refused


def test_stopped_and_resumed_twin_proxy_and_evaluator_lose_nothing(tmp_path, model_file):
    """SIGSTOP then SIGCONT the twin, the proxy, then the evaluator, each for longer than the window W and the
    resume silence: each catches up on what queued meanwhile (the twin tick by tick, taking the frames it had not
    reached at their ticks), every sample is logged and not one genuine message is refused; the run is
    complete."""
    from twinsync.nodes.evaluator_node import RESUME_SILENCE_S

    cfg = _realtime(8.0)
    stop_s = max(1.2, 2 * cfg.twin.window * cfg.plant.Ts, 1.2 * RESUME_SILENCE_S)  # the twin's: 3 s
    launcher, log = _start(tmp_path, model_file, cfg, "on-failure", {"evaluator": ["--stall-timeout", "2"]})
    try:
        wait_scored(launcher.children["evaluator"], 100)
        for name in ("twin", "proxy", "evaluator"):
            pid = launcher.children[name].proc.pid
            os.kill(pid, signal.SIGSTOP)
            time.sleep(3.0 if name == "twin" else stop_s)
            os.kill(pid, signal.SIGCONT)
            time.sleep(0.2)
        codes = launcher.wait(120)
    finally:
        launcher.stop()
    out = "".join(launcher.children["evaluator"].lines)
    assert set(codes.values()) == {0} and not any(c.restarts for c in launcher.children.values()), (codes, out[-2000:])
    data = read_log(str(log))
    result = json.loads(data.metadata["summary"]["json"])
    assert "rejected" not in result, result["rejected"]  # not one genuine message refused, by any service
    n, c = cfg.n_samples, result["counts"]
    assert c["logged"] == dict.fromkeys(("truth", "twin", "uplink", "link"), n), c
    assert c["delivered"] == n - sum(o["lost"] for _, _, o in data.messages("/link"))
    assert result["samples"] == n and result["complete"]
    assert c["late_ticks"]["twin"] >= 3.0 / cfg.plant.Ts / 2  # it was stopped (and caught up)


def test_restart_never_leaves_the_service_down_and_the_plant_completes(tmp_path, model_file):
    cfg = _realtime(4.0)
    launcher, log = _start(tmp_path, model_file, cfg, "never", {"evaluator": ["--stall-timeout", "1"]})
    try:
        wait_scored(launcher.children["evaluator"], 50)
        os.kill(launcher.children["twin"].proc.pid, signal.SIGKILL)
        codes = launcher.wait(120)
    finally:
        launcher.stop()
    said = [e for e in launcher.events if "twin" in e]
    assert len(said) == 1 and "leaving it down (--restart never)" in said[0], launcher.events
    assert codes["plant"] == 0 and codes["evaluator"] == 3 and launcher.left_down == {"twin": -9}, codes
    assert read_log(str(log)).counts["/plant/truth"] == cfg.n_samples


class _PlantHold:
    """The test's own peer on the run's mesh, following the ground truth the plant sends (lockstep batches): it
    holds the plant (SIGSTOP, from the subscriber's callback) once it has sent beyond a sample, so that however
    fast the run or slow the host, the run does not end before a restarted service is back."""

    def __init__(self, mesh: dict[str, list[str]], cfg: RunConfig, plant_pid: int) -> None:
        import threading

        from twinsync.services.runtime.launcher import listen_endpoint
        from twinsync.transport.zenoh_session import SessionSettings, open_session
        from twinsync.wire.messages import Keys, TruthSample, decode, decode_batch

        self.newest, self.pid, self._beyond, self.held = -1, plant_pid, None, threading.Event()

        def on_batch(sample) -> None:
            items = decode_batch(sample.payload.to_bytes()).items
            if items:
                self.newest = max(self.newest, decode(bytes(items[-1]), TruthSample).k)
            if self._beyond is not None and self.newest > self._beyond and not self.held.is_set():
                os.kill(self.pid, signal.SIGSTOP)
                self.held.set()

        self.session = open_session(SessionSettings(connect=[listen_endpoint(mesh["plant"])]))
        self.sub = self.session.declare_subscriber(Keys(cfg.namespace, cfg.plant_id).batch("truth"), on_batch)

    def hold_beyond(self, k: int, launcher, timeout_s: float = 60.0) -> None:
        """Let the plant go on, and hold it once it has sent beyond sample ``k``."""
        self.held.clear()
        self._beyond = k
        os.kill(self.pid, signal.SIGCONT)
        assert self.held.wait(timeout_s), f"the plant did not go on beyond sample {k} (at {self.newest})"
        assert not launcher.poll(), launcher.events

    def release(self) -> None:
        self._beyond = None
        try:
            os.kill(self.pid, signal.SIGCONT)
        except ProcessLookupError:
            pass  # the plant has ended


def _pulse_until_joined(hold: _PlantHold, launcher, name: str, timeout_s: float = 60.0) -> None:
    """Let the held plant go on a batch at a time (it answers the restarted service's get for the retained start
    meanwhile) until the restarted ``name`` says it joined the run under way."""
    child, deadline = launcher.children[name], time.monotonic() + timeout_s
    while not any("joined the run under way" in ln for ln in child.lines):
        assert time.monotonic() < deadline, f"the {name} did not rejoin: {child.lines[-5:]}"
        hold.hold_beyond(hold.newest, launcher)
        time.sleep(0.2)


def test_lockstep_killed_twin_and_proxy_resume_the_run_and_the_log_says_what_was_lost(tmp_path, model_file):
    """Lockstep (batches, credit): kill -9 the twin, then the proxy; the plant goes on without each (credit follows
    the truth once the twin's output is silent), the launcher restarts each and it resumes the run: the twin
    from the first frame it gets (the gap in its output recorded), the proxy from the first uplink sample (the
    samples it never drew a fate for recorded as an outage, the twin stepping through them stale)."""
    # 12,000 samples: the hold stops the plant from a callback, and a fast plant on a busy host runs on meanwhile
    # (~15,000 samples/s: a callback 0.1 s late is 1,500 samples), so the run must be long enough not to end first
    cfg = in_fresh_namespace(RunConfig(clock="lockstep", seed=2).with_overrides(
        {"scenario.duration_s": 120.0, "lockstep.batch": 16, "lockstep.window": 64}))
    W = cfg.lockstep.window
    mesh = mesh_flags(SERVICES)
    launcher = Launcher(colour=False, restart="on-failure", backoff_s=0.2)
    log = tmp_path / "run.mcap"
    for name in [s for s in SERVICES if s != "plant"]:
        launcher.start(name, argv_for(name, cfg, model=model_file, log=log, mesh=mesh,
                                      extra=["--peer-grace", str(RESTART_PEER_GRACE_S)]
                                      + (["--stall-timeout", "1"] if name == "evaluator" else [])))
    launcher.start("plant", argv_for("plant", cfg, model=model_file, log=log, mesh=mesh,
                                     extra=["--peer-grace", str(RESTART_PEER_GRACE_S)]))
    hold = _PlantHold(mesh, cfg, launcher.children["plant"].proc.pid)
    try:
        ev, twin, proxy = (launcher.children[s] for s in ("evaluator", "twin", "proxy"))
        hold.hold_beyond(200, launcher)
        os.kill(twin.proc.pid, signal.SIGKILL)
        hold.hold_beyond(hold.newest + 2 * W, launcher)  # beyond the credit the twin's output gave: by the truth
        _pulse_until_joined(hold, launcher, "twin")
        hold.hold_beyond(hold.newest + 2 * W, launcher)  # the twin's output again
        os.kill(proxy.proc.pid, signal.SIGKILL)
        hold.hold_beyond(hold.newest + 2 * W, launcher)
        _pulse_until_joined(hold, launcher, "proxy")
        hold.release()
        codes = launcher.wait(120)
    finally:
        hold.release()
        hold.session.close()
        launcher.stop()
    out = "".join(ev.lines)
    assert launcher.children["twin"].restarts == 1 and launcher.children["proxy"].restarts == 1, launcher.events
    assert codes == {"plant": 0, "evaluator": 3, "twin": 0, "proxy": 0}, (codes, out[-2000:])  # 3: the twin's gap
    assert any("joined the run under way at sample" in ln for ln in proxy.lines)
    assert any("the cloud stream resumed" in ln for ln in twin.lines), twin.lines[-5:]
    data = read_log(str(log))
    n = cfg.n_samples
    assert data.counts["/plant/truth"] == n and data.counts["/plant/uplink"] == n  # the plant sent every sample
    twin_ks = [o["k"] for _, _, o in data.messages("/twin")]
    assert twin_ks == sorted(set(twin_ks)) and twin_ks[-1] == n - 1  # resumed to the end, each tick once
    result = json.loads(data.metadata["summary"]["json"])
    (gap,) = result["twin_gaps"]  # the twin's absence: its output's gap, as the log's samples say
    missing = sorted(set(range(n)) - set(twin_ks))
    assert (gap["first_k"], gap["last_k"]) == (missing[0], missing[-1]) and len(missing) > W
    (w,) = result["outages"]  # the proxy's: the samples it never drew a fate for, after the twin's gap
    assert w["first_k"] > gap["last_k"] and w["samples"] == w["last_k"] - w["first_k"] + 1 == result["packets_unfated"]
    assert w["samples"] > W and result["packets_lost"] >= result["packets_unfated"]
    stale = {o["k"] for _, _, o in data.messages("/twin") if o.get("stale")}
    through = set(range(w["first_k"] + 1 + round(cfg.twin.stale_after_s / cfg.plant.Ts), w["last_k"] + 1))
    assert through and through <= stale  # the twin stepped through the outage on its predictions, flagged stale
    assert result["twin_stale"]["samples"] == len(stale)


def test_up_refuses_an_existing_log(tmp_path):
    log = tmp_path / "x.mcap"
    log.write_bytes(b"old")
    r = twinsync("up", "--log", str(log), "--duration", "1", "--restart", "never")
    assert r.returncode == 2 and "never overwritten" in r.stderr and "Traceback" not in r.stderr
    assert log.read_bytes() == b"old"


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-q"]))
