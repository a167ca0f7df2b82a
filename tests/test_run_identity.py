"""A run has an identity and its log is its own (issue 21, item 1), with real commands, services and files: two
concurrent default runs get two complete logs; the control file is per run; no command writes over an existing
file (without --force) or over its input, whatever the path resolves to; a standalone evaluator appends a segment
only to a log of its own run; segments of another run are never stitched; ``up --timeout`` ends with exit 3."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.system import in_fresh_namespace, one_line_error, run_system, twinsync
from twinsync.config import RunConfig
from twinsync.logs.mcap_log import read_log
from twinsync.logs.run_log import RunMeta, log_run_id, open_run_log, versions
from twinsync.services.runtime.launcher import write_config
from twinsync.wire.run_start import RUN_ID_HEX, new_run_id

LOCKSTEP = ["--clock", "lockstep", "--duration", "2"]


def _up(cwd: Path, *args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "twinsync.services.cli.main", "up", *args], cwd=cwd,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.fixture(scope="module")
def recording(tmp_path_factory, model_file) -> Path:
    """A finished lockstep log of a real run (the input the commands below must never write over)."""
    codes, _, log, _ = run_system(tmp_path_factory.mktemp("rec"), model_file, clock="lockstep", duration=2.0)
    assert set(codes.values()) == {0}, codes
    return log


def test_run_ids_are_random_hex():
    ids = {new_run_id() for _ in range(1000)}
    assert len(ids) == 1000 and all(len(i) == RUN_ID_HEX and int(i, 16) >= 0 for i in ids)


def test_two_concurrent_default_runs_write_two_complete_logs(tmp_path):
    """Two `twinsync up` with the same settings started at once: two logs, each named with its own run id, each
    holding its whole run (and recording that id); their control files were their own."""
    procs = [_up(tmp_path, *LOCKSTEP) for _ in range(2)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [e[-2000:] for _, e in outs]
    logs = sorted((tmp_path / "runs").glob("*.mcap"))
    assert len(logs) == 2, logs
    n = RunConfig().with_overrides({"scenario.duration_s": 2.0}).n_samples
    ids = set()
    for log in logs:
        rid = log_run_id(log)
        assert rid is not None and log.stem.endswith(f"-seed0-{rid}"), (log, rid)
        assert read_log(log).counts["/plant/truth"] == n
        start = next(o for _, _, o in read_log(log).messages("/control") if o["kind"] == "start")
        assert start["body"]["run_id"] == rid  # the start message carries it
        ids.add(rid)
    assert len(ids) == 2
    assert not list((tmp_path / "runs").glob("control-*.json"))  # each removed at its run's end
    assert not any("Traceback" in err for _, err in outs)


def test_the_control_file_is_per_run_and_net_picks_one(tmp_path):
    """Two real-time runs of the same namespace and plant at once: a control file each; `net get` without
    --run-id names both ids (exit 2), with one reaches that run's proxy."""
    procs = [_up(tmp_path, "--duration", "8") for _ in range(2)]
    try:
        deadline = time.monotonic() + 120
        while len(files := sorted((tmp_path / "runs").glob("control-twinsync-p0-*.json"))) < 2:
            assert time.monotonic() < deadline and all(p.poll() is None for p in procs), "no two control files"
            time.sleep(0.1)
        ids = [json.loads(f.read_text())["run_id"] for f in files]
        assert all(f.name == f"control-twinsync-p0-{i}.json" for f, i in zip(files, ids, strict=True))
        one_line_error(twinsync("net", "get", cwd=tmp_path), "2 runs of twinsync/p0 are up", *ids, "--run-id")
        while (r := twinsync("net", "get", "--run-id", ids[1], cwd=tmp_path)).returncode != 0:  # (its proxy's up)
            assert time.monotonic() < deadline and procs[1].poll() is None, r.stderr
            time.sleep(0.2)
        assert "twinsync/p0/net: from sample" in r.stdout, r.stdout
    finally:
        for p in procs:
            p.communicate(timeout=300)
    assert [p.returncode for p in procs] == [0, 0]


def test_up_resolves_the_log_path_before_the_existence_check(tmp_path):
    """``dir/nosuchdir/../x.mcap`` is ``dir/x.mcap``; a symbolic link to an existing log is that log; a dangling
    link is refused (never followed); each one line, exit 2, before anything starts, nothing made or changed."""
    old = tmp_path / "x.mcap"
    old.write_bytes(b"an old run")
    (tmp_path / "link.mcap").symlink_to(old)
    (tmp_path / "dangling.mcap").symlink_to(tmp_path / "elsewhere" / "new.mcap")
    for log, needle in ((f"{tmp_path}/nosuchdir/../x.mcap", "never overwritten"),
                        (str(tmp_path / "link.mcap"), "never overwritten"),
                        (str(tmp_path / "dangling.mcap"), "symbolic link to nothing")):
        line = one_line_error(twinsync("up", "--log", log, *LOCKSTEP, cwd=tmp_path), needle)
        assert str(old) in line or "dangling" in line
    assert old.read_bytes() == b"an old run"
    assert not (tmp_path / "nosuchdir").exists() and not (tmp_path / "elsewhere").exists()
    assert not (tmp_path / "runs").exists()  # nothing started


