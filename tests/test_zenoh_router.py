"""Zenoh as its users run it: ``twinsync up`` through a plain Zenoh router of the user's own (a router-mode session
of the zenoh package, no twinsync in it), via ``$ZENOH_CONFIG`` and via ``--router``; a third party's subscriber
(tests/interop/zenoh_subscriber.py: zenoh and the standard library only, written from docs/wire.md) that connects to
the endpoint ``up`` prints and decodes every stream; bad Zenoh input refused before anything starts. Real
processes, lockstep, short runs."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.reader import make_reader

from tests.system import one_line_error, twinsync
from twinsync.transport.zenoh_session import free_port

SUBSCRIBER = Path(__file__).parent / "interop" / "zenoh_subscriber.py"
ROUTER = """import signal, sys, zenoh
conf = zenoh.Config.from_json5('{"mode": "router", "listen": {"endpoints": ["%s"]},'
                               ' "scouting": {"multicast": {"enabled": false}}}')
with zenoh.open(conf):
    print("up", flush=True)
    signal.sigwait({signal.SIGTERM})
"""
# the log's topic of each stream the subscriber takes (the control's done is published, never logged)
TOPICS = {"uplink": "/plant/uplink", "truth": "/plant/truth", "link": "/link", "cloud": "/cloud", "twin": "/twin",
          "net": "/net"}


def _clean_env() -> dict[str, str]:
    """The environment of a third party's process: no PYTHONPATH (the script runs with ``python -I`` too)."""
    return {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "ZENOH_CONFIG")}


@pytest.fixture(scope="module")
def router():
    """A plain Zenoh router on a fixed free loopback port; its endpoint."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen([sys.executable, "-I", "-c", ROUTER % ep], stdout=subprocess.PIPE, text=True,
                            env=_clean_env())
    try:
        assert proc.stdout.readline().strip() == "up"
        yield ep
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def _canonical_log(log: Path) -> dict[str, str]:
    """Per stream, the SHA-256 the subscriber computes (its sorted messages in Python's compact JSON) of the log."""
    import hashlib

    sub = _subscriber_module()
    found: dict[str, list[bytes]] = {}
    with open(log, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(topics=list(TOPICS.values())):
            found.setdefault(channel.topic, []).append(sub.canonical(json.loads(message.data)))
    return {s: hashlib.sha256(b"\n".join(sorted(found[t]))).hexdigest() for s, t in TOPICS.items()}


def _subscriber_module():
    spec = importlib.util.spec_from_file_location("zenoh_subscriber", SUBSCRIBER)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_up_through_a_users_router_via_zenoh_config_and_a_third_party_subscriber_sees_every_stream(
        tmp_path, router, model_file):
    conf = tmp_path / "client.json5"
    conf.write_text(json.dumps({"mode": "client", "connect": {"endpoints": [router]},
                                "scouting": {"multicast": {"enabled": False}}}))
    ns = f"t{os.getpid()}z"
    sub = subprocess.Popen([sys.executable, "-I", str(SUBSCRIBER), router, f"{ns}/p0", "--timeout", "120"],
                           stdout=subprocess.PIPE, text=True, env=_clean_env())
    try:
        assert sub.stdout.readline().strip() == "ready"
        log = tmp_path / "run.mcap"
        r = twinsync("up", "--clock", "lockstep", "--duration", "1", "--namespace", ns, "--model", str(model_file),
                     "--log", str(log), env={"ZENOH_CONFIG": str(conf)})
        assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
        assert f"up: zenoh: every service connects to {router}; a subscriber to {ns}/p0/** connects there" in r.stderr
        got = json.loads(sub.communicate(timeout=60)[0].splitlines()[-1])
    finally:
        sub.kill()
    assert sub.returncode == 0 and got["finished"] and got["errors"] == [], got
    assert got["imported"] == [] and got["run_id_matches_start"] and got["crc_checked"] > 90
    streams = got["streams"]
    for s in ("uplink", "truth", "link", "cloud", "twin"):
        assert streams[s]["distinct_k"] == 100 and streams[s]["k_range"] == [0, 99], (s, streams[s])
    assert streams["control"]["messages"] == 3  # start, end, done
    assert {s: streams[s]["sha256"] for s in TOPICS} == _canonical_log(log)  # what it decoded is what was logged


def test_up_router_runs_every_service_as_a_client_of_it_and_the_logs_control_is_on_the_runs_time(
        tmp_path, router, model_file):
    log = tmp_path / "run.mcap"
    r = twinsync("up", "--router", router, "--clock", "lockstep", "--duration", "1", "--namespace",
                 f"t{os.getpid()}r", "--model", str(model_file), "--log", str(log), "--json",
                 env={"ZENOH_CONFIG": str(tmp_path / "ignored.json5")})  # (the flag wins over the environment)
    assert r.returncode == 0, r.stderr[-3000:]
    assert f"every service connects to {router}" in r.stderr
    result = json.loads(r.stdout)
    assert result["complete"] and result["samples"] == 100, result
    times: dict[str, list[int]] = {}
    with open(log, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=False):
            key = json.loads(message.data)["kind"] if channel.topic == "/control" else "data"
            times.setdefault(key, []).append(message.log_time)
    # lockstep: the start and the end on the run's own (sample-grid) time: start <= every sample <= end
    assert times["start"][0] <= min(times["data"]) and times["end"][0] >= max(times["data"]), times
    assert times["end"][0] - times["start"][0] == 1_000_000_000  # 100 samples of 10 ms


@pytest.mark.parametrize("case", ["router to nothing", "file that does not parse", "router and secure",
                                  "peer file on a fixed port"])
def test_bad_zenoh_input_is_one_line_before_anything_starts(tmp_path, case):
    bad = tmp_path / "bad.json5"
    bad.write_text({"file that does not parse": '{ mode: "client", connect: { endpoints: [',
                    "peer file on a fixed port": '{ listen: { endpoints: ["tcp/127.0.0.1:7447"] } }'}.get(case, "{}"))
    dead = f"tcp/127.0.0.1:{free_port()}"
    argv, env, needles = {
        "router to nothing": (["--router", dead], {}, (f"--router {dead}", "cannot open", "router up")),
        "file that does not parse": ([], {"ZENOH_CONFIG": str(bad)}, (f"ZENOH_CONFIG={bad}", "line 1")),
        "router and secure": (["--router", dead, "--deploy", "secure"], {}, ("--router", "--deploy secure")),
        "peer file on a fixed port": (["--zenoh-config", str(bad)], {}, ("tcp/127.0.0.1:7447", "mode client")),
    }[case]
    r = twinsync("up", "--clock", "lockstep", "--duration", "1", "--log", str(tmp_path / "x.mcap"), *argv, env=env)
    one_line_error(r, *needles)
    assert "up: run" not in r.stdout + r.stderr and not (tmp_path / "x.mcap").exists()


def test_the_subscribers_mac_check_written_from_the_docs_is_the_runs():
    from twinsync.wire.auth import RunAuth, new_secret

    secret, sub = new_secret(), _subscriber_module()
    auth = RunAuth(secret)
    key, payload = "twinsync/p0/uplink", b'{"type":"uplink"}'
    assert sub.mac_ok(secret, key, payload, auth.tag(key, payload))
    assert not sub.mac_ok(secret, key, payload + b" ", auth.tag(key, payload))
    assert not sub.mac_ok(new_secret(), key, payload, auth.tag(key, payload))
