"""Message authentication (issue 21 item 2, twinsync.wire.auth): every message of a run carries the run's MAC, and a
message without it -- forged by a process that can reach the services but has no run secret, or an earlier run's
replayed -- is refused before anything else looks at it, counted as ``bad-mac`` or ``other-run``. Real sessions and
real processes: an attacker (tests/attack.py) front-runs the uplink, truth and twin streams, fills in lost packets
with valid CRCs, spoofs start/end/done and credit and replays a captured earlier run; the run's numbers are the clean
run's."""

from __future__ import annotations

import base64
import json
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from tests.system import SERVICES, evaluator_json, one_line_error, run_config, service_argv, twinsync
from twinsync.limits import Refusal
from twinsync.wire.auth import ATTACHMENT_BYTES, RunAuth, SecretError, new_secret, read_secret, write_secret

# --- the pieces --------------------------------------------------------------------------------------------------


def test_a_tag_is_the_runs_and_anything_else_is_refused():
    a, b = RunAuth(new_secret()), RunAuth(new_secret())
    key, payload = "ns/p0/uplink", b'{"type":"uplink"}'
    tag = a.tag(key, payload)
    assert len(tag) == ATTACHMENT_BYTES and tag[:8] == a.run and a.check(key, payload, tag) is None
    assert a.signer(key)(payload) == tag  # one key's prepared state gives the same tag
    for why, att in [("bad-mac", None), ("bad-mac", tag[:-1]), ("bad-mac", a.run + bytes(16)),
                     ("other-run", b.tag(key, payload))]:
        r = a.check(key, payload, att)
        assert isinstance(r, Refusal) and r.code == why, (why, r)
    assert a.check("ns/p0/truth", payload, tag).code == "bad-mac"  # another key
    assert a.check(key, payload + b" ", tag).code == "bad-mac"  # another payload


def test_a_second_message_of_an_index_with_other_contents_is_a_conflict_not_a_duplicate():
    """What the MAC cannot tell (a sender with the secret that sends a sample twice, differently): each consumer
    counts it as a ``conflict``; the first stands. A copy alike (a link's duplicate, a replay of the same message)
    stays a ``duplicate``."""
    from tests.reference_links import FixedDelayBernoulli
    from twinsync.limits import StreamWindow
    from twinsync.link.impairment import Packet
    from twinsync.nodes import EvaluatorNode, LockstepClock, ProxyNode, Rejected
    from twinsync.seeds import rng_for
    from twinsync.twins.gate import HeldSample, PacketGate
    from twinsync.twins.ring import PacketRing
    from twinsync.wire.messages import Control, TruthSample, TwinSample, UplinkSample

    w = StreamWindow(8, "x", lambda a, b: a == b)
    w.take(3, "a")
    assert w.problem(3, None, "a").code == "duplicate" and w.problem(3, None, "b").code == "conflict"
    assert w.problem(3).code == "duplicate"  # (contents not given: a duplicate)
    w.take_range(4, 6, ["d", "e", "f"])
    assert w.problem(5, None, "x").code == "conflict" and w.problem(5, None, "e").code == "duplicate"
    ev = EvaluatorNode(0.01, now=0.0, clock="lockstep", arch="kalman")
    ev.record(Control("p0", "start", {"n": 10, "Ts": 0.01, "t0_ns": 0}), 0.0)
    for msg in (TruthSample("p0", 0, 0.0, 0.1, 0.0, 0.0, 0.1, 0.1, False), TwinSample("p0", "kalman", 0, 0.0, 0.1,
                                                                                     0, 5)):
        assert ev.check(msg, 0.0) is None
        ev.record(msg, 0.0)
    assert ev.check(TwinSample("p0", "kalman", 0, 0.0, 0.1, 0, 99), 0.0).code == "duplicate"  # only its send time
    assert ev.check(TwinSample("p0", "kalman", 0, 0.0, 0.2, 0, 5), 0.0).code == "conflict"
    assert ev.check(TruthSample("p0", 0, 0.0, 0.1, 0.0, 0.0, 0.1, 0.2, False), 0.0).code == "conflict"
    proxy = ProxyNode(FixedDelayBernoulli(rng_for(1, "link"), 0.02, 0.0), LockstepClock(0.01))
    proxy.on_uplink(UplinkSample("p0", 0, 0.0, 0.0, 0.1, 1), 0)
    assert proxy.on_uplink(UplinkSample("p0", 0, 0.0, 0.0, 0.1, 2), 0).reason.code == "duplicate"
    got = proxy.on_uplink(UplinkSample("p0", 0, 0.0, 0.0, 0.3, 1), 0)
    assert isinstance(got, Rejected) and got.reason.code == "conflict" and proxy.duplicates == 1
    ring, held = PacketRing(8), HeldSample(PacketGate(8))
    for twin in (ring, held):
        for y in (0.1, 0.1, 0.2):
            twin.receive(Packet(0, 0.0, 0.0, y))
        rejected = twin.rejected if twin is ring else twin.gate.rejected
        assert rejected == {"duplicate": 1, "conflict": 1}