def test_up_force_replaces_a_log_and_its_segments(tmp_path):
    log = tmp_path / "x.mcap"
    log.write_bytes(b"old")
    (tmp_path / "x.seg1.mcap").write_bytes(b"old segment")
    r = twinsync("up", "--log", str(log), "--force", *LOCKSTEP, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "--force: replaced" in r.stderr and not (tmp_path / "x.seg1.mcap").exists()
    assert log_run_id(log) is not None and read_log(log).counts["/plant/truth"] == 200


def test_replay_never_writes_over_its_input_or_an_existing_log(tmp_path, recording):
    before = recording.read_bytes()
    one_line_error(twinsync("replay", str(recording), "--log", str(recording)), "is the input")
    one_line_error(twinsync("replay", str(recording), "--log", str(recording), "--force"), "is the input")
    (tmp_path / "alias.mcap").symlink_to(recording)
    one_line_error(twinsync("replay", str(recording), "--log", str(tmp_path / "alias.mcap")), "is the input")
    other = tmp_path / "other.mcap"
    other.write_bytes(b"another recording")
    one_line_error(twinsync("replay", str(recording), "--log", str(other)), "never overwritten", "--force")
    assert recording.read_bytes() == before and other.read_bytes() == b"another recording"
    r = twinsync("replay", str(recording), "--log", str(other), "--force")
    assert r.returncode == 0, r.stderr[-2000:]
    assert read_log(other).counts["/twin"] == read_log(recording).counts["/twin"]
    assert recording.read_bytes() == before


def test_report_plots_are_named_after_their_logs_and_replace_only_their_own(tmp_path, recording):
    plots = tmp_path / "plots"
    plots.mkdir()
    (plots / "fig5_outputs.png").write_bytes(b"mine")
    (tmp_path / "gone").symlink_to(tmp_path / "nowhere")
    one_line_error(twinsync("report", str(recording), "--plot", str(tmp_path / "gone")), "symbolic link to nothing")
    names = []
    for _ in range(2):  # a rerun replaces its own figures: no -2 pile-up
        r = twinsync("report", str(recording), "--plot", str(plots), "--json")
        assert r.returncode == 0, r.stderr
        names.append([Path(p).name for p in json.loads(r.stdout)["plots"]])
    stem = names[0][0].removeprefix("fig5_outputs_").removesuffix(".png")
    assert names[0] == names[1] == [f"fig5_outputs_{stem}.png", f"fig6_errors_{stem}.png"]
    assert stem.startswith(recording.stem + "-")
    assert sorted(p.name for p in plots.iterdir()) == sorted(["fig5_outputs.png", *names[0]])
    assert (plots / "fig5_outputs.png").read_bytes() == b"mine"  # a file it did not name is never touched


def test_recover_never_writes_over_a_file_or_through_a_link(tmp_path, recording):
    data = recording.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    keep = tmp_path / "keep.mcap"
    keep.write_bytes(b"keep me")
    (tmp_path / "to-keep.mcap").symlink_to(keep)
    (tmp_path / "to-cut.mcap").symlink_to(cut)
    (tmp_path / "to-nothing.mcap").symlink_to(tmp_path / "nothing.mcap")
    one_line_error(twinsync("recover", str(cut), "-o", str(keep)), "never overwritten")
    one_line_error(twinsync("recover", str(cut), "-o", str(tmp_path / "to-keep.mcap")), str(keep), "never overwritten")
    one_line_error(twinsync("recover", str(cut), "-o", str(tmp_path / "to-cut.mcap"), "--force"), "is the input")
    one_line_error(twinsync("recover", str(cut), "-o", str(tmp_path / "to-nothing.mcap")), "symbolic link to nothing")
    assert keep.read_bytes() == b"keep me" and cut.read_bytes() == data[: len(data) // 2]
    assert not (tmp_path / "nothing.mcap").exists()


def _evaluator(cfg: RunConfig, tmp: Path, model: Path, *args: str) -> subprocess.CompletedProcess:
    """The evaluator started alone (as compose or systemd start it), no peer coming."""
    return subprocess.run([sys.executable, "-m", "twinsync.services.single.evaluator", "--config",
                           str(write_config(cfg, tmp)), "--model", str(model), "--ready-timeout", "1", "--insecure",
                           *args],
                          capture_output=True, text=True, timeout=120)


def _log_of_run(path: Path, run_id: str, model_seed0) -> bytes:
    with open_run_log(path, RunMeta(), model_seed0, versions(), run_id=run_id) as log:
        log.write_json("/control", "twinsync.Control", {}, b'{"kind":"start"}', 1, 1)
    return path.read_bytes()


def test_a_standalone_evaluator_never_writes_over_another_runs_log(tmp_path, model_file, model_seed0):
    """A log of another run, a log with no run under way, a file that is no log: refused in one line (exit 2),
    byte for byte unchanged; a log of its own run (--run-id): the next segment, removed again when no run came."""
    cfg = in_fresh_namespace(RunConfig(clock="lockstep"))
    log = tmp_path / "fixed.mcap"
    rid = new_run_id()
    before = _log_of_run(log, rid, model_seed0)
    one_line_error(_evaluator(cfg, tmp_path, model_file, "--log", str(log), "--run-id", new_run_id()),
                   f"is run {rid}'s, not this run's", "never overwritten")
    one_line_error(_evaluator(cfg, tmp_path, model_file, "--log", str(log)), "no run is under way")
    assert log.read_bytes() == before
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"x" * 1000)
    one_line_error(_evaluator(cfg, tmp_path, model_file, "--log", str(junk)), "records no run id")
    assert junk.read_bytes() == b"x" * 1000
    r = _evaluator(cfg, tmp_path, model_file, "--log", str(log), "--run-id", rid)
    assert "writing the next segment" in r.stdout and "services not alive" in r.stderr, (r.stdout, r.stderr)
    assert "Traceback" not in r.stderr and "the empty log" in r.stderr
    assert log.read_bytes() == before and not (tmp_path / "fixed.seg1.mcap").exists()


def test_segments_of_another_run_are_never_stitched(tmp_path):
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    for log in (a, b):
        r = twinsync("up", "--log", str(log), *LOCKSTEP, cwd=tmp_path)
        assert r.returncode == 0, r.stderr[-2000:]
    b.rename(tmp_path / "a.seg1.mcap")
    one_line_error(twinsync("report", str(a)), "a.seg1.mcap is a log of run", "never stitched")


def test_a_start_of_another_run_is_refused_and_counted():
    import dataclasses

    from twinsync.config import EdgeConfig, OpcuaEdgeConfig
    from twinsync.diagnostics.hooks import BenchHooks
    from twinsync.errors import BadInput
    from twinsync.services.runtime.rejections import Intake
    from twinsync.wire.messages import Keys

    cfg, refused = RunConfig(), []
    ours = Intake(Keys(cfg.namespace, cfg.plant_id), cfg, lambda k, why: refused.append(why), BenchHooks("t", env={}),
                  run_id="0123456789ab")
    body = {"n": 10, "t0_ns": 1, "Ts": 0.01, "config": cfg.to_dict()}
    assert not ours.check_start("k", {**body, "run_id": "ba9876543210"}) and refused[-1].code == "other-run"
    assert not ours.check_start("k", body) and refused[-1].code == "other-run"
    assert ours.check_start("k", {**body, "run_id": "0123456789ab"}) and len(refused) == 2
    # an edge's start ([edge.opcua]: the plant host's own, deploy/compose.yaml's edge) is the run's; another seed not
    edge = dataclasses.replace(cfg, edge=EdgeConfig(OpcuaEdgeConfig()))
    assert ours.check_start("k", {**body, "run_id": "0123456789ab", "config": edge.to_dict()})
    with pytest.raises(BadInput, match="seed: 0 != 1"):
        ours.check_start("k", {**body, "run_id": "0123456789ab", "config": dataclasses.replace(edge, seed=1).to_dict()})


def test_up_timeout_ends_with_exit_3_and_says_how_much_was_scored(tmp_path):
    r = twinsync("up", "--duration", "30", "--timeout", "4", cwd=tmp_path)
    assert r.returncode == 3, (r.returncode, r.stderr[-2000:])
    line = next(ln for ln in r.stderr.splitlines() if ln.startswith("up: timed out after 4 s: "))
    scored, n = map(int, re.match(r"up: timed out after 4 s: (\d+) of (\d+) samples scored in ", line).groups())
    assert n == 3000 and 0 < scored < n, line
    assert "up: done" not in r.stderr and "Traceback" not in r.stderr


def test_an_existing_log_is_refused_by_up_before_anything_starts(tmp_path):
    log = tmp_path / "runs" / "mine.mcap"
    log.parent.mkdir()
    log.write_bytes(b"mine")
    os.chmod(log, 0o444)
    one_line_error(twinsync("up", "--log", str(log), *LOCKSTEP, cwd=tmp_path), "never overwritten")
    assert log.read_bytes() == b"mine" and sorted(p.name for p in log.parent.iterdir()) == ["mine.mcap"]
