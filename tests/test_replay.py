"""Replay recorded runs into twins (real services over Zenoh) and recover a log cut by a real SIGKILL."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time

import numpy as np
import pytest

from tests.system import in_fresh_namespace, one_line_error, run_system, twinsync, wait_scored
from twinsync.logs.mcap_log import LogError, read_log
from twinsync.logs.run_log import load_run
from twinsync.scoring.result import to_json


@pytest.fixture(scope="module")
def recording(tmp_path_factory, model_file):
    tmp = tmp_path_factory.mktemp("rec")
    codes, _, log, _ = run_system(tmp, model_file, arch="pid-tracking", clock="lockstep", seed=5, duration=8.0)
    assert set(codes.values()) == {0}, codes
    return log


def replay(*args: str) -> subprocess.CompletedProcess:
    return twinsync("replay", *args)


@pytest.mark.parametrize("stream", ["uplink", "cloud"])
def test_replaying_a_lockstep_run_reproduces_the_twin_bit_identically(tmp_path, recording, stream):
    out = tmp_path / f"replay-{stream}.mcap"
    r = replay(str(recording), "--stream", stream, "--log", str(out), "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    original, again = load_run(recording), load_run(out)
    assert again.arch == original.arch == "pid-tracking"
    assert np.array_equal(again.y_twin, original.y_twin)
    assert np.array_equal(again.r, original.r)
    assert again.meta.source == str(recording)  # the new log names its source
    assert json.loads(r.stdout)["architectures"] == to_json(original.result().architectures)


def test_replay_into_the_papers_architectures_in_one_command(tmp_path, recording):
    r = replay(str(recording), "--arch", "paper", "--log", str(tmp_path), "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    runs = json.loads(r.stdout)["runs"]
    archs = [next(iter(run["architectures"])) for run in runs]
    assert archs == ["controller-copy", "kalman", "pid-tracking"]
    truth = [load_run(run["path"]).r for run in runs]
    assert all(np.array_equal(truth[0], t) for t in truth)  # the same physical data for every twin
    errs = {a: run["architectures"][a]["mean_abs_error_true"] for a, run in zip(archs, runs, strict=True)}
    assert errs["controller-copy"] > errs["kalman"] and errs["controller-copy"] > errs["pid-tracking"]


def test_replay_afresh_with_another_impairment_changes_the_loss_pattern(tmp_path, recording):
    out = tmp_path / "lossy.mcap"
    r = replay(str(recording), "--loss", "0.3", "--seed", "11", "--log", str(out))
    assert r.returncode == 0, r.stderr[-2000:]
    again = load_run(out)
    assert again.packets_lost > 3 * load_run(recording).packets_lost
    assert np.array_equal(again.r, load_run(recording).r)
    heads = [ln for ln in r.stdout.splitlines() if "architecture" in ln and "mean|e| true" in ln]
    assert len(heads) == 1 and heads[0].startswith("architecture"), r.stdout  # one table, the evaluator's not relayed
    rows = [ln.split()[:2] for ln in r.stdout.splitlines() if ln.startswith(("recorded ", "replayed "))]
    assert rows == [["recorded", "pid-tracking"], ["replayed", "pid-tracking"]], r.stdout  # beside the recording's


def test_replay_log_paths_that_cannot_be_are_refused_in_one_line(tmp_path, recording):
    one_line_error(replay(str(recording), "--arch", "paper", "--log", str(tmp_path / "x.mcap")), "a folder")
    assert not (tmp_path / "x.mcap").exists()
    (tmp_path / "a.mcap").write_bytes(b"")
    one_line_error(replay(str(recording), "--log", str(tmp_path / "a.mcap" / "x.mcap")), "a.mcap is a file")


@pytest.mark.parametrize("content", [b"", b"not an mcap file at all", None])
def test_replay_of_a_bad_file_is_one_line_exit_2(tmp_path, content):
    path = tmp_path / "bad.mcap"
    if content is not None:
        path.write_bytes(content)
    one_line_error(replay(str(path)), "replay")


def test_sigkill_of_the_evaluator_loses_at_most_about_a_second(tmp_path, model_file):
    from tests.system import SERVICES, service_argv
    from twinsync.services.runtime.launcher import Launcher, mesh_flags

    log = tmp_path / "killed.mcap"
    mesh = mesh_flags(SERVICES)
    launcher = Launcher(colour=False)
    for name in SERVICES:
        launcher.start(name, service_argv(name, arch="kalman", clock="realtime", seed=0, duration=30.0,
                                          model=model_file, log=log, namespace="sigkill", mesh=mesh))
    try:
        ev = launcher.children["evaluator"]
        wait_scored(ev, 250)  # a few seconds of data logged
        time.sleep(0.7)
        os.kill(ev.proc.pid, signal.SIGKILL)
        killed_ns = time.time_ns()
        ev.proc.wait(10)
    finally:
        launcher.stop()
    with pytest.raises(LogError, match="recover"):
        read_log(str(log))  # an unfinished file
    out = tmp_path / "recovered.mcap"
    r = twinsync("recover", str(log), "-o", str(out), "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["recovered"] > 0
    rec = read_log(str(out))  # valid and indexed
    start = next(o for _, _, o in rec.messages("/control") if o["kind"] == "start")["body"]
    last_k = max(o["k"] for _, _, o in rec.messages("/plant/truth"))
    sent_by_kill = (killed_ns - start["t0_ns"]) / 1e9 / start["Ts"]
    # the chunk is closed at least every second: at most about a second of samples is lost
    assert sent_by_kill - last_k < 1.5 / start["Ts"], (sent_by_kill, last_k)
    run = load_run(out)
    assert len(run.k) > 100


def test_make_up_identify_scenario_records_an_identification_experiment(tmp_path, model_file):
    from twinsync.config import PlantConfig
    from twinsync.logs.mcap_log import read_log as read
    from twinsync.sysid.armax import IdentifiedModel, fit_armax

    log = tmp_path / "identify.mcap"
    r = twinsync("up", "--scenario", "identify", "--clock", "lockstep", "--model", str(model_file), "--log", str(log))
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    model_path = tmp_path / "model.json"
    r = twinsync("identify", "--from", str(log), "-o", str(model_path))
    assert r.returncode == 0, r.stderr
    model = IdentifiedModel.load(model_path)
    uplink = sorted((o for _, _, o in read(str(log)).messages("/plant/uplink")), key=lambda o: o["k"])
    assert len(uplink) == 30000  # the whole 300 s experiment was recorded
    direct = fit_armax(np.array([o["u"] for o in uplink]), np.array([o["y"] for o in uplink]), 0.01)
    assert model.acceleration_gain == direct.acceleration_gain
    assert abs(model.acceleration_gain / PlantConfig().acceleration_gain - 1) < 0.05


def test_realtime_replay_at_a_speed_factor(tmp_path, recording):
    out = tmp_path / "fast.mcap"
    r = replay(str(recording), "--clock", "realtime", "--speed", "8", "--log", str(out))
    assert r.returncode == 0, r.stderr[-2000:]
    again, original = load_run(out), load_run(recording)
    assert len(again.k) == len(original.k) and again.missing == 0  # every sample, in real time
    start = next(o for _, _, o in again.log.messages("/control") if o["kind"] == "start")["body"]
    assert start["speed"] == 8 and start["Ts"] == pytest.approx(0.01 / 8)
    twin_times = [lt for lt, _, _ in again.log.messages("/twin")]
    recorded_s = len(original.k) * 0.01
    assert (max(twin_times) - min(twin_times)) / 1e9 < recorded_s / 2  # paced 8x faster than recorded
    plant = again.result()["lateness"]["plant"]  # the replay's: against its own clock, not the recording's
    assert plant["ticks"] == len(original.k) and plant["median_ms"] > -plant["period_ms"]


def test_the_replay_service_republishes_every_logged_payload_to_a_subscriber(tmp_path):
    """The replay service alone (a real process) into a real Zenoh subscriber standing in for the twin and the
    evaluator: every message arrives, each key's in order, byte for byte as logged."""
    import sys
    import threading
    from dataclasses import replace

    import zenoh

    from twinsync.config import LockstepConfig, RunConfig
    from twinsync.logs.mcap_log import RunLogWriter
    from twinsync.logs.run_log import TOPICS, RunMeta, schema_for
    from twinsync.services.runtime.launcher import write_config
    from twinsync.transport.zenoh_session import SessionSettings, announce, endpoint, free_port, publisher_for
    from twinsync.wire.messages import (
        CloudFrame,
        Control,
        Keys,
        LinkEvent,
        TruthSample,
        UplinkSample,
        decode_batch,
        encode,
    )

    cfg = in_fresh_namespace(replace(RunConfig(clock="lockstep"), lockstep=LockstepConfig(batch=64)))
    n = 300
    logged: dict[type, list[bytes]] = {cls: [] for cls in (TruthSample, UplinkSample, CloudFrame, LinkEvent)}
    log = tmp_path / "rec.mcap"
    with RunLogWriter(log, metadata={"run": RunMeta(config=cfg).to_record()}, timer=False) as w:
        for k in range(n):
            for msg in (UplinkSample("p0", k, k * 0.01, 0.1, 0.2 + k, 7), CloudFrame("p0", k, ()),
                        LinkEvent("p0", k, k * 0.01, False, 0.0, 7, 7),
                        TruthSample("p0", k, k * 0.01, 0.2, 0.0, 0.1, 0.2, 0.5, False)):
                logged[type(msg)].append(encode(msg))
                w.write_json(TOPICS[type(msg)], *schema_for(type(msg)), logged[type(msg)][-1], k, k)
    keys = Keys(cfg.namespace, cfg.plant_id)
    # lockstep: one batch a stream per lockstep.batch samples, as the plant and the proxy send them
    key_of = {cls: keys.batch(s) for cls, s in ((TruthSample, "truth"), (UplinkSample, "uplink"),
                                                  (CloudFrame, "cloud"), (LinkEvent, "link"))}
    got: dict[str, list[bytes]] = {key: [] for key in key_of.values()}
    lock, ended = threading.Lock(), threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        batch = decode_batch(sample.payload.to_bytes())
        with lock:
            got[str(sample.key_expr)].extend(bytes(item) for item in batch.items)

    ep = endpoint(free_port())
    session = zenoh.open(SessionSettings(listen=[ep]).to_config())
    try:
        subs = [session.declare_subscriber(key, on_sample) for key in key_of.values()]
        subs.append(session.declare_subscriber(keys.control("end"), lambda _s: ended.set()))
        tokens = [announce(session, keys, role) for role in ("twin", "evaluator")]
        proc = subprocess.Popen([sys.executable, "-m", "twinsync.services.single.replay", str(log), "--stream", "cloud",
                                 "--config", str(write_config(cfg, tmp_path)), "--connect", ep, "--insecure"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            assert ended.wait(60), "no end from the replay"
            publisher_for(session, keys.control("done"), lossless=True).put(encode(Control("p0", "done", {})))
            out, err = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
        assert proc.returncode == 0, err
        assert f"republished {4 * n} messages" in out
        with lock:
            assert {cls: got[key] for cls, key in key_of.items()} == logged
        del subs, tokens
    finally:
        session.close()
