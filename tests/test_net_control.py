"""Run-time control of the link: ``twinsync net get|set`` against the proxy's queryable during a real lockstep
run (real processes, real Zenoh on loopback); the change takes effect at the next uplink sample, the log shows
it and the result splits by profile; a bad change is refused with one line and changes nothing."""

from __future__ import annotations

import io
import re
import time
from contextlib import redirect_stderr, redirect_stdout

import pytest

from tests.system import SERVICES, argv_for, evaluator_json, in_fresh_namespace
from twinsync.config import RunConfig
from twinsync.link.netem import NetemProfile, requested_profile
from twinsync.logs.run_log import load_run
from twinsync.scoring.result import to_json
from twinsync.services.cli import main as cli
from twinsync.services.runtime.launcher import Launcher, listen_endpoint, mesh_flags


def net(*argv: str) -> tuple[int, str, str]:
    """``twinsync net ...`` in this process (the real command, its own Zenoh session): code, stdout, stderr."""
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        code = cli.main(["net", *argv])
    return code, out.getvalue(), err.getvalue()


def test_requested_profile_validates_the_whole_change():
    cur = NetemProfile(delay_s=0.04, loss=0.025)
    assert requested_profile(cur, {"assign": "loss=10% jitter=5ms"}) == cur.replace(loss=0.1, jitter_s=0.005)
    assert requested_profile(cur, {"set": {"delay_s": 0.1}}).delay_s == 0.1
    assert requested_profile(cur, {"profile": "wifi-bursty", "set": {"duplicate": 0.0}}).loss_model == "gemodel"
    for bad, needle in [({"set": {"loss": 1.5}}, "loss"), ({"assign": "delay=-5ms"}, "delay"),
                        ({"set": {"distribution": "cauchy"}}, "distribution"), ({"set": {"bogus": 1}}, "bogus"),
                        ({"profile": "nope"}, "unknown network profile"), ({"frobnicate": 1}, "unknown request"),
                        ({}, "empty"), ([1, 2], "JSON object")]:
        with pytest.raises(ValueError, match=needle):
            requested_profile(cur, bad)


def test_a_set_during_a_lockstep_run_applies_at_the_next_sample_and_is_logged(tmp_path, model_file):
    # a sample a message and no run-ahead: the run lasts long enough for the set (batched, it is over in a second)
    cfg = in_fresh_namespace(RunConfig(clock="lockstep", seed=2).with_overrides(
        {"scenario.duration_s": 60.0, "lockstep.batch": 1, "lockstep.window": 1}))
    namespace = cfg.namespace
    log = tmp_path / "run.mcap"
    mesh = mesh_flags(SERVICES)
    proxy_ep = listen_endpoint(mesh["proxy"])
    launcher = Launcher(colour=False)
    try:
        for name in SERVICES:
            launcher.start(name, argv_for(name, cfg, model=model_file, log=log, mesh=mesh))
        deadline = time.monotonic() + 60
        while not any(re.match(r"progress samples [1-9]", ln) for ln in launcher.children["evaluator"].lines):
            assert time.monotonic() < deadline, "the run did not start"
            time.sleep(0.02)
        where = ["--connect", proxy_ep, "--namespace", namespace]
        code, out, err = net("set", "loss=50%", *where, "--insecure")  # without the run's MAC: refused
        assert code == 2 and "refused (bad-mac)" in err, err
        where += ["--secret", str(tmp_path / "run.secret")]  # the run's (twinsync up names it in its control file)
        code, out, err = net("set", "loss=100%", *where)
        assert code == 0, err
        k = int(re.search(r"applies from sample (\d+)", out).group(1))
        assert 0 < k < cfg.n_samples
        code, out, err = net("set", "loss=150%", *where)  # refused whole, one line, nothing changed
        assert code == 2 and len(err.strip().splitlines()) == 1 and "loss" in err and "unchanged" in err
        code, out, err = net("get", *where, "--json")
        assert code == 0 and f'"k": {k}' in out and '"changes": 1' in out
        codes = launcher.wait(120)
    finally:
        launcher.stop()
    assert set(codes.values()) == {0}, codes
    run = load_run(log)
    changes = [o for _, _, o in run.log.messages("/net")]
    assert [(c["k"], c["source"]) for c in changes] == [(0, "start"), (k, "set")]
    assert changes[1]["profile"]["loss"] == 1.0
    lost = {o["k"]: o["lost"] for _, _, o in run.log.messages("/link")}
    assert all(lost[j] for j in range(k, cfg.n_samples))  # from the next sample on, every packet is lost
    assert not all(lost[j] for j in range(k))
    periods = evaluator_json(launcher)["link_periods"]
    assert [(p["from_k"], p["samples"]) for p in periods] == [(0, k), (k, cfg.n_samples - k)]
    assert periods[1]["mean_abs_error_true"] > periods[0]["mean_abs_error_true"]  # the twin is on its own
    assert to_json(run.result()["link_periods"]) == periods  # `twinsync report` splits the same way


def test_net_without_a_running_system_says_so():
    code, _, err = net("get", "--run-dir", "/nonexistent")
    assert code == 2 and "no running `twinsync up`" in err
    code, _, err = net("set", "--connect", "tcp/127.0.0.1:1", "bogus=1")
    assert code == 2 and "bogus" in err  # checked before anything is sent


def test_the_proxy_never_reads_a_path_it_is_sent():
    """A change naming a profile by path is refused by the proxy (it would read a file on its own host); a file
    is read by `twinsync net` and sent as its fields."""
    from twinsync.link.netem import uplink_link
    from twinsync.nodes import LockstepClock, ProxyNode
    from twinsync.services.single.proxy import NetService

    svc = NetService(ProxyNode(uplink_link(RunConfig()), LockstepClock(0.01)), "paper")
    ok, body = svc.handle(b'{"profile": "/etc/passwd"}')
    assert not ok and "not a built-in profile" in body.decode()
    ok, body = svc.handle(b'{"profile": "../configs/net/paper.toml"}')
    assert not ok
    ok, body = svc.handle(b"")
    assert ok and b'"changes": 0' in body