def test_a_secret_file_is_private_never_replaced_and_checked(tmp_path):
    path = write_secret(tmp_path / "s")
    assert (path.stat().st_mode & 0o777) == 0o600 and len(path.read_text().strip()) == 64
    secret = read_secret(path)
    assert RunAuth(secret).run == RunAuth.from_file(path).run
    with pytest.raises(FileExistsError):
        write_secret(path)
    assert read_secret(path) == secret
    os.chmod(path, 0o644)
    with pytest.raises(SecretError, match="open to others"):
        read_secret(path)
    for name, text in [("short", "abcd\n"), ("junk", "z" * 64), ("long", "a" * 10_000)]:
        bad = tmp_path / name
        bad.write_text(text)
        os.chmod(bad, 0o600)
        with pytest.raises(SecretError, match="not 64 hex digits"):
            read_secret(bad)
    with pytest.raises(SecretError, match="does not exist"):
        read_secret(tmp_path / "none")
    with pytest.raises(SecretError, match="not a regular file"):
        read_secret(tmp_path)


def test_the_session_queues_only_the_runs_messages_and_counts_the_rest_on_the_readers_thread(tmp_path):
    """A shell with the run secret: of the puts on its key, only the one with the run's MAC reaches its queue; the
    others are counted by reason (a mark in the queue hands the counts on when the reader takes it) -- and its own
    puts and replies carry the MAC."""
    import argparse

    import zenoh

    from twinsync.config import RunConfig
    from twinsync.services.runtime.session import error_problem
    from twinsync.services.runtime.shell import Shell, get
    from twinsync.transport.zenoh_session import endpoint, free_port
    from twinsync.wire.messages import Control, UplinkSample, encode

    ep = endpoint(free_port())
    secret = write_secret(tmp_path / "run.secret")
    auth, other = RunAuth.from_file(secret), RunAuth(new_secret())
    args = argparse.Namespace(listen=[ep], connect=[], zenoh_config=None, ready_timeout=1.0, peer_grace=5.0,
                              secret=str(secret), insecure=False)
    sh = Shell("proxy", args, RunConfig(namespace=f"q{time.time_ns() % 10**9}"), open_at_once=True)
    conf = zenoh.Config()
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([ep]))
    try:
        q = sh.subscribe(sh.keys.uplink)
        sh.serve(sh.keys.net, lambda payload: (True, b'{"ok": true}'))
        with zenoh.open(conf) as peer:
            got = peer.declare_subscriber(sh.keys.control("done"))
            deadline = time.monotonic() + 10
            while not list(peer.liveliness().get(sh.keys.alive_all, timeout=0.2)) and time.monotonic() < deadline:
                sh.announce()
            time.sleep(0.3)
            key = sh.keys.uplink
            good = encode(UplinkSample(sh.keys.plant, 1, 0.01, 0.0, 0.1, 1))
            forged = [None, auth.run + bytes(16), b"x" * 5, other.tag(key, good)]
            for att in forged:
                peer.put(key, good, attachment=att)
            peer.put(key, good, attachment=auth.tag(key, good))
            item = get(q, 10.0)
            while item is None:  # (the mark of the refusals ahead of it: handed on, None like a wake-up)
                item = get(q, 10.0)
            assert item[1] == good and get(q, 0.3) is None  # only the run's own
            assert sh.rejections.counts == {(key, "bad-mac"): 3, (key, "other-run"): 1}
            # its puts carry the run's MAC
            sh.publish(sh.keys.control("done"), Control(sh.keys.plant, "done", {}))
            sample = got.recv()
            assert auth.check(str(sample.key_expr), sample.payload.to_bytes(), sample.attachment.to_bytes()) is None
            # a query without the run's MAC gets an error reply, one with it a reply with the run's MAC
            (reply,) = list(peer.get(sh.keys.net, timeout=5.0))
            assert reply.ok is None and b"bad-mac" in reply.err.payload.to_bytes()
            # ... which is the run's too (its MAC in the encoding's schema: an error reply has no attachment)
            assert error_problem(auth, sh.keys.net, reply.err) is None
            assert error_problem(other, sh.keys.net, reply.err).code == "other-run"
            assert error_problem(auth, sh.keys.uplink, reply.err).code == "bad-mac"  # (another key's)
            assert sh.link.error_verified(sh.keys.net, reply)
            (reply,) = list(peer.get(sh.keys.net, attachment=auth.tag(sh.keys.net, b""), timeout=5.0))
            assert auth.check(sh.keys.net, reply.ok.payload.to_bytes(), reply.ok.attachment.to_bytes()) is None
            sh.take_refused()
            assert sh.rejections.counts[(sh.keys.net, "bad-mac")] == 1
    finally:
        sh.close()


