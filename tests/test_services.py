"""The real services as separate processes over Zenoh on loopback (scouting off, fresh ports, a namespace
per test)."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from tests.system import evaluator_json, run_system, twinsync, wait_scored
from twinsync.config import RunConfig
from twinsync.logs.mcap_log import read_log
from twinsync.logs.run_log import load_run
from twinsync.nodes import fell_behind
from twinsync.plant.scenario import PAPER
from twinsync.scoring.result import to_json
from twinsync.studies.experiment import run_experiment
from twinsync.twins import ARCHITECTURES

# lockstep (batch B, window W) per architecture: the defaults, one sample a message, a window of one batch, odd
# batches that leave a part at the end; the flow sets the pace only, never a number
FLOWS = {"controller-copy": (1, 8), "kalman-nowcast": (7, 16), "pid-feedforward": (64, 64), "pid-tracking": (13, 200)}


@pytest.mark.parametrize("arch", sorted(ARCHITECTURES))
def test_lockstep_is_bit_identical_to_the_in_process_run(tmp_path, model_file, model_seed0, arch):
    duration = 8.0
    flow = {"lockstep.batch": FLOWS[arch][0], "lockstep.window": FLOWS[arch][1]} if arch in FLOWS else {}
    cfg = RunConfig(seed=3, clock="lockstep").with_overrides({"twin.arch": arch, "scenario.duration_s": duration,
                                                              **flow})
    codes, launcher, log, _ = run_system(tmp_path, model_file, config=cfg)
    assert codes == {"evaluator": 0, "twin": 0, "proxy": 0, "plant": 0}, codes
    ref = run_experiment(RunConfig(seed=3, scenario=PAPER.with_duration(duration)), model_seed0, (arch,))
    run = load_run(log)
    assert np.array_equal(run.y_twin, ref.runs[arch].y_twin)  # bit-identical twin output
    assert np.array_equal(run.alarm, ref.runs[arch].alarm)  # and its sync alarm
    assert np.array_equal(run.r, ref.trace.r) and np.array_equal(run.y, ref.trace.y)
    live = evaluator_json(launcher)
    assert live["architectures"] == to_json(ref.metrics)  # the live numbers, exactly
    assert live["packets_lost"] == int(ref.runs[arch].lost.sum())
    # `twinsync report` on the log gives the same numbers exactly
    r = twinsync("report", str(log), "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["architectures"] == to_json(ref.metrics)


def _realtime_run(tmp_path, model_file, duration):
    tmp_path.mkdir(parents=True, exist_ok=True)
    codes, launcher, log, _ = run_system(tmp_path, model_file, arch="kalman", clock="realtime", seed=1,
                                         duration=duration)
    assert set(codes.values()) == {0}, codes
    live = evaluator_json(launcher)
    behind = [f"{name}: {why}" for name, s in live["lateness"].items() if (why := fell_behind(s))]
    return log, live, behind


def test_realtime_run_is_close_to_the_in_process_run(tmp_path, model_file, model_seed0):
    """Within the documented tolerance -- unless the host made the run fall behind the wall clock (measured:
    more than 1 % late ticks), when its numbers are not comparable: then retry once, and if it fell behind
    again, skip with the measured lateness (a busy host, not a defect; the table says the same)."""
    duration = 6.0
    log, live, behind = _realtime_run(tmp_path / "a", model_file, duration)
    if behind:
        log, live, behind = _realtime_run(tmp_path / "b", model_file, duration)
        if behind:
            pytest.skip(f"the host was too busy twice for a real-time comparison: {behind[0]}")
    ref = run_experiment(RunConfig(seed=1, scenario=PAPER.with_duration(duration)), model_seed0, ("kalman",))
    run = load_run(log)
    assert len(run.k) == len(ref.trace.t)  # every sample scored
    assert np.array_equal(run.r, ref.trace.r)  # the plant side is deterministic on any clock
    assert set(live["lateness"]) == {"plant", "proxy", "twin"} and live["lateness"]["twin"]["ticks"] == len(run.k)
    got, want = live["architectures"]["kalman"], ref.metrics["kalman"]
    # documented tolerance (README "Clocks"): mean |e| within 25 % (a late packet now and then is stepped
    # one tick later than in lockstep); the twin's samples differ from lockstep in only a few per cent
    assert got["mean_abs_error_true"] == pytest.approx(want["mean_abs_error_true"], rel=0.25)
    differs = np.mean(run.y_twin != ref.runs["kalman"].y_twin)
    assert differs < 0.2, differs


def test_start_order_does_not_matter(tmp_path, model_file):
    codes, launcher, log, _ = run_system(tmp_path, model_file, clock="lockstep", duration=2.0,
                                         order=["plant", "proxy", "twin", "evaluator"], delay_between_s=0.7)
    assert set(codes.values()) == {0}, codes
    assert read_log(str(log)).counts["/twin"] == 200


def test_a_missing_service_is_named(tmp_path):
    r = subprocess.run([sys.executable, "-m", "twinsync.services.single.plant", "--ready-timeout", "1",
                        "--namespace", "lonely", "--insecure",
                        "--listen", "tcp/127.0.0.1:0"], capture_output=True, text=True, timeout=60)
    assert r.returncode != 0
    assert "evaluator" in r.stderr and "proxy" in r.stderr and "twin" in r.stderr
    assert "Traceback" not in r.stderr


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_to_the_launcher_ends_everything_with_a_finished_log(tmp_path, model_file, sig):
    log = tmp_path / "run.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "twinsync.services.cli.main", "up", "--clock", "realtime",
                             "--duration", "30",
                             "--model", str(model_file), "--log", str(log)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    seen = []
    for line in proc.stdout:  # wait until the run is live: the evaluator has scored samples
        seen.append(line)
        m = re.search(r"samples (\d+)/", line)
        if m and int(m.group(1)) >= 50:
            break
    proc.send_signal(sig)  # SIGINT is what Ctrl-C sends
    t0 = time.monotonic()
    out, _ = proc.communicate(timeout=30)
    elapsed = time.monotonic() - t0
    assert elapsed < 5.0, f"shutdown took {elapsed:.1f} s"
    assert proc.returncode == 128 + sig, (proc.returncode, out[-2000:])  # the shell's code: 143 SIGTERM, 130 Ctrl-C
    pids = [int(p) for p in os.listdir("/proc") if p.isdigit()]
    for pid in pids:  # no orphan service of this run
        try:
            cmd = open(f"/proc/{pid}/cmdline", "rb").read().decode(errors="replace")
        except OSError:
            continue
        assert str(log) not in cmd or pid == os.getpid(), cmd
    data = read_log(str(log))  # finished: the seeking reader accepts it
    assert data.counts["/plant/truth"] > 0 and data.counts["/twin"] > 0, "".join(seen) + out


def test_make_up_with_a_short_scenario(tmp_path, model_file):
    import pathlib

    root = pathlib.Path(__file__).resolve().parents[1]
    log = tmp_path / "up.mcap"
    r = subprocess.run(["make", "-s", "up", "DURATION=2", "CLOCK=lockstep", "ARCH=III", f"MODEL={model_file}",
                        f"LOG={log}"], cwd=root, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    for service in ("plant", "proxy", "twin", "evaluator"):
        assert f"{service:<9}|" in r.stdout  # prefixed, readable logs of every service
    assert "pid-tracking" in r.stdout and str(log) in r.stdout + r.stderr
    assert read_log(str(log)).counts["/twin"] == 200


@pytest.mark.parametrize("argv, needle", [
    (["twinsync.services.single.twin", "--model", "/nonexistent/model.json"], "not found"),
    (["twinsync.services.single.twin", "--arch", "quantum"], "unknown architecture"),
    (["twinsync.services.single.proxy", "--loss", "1.5"], "[0, 1)"),
    (["twinsync.services.single.plant", "--plant", "a/b"], "invalid plant id"),
    (["twinsync.services.single.plant", "--scenario", "nope"], "unknown scenario"),
    (["twinsync.services.single.replay", "/nonexistent.mcap"], "does not exist"),
])
def test_services_reject_bad_input_with_one_line_and_exit_2(argv, needle):
    r = subprocess.run([sys.executable, "-m", *argv, "--listen", "tcp/127.0.0.1:0", "--ready-timeout", "1",
                        "--insecure"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, (r.returncode, r.stderr)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and needle in lines[0], r.stderr


def test_services_run_as_clients_of_a_zenoh_router_from_a_config_file(tmp_path, model_file, model_seed0):
    """ZENOH_CONFIG points the same services at a router (the multi-host shape), with no mesh flags."""
    import zenoh

    from tests.system import SERVICES, service_argv
    from twinsync.services.runtime.launcher import Launcher
    from twinsync.transport.zenoh_session import free_port

    port = free_port()
    router = zenoh.open(zenoh.Config.from_json5(json.dumps({
        "mode": "router", "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
        "scouting": {"multicast": {"enabled": False}}})))
    try:
        conf = tmp_path / "client.json5"
        conf.write_text(json.dumps({"mode": "client", "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
                                    "scouting": {"multicast": {"enabled": False}}}))
        log = tmp_path / "routed.mcap"
        launcher = Launcher(colour=False)
        for name in SERVICES:
            launcher.start(name, service_argv(name, arch="kalman", clock="lockstep", seed=4, duration=3.0,
                                              model=model_file, log=log, namespace="routed",
                                              mesh={s: [] for s in SERVICES}), env={"ZENOH_CONFIG": str(conf)})
        codes = launcher.wait(120)
    finally:
        router.close()
    assert set(codes.values()) == {0}, codes
    ref = run_experiment(RunConfig(seed=4, scenario=PAPER.with_duration(3.0)), model_seed0, ("kalman",))
    assert np.array_equal(load_run(log).y_twin, ref.runs["kalman"].y_twin)


def test_the_evaluator_scores_what_arrived_when_the_plant_dies(tmp_path, model_file):
    from tests.system import SERVICES, service_argv
    from twinsync.services.runtime.launcher import Launcher, mesh_flags

    log = tmp_path / "orphan.mcap"
    mesh = mesh_flags(SERVICES)
    launcher = Launcher(colour=False)
    for name in SERVICES:
        extra = {"evaluator": ["--stall-timeout", "0.5"]}
        launcher.start(name, service_argv(name, arch="kalman", clock="realtime", seed=0, duration=30.0,
                                          model=model_file, log=log, namespace="orphan", mesh=mesh, extra=extra))
    try:
        ev = launcher.children["evaluator"]
        wait_scored(ev, 100)
        os.kill(launcher.children["plant"].proc.pid, signal.SIGKILL)
        assert ev.proc.wait(60) == 3  # scores the incomplete run by itself, then exits saying so (exit 3)
    finally:
        launcher.stop()
    out = "".join(ev.lines)
    assert "incomplete run" in out
    run = load_run(log)  # a finished log
    assert 0 < len(run.k) < 3000


def test_twin_and_proxy_end_when_the_evaluator_is_gone(tmp_path, model_file):
    """A killed evaluator: the twin and the proxy see its liveliness go, say so in one line and end with exit 3
    (incomplete) within the grace period, instead of waiting for its `done` forever."""
    from tests.system import SERVICES, argv_for, in_fresh_namespace
    from twinsync.services.runtime.launcher import Launcher, mesh_flags
    from twinsync.services.runtime.shell import PEER_GRACE_S

    cfg = in_fresh_namespace(RunConfig(clock="lockstep", seed=0).with_overrides({"scenario.duration_s": 600.0}))
    mesh = mesh_flags(SERVICES)
    launcher = Launcher(colour=False)
    try:
        for name in SERVICES:
            launcher.start(name, argv_for(name, cfg, model=model_file, log=tmp_path / "run.mcap", mesh=mesh))
        wait_scored(launcher.children["evaluator"], 100)
        os.kill(launcher.children["evaluator"].proc.pid, signal.SIGKILL)
        t0 = time.monotonic()
        codes = {n: launcher.children[n].proc.wait(timeout=PEER_GRACE_S + 30) for n in ("twin", "proxy")}
        took = time.monotonic() - t0
    finally:
        launcher.stop()
    assert codes == {"twin": 3, "proxy": 3}, codes
    assert took < PEER_GRACE_S + 30
    for name in ("twin", "proxy"):
        said = [ln for ln in launcher.children[name].lines if "the evaluator is gone" in ln]
        assert len(said) == 1, launcher.children[name].lines[-5:]