def test_twinsync_secret_makes_one_and_never_replaces_it(tmp_path):
    r = twinsync("secret", str(tmp_path / "run.secret"))
    assert r.returncode == 0 and "run id" in r.stdout, r.stderr
    assert RunAuth.from_file(tmp_path / "run.secret").run.hex() in r.stdout
    one_line_error(twinsync("secret", str(tmp_path / "run.secret")), "exists")


@pytest.mark.parametrize("problem, needle", [
    ("none", "no run secret: give --secret FILE"), ("both", "not both"), ("missing", "does not exist"),
    ("open", "open to others"), ("malformed", "not 64 hex digits"), ("deploy folder without it", "does not exist"),
])
def test_a_service_without_a_usable_secret_is_one_line_and_exit_2_before_anything_starts(tmp_path, problem, needle):
    secret = tmp_path / "run.secret"
    flags = [] if problem == "none" else ["--secret", str(secret)]
    if problem in ("both", "open"):
        write_secret(secret)
    if problem == "both":
        flags.append("--insecure")
    if problem == "open":
        os.chmod(secret, 0o640)
    if problem == "malformed":
        secret.write_text("not a secret\n")
        os.chmod(secret, 0o600)
    if problem == "deploy folder without it":  # the deployment's configuration, and no run.secret beside the certs
        from twinsync.transport.deploy import write_configs

        write_configs(tmp_path / "certs", tmp_path, connect="tls/localhost:1", listen="tls/localhost:1")
        flags = ["--zenoh-config", str(tmp_path / "plant.json5"), "--secret", str(tmp_path / "certs" / "run.secret")]
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "twinsync.services.single.plant", "--listen", "tcp/127.0.0.1:0",
                        *flags], capture_output=True, text=True, timeout=60)
    line = one_line_error(r, "plant: error: ", needle)
    assert time.monotonic() - t0 < 20 and "alive" not in line  # before it opened a session or waited for anyone


def test_twinsync_net_takes_the_secret_twinsync_up_names_and_a_query_without_it_is_refused(tmp_path, model_file):
    namespace = f"upnet{time.time_ns() % 10**9}"
    log = tmp_path / "run.mcap"
    up = subprocess.Popen([sys.executable, "-m", "twinsync.services.cli.main", "up", "--clock", "realtime",
                           "--duration", "6", "--model", str(model_file), "--log", str(log), "--namespace", namespace],
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        seen = []
        for line in up.stdout:  # until the run is live (the proxy is up)
            seen.append(line)
            if re.search(r"samples [1-9]\d*/", line):
                break
        controls = list(tmp_path.glob(f"control-{namespace}-p0-*.json"))  # the run's own (its id in the name)
        assert len(controls) == 1, "".join(seen)
        control = controls[0]
        secret = Path(json.loads(control.read_text())["secret"])
        assert secret.stat().st_mode & 0o777 == 0o600 and secret.parent.stat().st_mode & 0o777 == 0o700
        where = ["--run-dir", str(tmp_path), "--namespace", namespace, "--timeout", "20"]
        r = twinsync("net", "get", *where)
        assert r.returncode == 0 and "from sample" in r.stdout, r.stderr
        one_line_error(twinsync("net", "set", "loss=50%", *where, "--insecure"), "refused (bad-mac)")
        out = "".join(seen) + up.communicate(timeout=120)[0]
    finally:
        if up.poll() is None:
            up.kill()
    assert up.returncode == 0, out[-3000:]
    assert not secret.exists()  # the run's own: gone with its temporary folder


# --- real runs: the attacker without the secret -------------------------------------------------------------------


def _attacker(tmp_path: Path, mesh: dict, cfg, **spec) -> subprocess.Popen:
    """The attacker process (tests/attack.py) on the mesh's ``attack`` endpoint, ready."""
    file = tmp_path / f"attack-{time.monotonic_ns()}.json"
    file.write_text(json.dumps({"listen": mesh["attack"][1], "connect": mesh["attack"][3::2],
                                "namespace": cfg.namespace, "plant": cfg.plant_id, "arch": cfg.twin.arch,
                                "n": cfg.n_samples, "Ts": cfg.plant.Ts, "clock": cfg.clock,
                                "config": cfg.to_dict(), **spec}))
    proc = subprocess.Popen([sys.executable, "-m", "tests.attack", str(file)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "attack: ready"
    return proc


def _sent(proc: subprocess.Popen) -> dict:
    """What the attacker sent: {"sent": per kind, "by_key": per key}."""
    proc.terminate()
    out = proc.communicate(timeout=30)[0]
    return json.loads(out.strip().splitlines()[-1])


class Capture:
    """A session in the mesh that records every message of the run with its attachment (what an eavesdropper on an
    earlier run has)."""

    def __init__(self, mesh: dict, prefix: str) -> None:
        from twinsync.transport.zenoh_session import SessionSettings, open_session

        self.got: list[tuple[str, bytes, bytes | None]] = []
        self._lock = threading.Lock()
        self.session = open_session(SessionSettings(listen=[mesh["capture"][1]], connect=mesh["capture"][3::2]))
        self.sub = self.session.declare_subscriber(f"{prefix}/**", self._on)

    def _on(self, sample) -> None:
        att = sample.attachment
        with self._lock:
            self.got.append((str(sample.key_expr), sample.payload.to_bytes(), None if att is None else att.to_bytes()))

    def save(self, path: Path) -> Path:
        self.sub.undeclare()
        self.session.close()
        with self._lock:
            path.write_text(json.dumps([[k, base64.b64encode(p).decode(), None if a is None else
                                         base64.b64encode(a).decode()] for k, p, a in self.got]))
        return path


def _run(folder: Path, cfg, model_file: Path, mesh: dict, timeout_s: float = 120.0):
    """The four services of ``cfg`` in ``folder`` (its own run secret beside its configuration); exit codes,
    launcher, log."""
    from twinsync.services.runtime.launcher import Launcher

    folder.mkdir(mode=0o700, exist_ok=True)
    log = folder / "run.mcap"
    launcher = Launcher(colour=False)
    for name in SERVICES:
        launcher.start(name, service_argv(name, arch=cfg.twin.arch, clock=cfg.clock, seed=cfg.seed,
                                          duration=cfg.scenario.duration_s, model=model_file, log=log,
                                          namespace=cfg.namespace, mesh=mesh, config=cfg))
    return launcher.wait(timeout_s), launcher, log


def _by(live: dict, service: str) -> dict:
    return live.get("rejected", {}).get("by_service", {}).get(service, {})


def test_forgeries_without_the_secret_and_an_earlier_runs_replay_change_nothing_lockstep(tmp_path, model_file,
                                                                                         model_seed0):
    from twinsync.logs.mcap_log import read_log
    from twinsync.logs.run_log import load_run
    from twinsync.scoring.result import to_json
    from twinsync.services.runtime.launcher import mesh_flags
    from twinsync.studies.experiment import run_experiment
    from twinsync.wire.messages import Keys

    namespace = f"auth{time.time_ns() % 10**9}"
    # a short batch and window: the run is paced by its credit, so the attacker's forgeries interleave with it
    cfg = run_config(arch="kalman", clock="lockstep", seed=3, duration=6.0, namespace=namespace,
                     lockstep__batch=16, lockstep__window=64)
    ref = run_experiment(cfg.with_overrides({"lockstep.batch": 256, "lockstep.window": 2048}), model_seed0,
                         ("kalman",))
    prefix = Keys(namespace, cfg.plant_id).prefix
    # run 1, clean, captured with its genuine MACs
    mesh = mesh_flags(SERVICES + ["capture"])
    capture = Capture(mesh, prefix)
    codes, launcher, _ = _run(tmp_path / "run1", cfg, model_file, mesh)
    captured = capture.save(tmp_path / "captured.json")
    assert set(codes.values()) == {0}, codes
    assert evaluator_json(launcher)["architectures"] == to_json(ref.metrics)
    # run 2, the same namespace and plant, another secret: attacked on every key, and run 1 replayed into it
    mesh = mesh_flags(SERVICES + ["attack"])
    attacker = _attacker(tmp_path, mesh, cfg, replay_file=str(captured))
    try:
        codes, launcher, log = _run(tmp_path / "run2", cfg, model_file, mesh)
    finally:
        sent = _sent(attacker)["sent"]
    out = "".join(ln for c in launcher.children.values() for ln in c.lines)
    assert set(codes.values()) == {0}, (codes, out[-3000:])
    assert "Traceback" not in out and all(sent.get(k, 0) > 0 for k in ("replay", "front", "fill", "control",
                                                                       "credit")), sent
    live = evaluator_json(launcher)
    assert live["architectures"] == to_json(ref.metrics)  # exactly the clean run's numbers
    run = load_run(log)
    assert np.array_equal(run.y_twin, ref.runs["kalman"].y_twin) and np.array_equal(run.r, ref.trace.r)
    assert run.expected == cfg.n_samples and not run.partial  # no spoofed end, done or start was taken
    ev = _by(live, "evaluator")
    assert ev.get("bad-mac", 0) > 0 and ev.get("other-run", 0) > 0, live.get("rejected")
    # nothing of what it refused reached a decoder: no genuine sample refused as a duplicate or from the future
    for service in ("evaluator", "proxy", "twin", "plant"):
        assert not set(_by(live, service)) - {"bad-mac", "other-run"}, (service, live["rejected"])
    data = read_log(str(log))
    assert data.counts["/plant/truth"] == cfg.n_samples and data.counts["/rejected"] > 0


def test_forgeries_in_real_time_are_refused_and_counted_exactly(tmp_path, model_file):
    """Front-running, filled-in losses and spoofed control in real time, a fixed number of forged puts: the
    evaluator (subscribed to every key of the run) counts each one, exactly; no genuine sample is refused, no lost
    packet is delivered, the run ends as it would (spoofed done and end ignored); a link change without the run's
    MAC is refused with the profile unchanged."""
    from twinsync.logs.mcap_log import read_log
    from twinsync.logs.run_log import load_run
    from twinsync.plant.loop import LocalLoop, simulate
    from twinsync.services.cli import main as cli
    from twinsync.services.runtime.launcher import mesh_flags
    from twinsync.wire.messages import Keys

    namespace = f"authrt{time.time_ns() % 10**9}"
    cfg = run_config(arch="kalman", clock="realtime", seed=4, duration=4.0, namespace=namespace,
                     **{"network.loss": 0.1})
    mesh = mesh_flags(SERVICES + ["attack"])
    attacker = _attacker(tmp_path, mesh, cfg, kinds=["front", "fill", "control"], stop_after=900)
    folder = tmp_path / "rt"
    try:
        from tests.system import wait_scored
        from twinsync.services.runtime.launcher import Launcher

        folder.mkdir(mode=0o700)
        log = folder / "run.mcap"
        launcher = Launcher(colour=False)
        for name in SERVICES:
            launcher.start(name, service_argv(name, arch="kalman", clock="realtime", seed=4, duration=4.0,
                                              model=model_file, log=log, namespace=namespace, mesh=mesh, config=cfg))
        wait_scored(launcher.children["evaluator"], 50)
        import contextlib
        import io

        err = io.StringIO()
        with contextlib.redirect_stderr(err):  # a change without the run's MAC: refused, one line
            code = cli.main(["net", "set", "loss=90%", "--connect", mesh["proxy"][1], "--namespace", namespace,
                             "--insecure"])
        assert code == 2 and "refused" in err.getvalue() and "bad-mac" in err.getvalue(), err.getvalue()
        codes = launcher.wait(120)
    finally:
        got = _sent(attacker)
    out = "".join(ln for c in launcher.children.values() for ln in c.lines)
    assert set(codes.values()) == {0}, (codes, out[-3000:])
    live = evaluator_json(launcher)
    sent, by_key = got["sent"], got["by_key"]
    total = sum(sent.values())
    assert total == 900 and sent.get("fill", 0) > 0 and sent.get("control", 0) > 0, sent
    # each forged put counted exactly once by each service it reached, in the evaluator's summary: the evaluator
    # (every key of the run), the proxy (uplink, control, and the link change), the twin (cloud, control), the plant
    # (done)
    keys = Keys(namespace, cfg.plant_id)
    control = sum(n for key, n in by_key.items() if key.startswith(f"{keys.prefix}/control/"))
    expected = {"evaluator": total, "proxy": by_key.get(keys.uplink, 0) + control + 1,
                "twin": by_key.get(keys.cloud, 0) + control, "plant": by_key.get(keys.control("done"), 0)}
    assert {s: _by(live, s) for s in expected} == {s: {"bad-mac": n} for s, n in expected.items()}, by_key
    run = load_run(log)  # (real time: the twin's numbers depend on arrivals; the plant's are the seed's)
    assert run.expected == cfg.n_samples and not run.partial
    assert np.array_equal(run.r, simulate(LocalLoop.of_run(cfg), cfg.n_samples).r)  # every truth sample genuine
    data = read_log(str(log))
    lost = {o["k"] for _, _, o in data.messages("/link") if o["lost"]}
    delivered = {p["k"] for _, _, o in data.messages("/cloud") for p in o["packets"]}
    assert lost and not lost & delivered  # no filled-in loss was taken
    assert [o["source"] for _, _, o in data.messages("/net")] == ["start"]  # the forged link change: not applied


def test_a_flood_of_forgeries_is_counted_exactly_in_the_logs_summary(tmp_path, model_file):
    """An independent session floods the running proxy, twin and evaluator (waiting for the plant) with N forged
    well-formed messages (beyond every service's rate of reports) and M malformed ones with the run's MAC (an
    insider): after the run, the log's summary counts each exactly once per service it reached, the sum of the
    log's /rejected records is that summary, and the run's numbers are untouched."""
    from twinsync.logs.mcap_log import read_log
    from twinsync.nodes.rejections import from_log
    from twinsync.services.runtime.launcher import Launcher, mesh_flags
    from twinsync.transport.zenoh_session import SessionSettings, open_session
    from twinsync.wire.messages import Keys, UplinkSample, encode

    namespace = f"flood{time.time_ns() % 10**9}"
    cfg = run_config(arch="kalman", clock="lockstep", seed=5, duration=2.0, namespace=namespace)
    keys, N, M = Keys(namespace, cfg.plant_id), 3000, 7
    mesh = mesh_flags(SERVICES + ["flood"])
    folder = tmp_path / "run"
    folder.mkdir(mode=0o700)
    log, launcher = folder / "run.mcap", Launcher(colour=False)
    argv = {name: service_argv(name, arch="kalman", clock="lockstep", seed=5, duration=2.0, model=model_file, log=log,
                               namespace=namespace, mesh=mesh, config=cfg) for name in SERVICES}
    for name in ("evaluator", "proxy", "twin"):
        launcher.start(name, argv[name])
    s = open_session(SessionSettings(listen=[mesh["flood"][1]], connect=mesh["flood"][3::2]))
    try:
        deadline = time.monotonic() + 60
        while {"evaluator", "proxy", "twin"} - {str(r.ok.key_expr).rsplit("/", 1)[-1]
                                                for r in s.liveliness().get(f"{keys.prefix}/alive/*") if r.ok}:
            assert time.monotonic() < deadline and not launcher.poll(), launcher.events
            time.sleep(0.05)
        auth = RunAuth.from_file(folder / "run.secret")
        targets = [keys.uplink, keys.cloud, keys.truth, keys.link, keys.twin, keys.control("start")]
        sent = {key: 0 for key in targets}
        for i in range(N):  # no attachment, the run's id with a random tag, a cut one, in turn
            key, payload = targets[i % len(targets)], encode(UplinkSample(cfg.plant_id, i, i * 0.01, 0.0, 0.1, 1))
            att = (None, auth.run + os.urandom(16), os.urandom(7))[i % 3]
            s.put(key, payload, attachment=att, congestion_control=zenoh.CongestionControl.BLOCK)
            sent[key] += 1
        for _ in range(M):  # the run's MAC on what no service sends
            s.put(keys.cloud, b"{not json", attachment=auth.tag(keys.cloud, b"{not json"),
                  congestion_control=zenoh.CongestionControl.BLOCK)
        launcher.start("plant", argv["plant"])
        codes = launcher.wait(120)
    finally:
        s.close()
        launcher.stop()
    assert set(codes.values()) == {0}, codes
    data = read_log(str(log))
    summary = json.loads(data.metadata["summary"]["json"])
    control = sent[keys.control("start")]
    want = {"evaluator": {"bad-mac": N, "malformed": M}, "proxy": {"bad-mac": sent[keys.uplink] + control},
            "twin": {"bad-mac": sent[keys.cloud] + control, "malformed": M}}
    assert summary["rejected"] == {"total": sum(sum(c.values()) for c in want.values()), "by_service": want}
    assert from_log(o for _, _, o in data.messages("/rejected")) == summary["rejected"]  # the records add up
    assert data.counts["/rejected"] < 40  # a flood is a handful of reports
    assert summary["complete"] and summary["samples"] == cfg.n_samples


def test_the_runs_id_is_its_secrets_and_a_service_given_another_refuses_before_it_starts(tmp_path):
    """One run, one id: ``up`` names its run by its secret (run_id_for), the log records it, and a service given a
    ``--run-id`` that is not its secret's refuses in one line."""
    from twinsync.logs.run_log import load_run
    from twinsync.wire.run_start import run_id_for

    secret = write_secret(tmp_path / "run.secret")
    assert run_id_for(read_secret(secret)) == RunAuth.from_file(secret).run_id[:12]
    r = subprocess.run([sys.executable, "-m", "twinsync.services.single.plant", "--listen", "tcp/127.0.0.1:0",
                        "--secret", str(secret), "--run-id", "0" * 12], capture_output=True, text=True, timeout=60)
    one_line_error(r, "plant: error: --run-id 000000000000 is not the run of --secret")
    log = tmp_path / "run.mcap"
    r = twinsync("up", "--clock", "lockstep", "--duration", "1", "--log", str(log))
    assert r.returncode == 0, r.stderr[-2000:]
    said = re.search(r"up: run ([0-9a-f]{12}):", r.stderr + r.stdout)
    assert said and load_run(log).log.metadata["run_id"]["run_id"] == said.group(1)
