"""The secure deployment (twinsync.transport.deploy, ``twinsync up --deploy secure``): one router, every service its
client over mutual TLS with a certificate per role, access control by role. Real router, real certificates
(deploy/make-certs.sh), real processes."""

from __future__ import annotations

import importlib.util
import io
import json
import re
import shutil
import subprocess
import sys
import time
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

import numpy as np
import pytest
import zenoh

from tests.system import (
    SERVICES,
    argv_for,
    evaluator_json,
    in_fresh_namespace,
    secure_flags,
    secure_sessions,
    start_router,
    twinsync,
)
from twinsync.config import OpcuaEdgeConfig, RunConfig, load_config
from twinsync.errors import MissingServices
from twinsync.logs.run_log import load_run
from twinsync.scoring.result import to_json
from twinsync.services.cli import main as cli
from twinsync.services.runtime.launcher import Launcher
from twinsync.studies.experiment import run_experiment
from twinsync.transport.deploy import PUTS, TOKENS, access_control, client_config, write_configs
from twinsync.transport.zenoh_session import free_ports, wait_for
from twinsync.wire.messages import Control, Keys, TruthSample, encode

MAKE_CERTS = "deploy/make-certs.sh"


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed (deploy/make-certs.sh needs it)")
    d = tmp_path_factory.mktemp("certs")
    subprocess.run(["bash", MAKE_CERTS, str(d)], check=True, capture_output=True)
    return d


def test_each_role_may_put_only_its_own_keys():
    keys = Keys("ns", "p0")
    acl = access_control(keys)
    assert acl["default_permission"] == "deny"
    puts = {r["id"]: r["key_exprs"] for r in acl["rules"] if r["id"].startswith("put-")}
    assert puts["put-twin"] == ["ns/p0/twin", "ns/p0/batch/twin", "ns/p0/rejected/twin"]
    assert puts["put-evaluator"] == ["ns/p0/control/done", "ns/p0/credit"]
    assert "ns/p0/control/done" not in puts["put-plant"] and "put-operator" not in puts
    every_put = [r for r in acl["rules"] if "put" in r["messages"] and "ingress" in r["flows"]]
    assert all(r["id"].startswith("put-") for r in every_put)  # nothing else lets a client put
    assert set(PUTS) == {p["subjects"][0].removeprefix("subject-") for p in acl["policies"]}


def test_each_role_may_declare_only_its_own_liveliness_token():
    acl = access_control(Keys("ns", "p0"))
    ids = {p["subjects"][0].removeprefix("subject-"): p["rules"] for p in acl["policies"]}
    declare = {role: sorted(k for r in acl["rules"] if r["id"] in ids[role] and "liveliness_token" in r["messages"]
                            and "ingress" in r["flows"] for k in r["key_exprs"]) for role in PUTS}
    assert declare == {role: sorted(f"ns/p0/{k}" for k in TOKENS[role]) for role in PUTS}
    assert declare["twin"] == ["ns/p0/alive/twin"] and declare["replay"] == ["ns/p0/alive/plant", "ns/p0/alive/proxy"]
    assert declare["operator"] == []


def test_the_router_refuses_a_liveliness_token_of_another_role(tmp_path, certs):
    """The twin's certificate declares the evaluator's token (and one beside it): the router drops both, so a
    service waiting for the evaluator does not see it; the twin's own token and the replay's as the plant are seen."""
    cfg = in_fresh_namespace(RunConfig())
    keys = Keys(cfg.namespace, cfg.plant_id)
    with secure_sessions(certs, tmp_path, cfg.namespace, cfg.plant_id, ("twin", "replay", "plant")) as sessions:
        twin, replay = sessions["twin"].liveliness(), sessions["replay"].liveliness()
        tokens = [twin.declare_token(keys.alive("evaluator")), twin.declare_token(keys.alive("evaluatorEVIL")),
                  twin.declare_token(keys.alive("twin")), replay.declare_token(keys.alive("plant"))]
        assert wait_for(sessions["plant"], keys, {"twin", "plant"}, 20.0) >= {"twin", "plant"}
        with pytest.raises(MissingServices) as exc:
            wait_for(sessions["plant"], keys, {"evaluator"}, 1.0)
        assert exc.value.missing == {"evaluator"}
        want, seen, deadline = {keys.alive("twin"), keys.alive("plant")}, set(), time.monotonic() + 20.0
        while not seen >= want and time.monotonic() < deadline:  # a get may time out on a busy host: again
            seen = {str(r.ok.key_expr) for r in sessions["plant"].liveliness().get(keys.alive_all, timeout=2.0)
                    if r.ok is not None}
        assert seen == want, seen
        del tokens


def test_make_certs_writes_the_run_secret_beside_the_certificates(certs):
    from twinsync.wire.auth import RunAuth

    assert (certs / "run.secret").stat().st_mode & 0o777 == 0o600
    assert len(RunAuth.from_file(certs / "run.secret").run_id) == 16


def test_up_deploy_secure_is_bit_identical_to_the_in_process_run(tmp_path, model_file, model_seed0, certs):
    log = tmp_path / "run.mcap"
    r = twinsync("up", "--deploy", "secure", "--certs", str(certs), "--clock", "lockstep", "--duration", "5",
                 "--model", str(model_file), "--log", str(log), "--json")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "mutual TLS" in r.stderr
    ref = run_experiment(RunConfig().with_overrides({"scenario.duration_s": 5.0}), model_seed0, ("kalman",))
    assert json.loads(r.stdout)["architectures"] == to_json(ref.metrics)
    assert np.array_equal(load_run(log).y_twin, ref.runs["kalman"].y_twin)


def test_a_wrong_role_cannot_spoof_and_no_certificate_cannot_connect(tmp_path, model_file, model_seed0, certs):
    # a sample a message, no run-ahead: the run is still going while the operator reads and the rogue puts
    cfg = in_fresh_namespace(RunConfig(clock="lockstep", seed=3).with_overrides(
        {"scenario.duration_s": 40.0, "lockstep.batch": 1, "lockstep.window": 1}))
    keys = Keys(cfg.namespace, cfg.plant_id)
    endpoint = f"tls/localhost:{free_ports(1)[0]}"
    flags = secure_flags(certs, tmp_path, endpoint, cfg)
    nocert = client_config(certs, "twin", endpoint)
    for k in ("connect_private_key", "connect_certificate"):
        del nocert["transport"]["link"]["tls"][k]
    (tmp_path / "nocert.json5").write_text(json.dumps(nocert))
    log = tmp_path / "run.mcap"
    launcher = Launcher(colour=False)
    try:
        start_router(launcher, tmp_path / "router.json5")
        deadline = time.monotonic() + 30
        # no certificate: the service cannot connect, says so in one line, exit 2
        r = subprocess.run([sys.executable, "-m", "twinsync.services.single.plant", "--zenoh-config",
                            str(tmp_path / "nocert.json5"), "--namespace", cfg.namespace, "--insecure"],
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "cannot open" in r.stderr, r.stderr
        # a certificate of another CA: the router refuses the handshake; likewise one line, exit 2
        other = tmp_path / "other-ca"
        subprocess.run(["bash", MAKE_CERTS, str(other)], check=True, capture_output=True)
        (tmp_path / "other.json5").write_text(json.dumps(client_config(other, "plant", endpoint)))
        r = subprocess.run([sys.executable, "-m", "twinsync.services.single.plant", "--zenoh-config",
                            str(tmp_path / "other.json5"), "--namespace", cfg.namespace, "--insecure"],
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "cannot open" in r.stderr, r.stderr
        for name in SERVICES:
            launcher.start(name, argv_for(name, cfg, model=model_file, log=log, mesh=flags))
        while not any(re.match(r"progress samples [1-9]", ln) for ln in launcher.children["evaluator"].lines):
            assert time.monotonic() < deadline + 60, "the run did not start"
            time.sleep(0.02)
        # the operator may read the link through the router
        out, err = io.StringIO(), io.StringIO()
        with redirect_stdout(out), redirect_stderr(err):
            code = cli.main(["net", "get", "--zenoh-config", str(tmp_path / "operator.json5"), "--connect",
                             endpoint, "--namespace", cfg.namespace, "--secret", str(tmp_path / "run.secret")])
        assert code == 0 and "from sample 0" in out.getvalue(), err.getvalue()
        # a valid certificate of the wrong role (the twin's) puts on the plant's and the evaluator's keys
        rogue = zenoh.open(zenoh.Config.from_file(str(tmp_path / "twin.json5")))
        try:
            for k in range(cfg.n_samples):
                rogue.put(keys.truth, encode(TruthSample(cfg.plant_id, k, k * 0.01, 0.0, 0.0, 0.0, 0.0, 0.0, False)))
            rogue.put(keys.control("done"), encode(Control(cfg.plant_id, "done", {})))
            rogue.put(keys.control("start"), encode(Control(cfg.plant_id, "start", {"n": 3})))
            time.sleep(1.0)  # let the puts leave before the session closes
        finally:
            rogue.close()
        codes = {n: launcher.children[n].proc.wait(timeout=120) for n in SERVICES}
    finally:
        launcher.stop()
    assert set(codes.values()) == {0}, codes
    ref = run_experiment(cfg, model_seed0, ("kalman",))
    run = load_run(log)
    assert run.expected == cfg.n_samples and not run.partial  # the spoofed done and start changed nothing
    assert np.array_equal(run.r, ref.trace.r) and np.array_equal(run.y_twin, ref.runs["kalman"].y_twin)
    assert evaluator_json(launcher)["architectures"] == to_json(ref.metrics)  # byte for byte: the same numbers


@pytest.mark.parametrize("problem", ["another role's certificate", "a missing deploy file", "a router that is down"])
def test_a_bad_secure_set_up_is_one_line_and_exit_2_at_start_up(tmp_path, certs, problem):
    port = free_ports(1)[0]  # nothing listens there
    config = tmp_path / "plant.json5"
    role = "twin" if problem == "another role's certificate" else "plant"
    if problem != "a missing deploy file":
        config.write_text(json.dumps(client_config(certs, role, f"tls/localhost:{port}")))
    r = subprocess.run([sys.executable, "-m", "twinsync.services.single.plant", "--zenoh-config", str(config),
                        "--insecure"], capture_output=True, text=True, timeout=60)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and lines[0].startswith("plant: error: "), r.stderr
    expected = {"another role's certificate": "is for the role 'twin', not 'plant'",
                "a missing deploy file": f"{config} does not exist", "a router that is down": "cannot open"}
    assert expected[problem] in lines[0]


def test_the_compose_file_and_the_units_name_real_things(tmp_path):
    """No Docker daemon here: the compose file is checked for what `docker compose config` would need -- every
    service's command is a real module with its configuration files, the image builds from the Dockerfile."""
    import yaml

    from twinsync.transport.deploy import write_configs

    compose = yaml.safe_load(open("deploy/compose.yaml"))
    services = compose["services"]
    assert set(services) == {"router", "edge", *SERVICES}
    written = {p.name for p in write_configs("/certs", tmp_path, connect="tls/router:7447", listen="tls/0.0.0.0:7447")}
    for name, svc in services.items():
        cmd = svc["command"]
        module = {"router": "runtime.router", "edge": "edge.opcua"}.get(name, f"single.{name}")
        assert cmd[:3] == ["python", "-m", f"twinsync.services.{module}"]
        assert cmd[cmd.index("--zenoh-config") + 1].removeprefix("/zenoh/") in written
        if "--config" in cmd:
            assert (Path("configs" if name != "edge" else "deploy") / Path(cmd[cmd.index("--config") + 1]).name
                    ).is_file()
        assert svc["image"] == "twinsync:latest" and svc["restart"] == "on-failure"
        if name != "router":  # the run secret beside the certificates (make-certs.sh writes it)
            assert cmd[cmd.index("--secret") + 1] == "/certs/run.secret"
    assert Path("deploy/Dockerfile").is_file() and "pip install" in Path("deploy/Dockerfile").read_text()
    router = json.loads((tmp_path / "router.json5").read_text())
    assert router["listen"]["endpoints"] == ["tls/0.0.0.0:7447"]
    assert router["transport"]["link"]["tls"]["root_ca_certificate"] == "/certs/ca.pem"
    unit = Path("deploy/systemd/twinsync@.service").read_text()
    assert "Restart=on-failure" in unit and "-m twinsync.services.single.%i " in unit
    assert "--secret /etc/twinsync/run.secret" in unit
    # the edge: the plant's role (its Zenoh configuration), Basic256Sha256 with deploy init's opcua/ certificates
    edge, opcua = services["edge"], load_config("deploy/edge.toml").edge.opcua
    assert "/zenoh/plant.json5" in edge["command"] and "./opcua:/opcua:ro" in edge["volumes"]
    assert opcua.security == "Basic256Sha256" and opcua.certificate == "/opcua/edge.der"
    drop_in = _unit_keys(Path("deploy/systemd/twinsync@edge.service.d/edge.conf"))
    assert drop_in["ExecStart"][0] == "" and drop_in["BindReadOnlyPaths"] == ["/etc/twinsync/opcua:/opcua"]
    assert "-m twinsync.services.edge.opcua --zenoh-config /etc/twinsync/plant.json5" in drop_in["ExecStart"][1]


def test_the_committed_zenoh_configurations_are_what_write_configs_writes(tmp_path):
    """deploy/zenoh/ (compose mounts it at /zenoh): the router's and every role's, the certificates at /certs."""
    written = write_configs("/certs", tmp_path, connect="tls/router:7447", listen="tls/0.0.0.0:7447")
    assert sorted(p.name for p in Path("deploy/zenoh").iterdir()) == sorted(p.name for p in written)
    for path in written:
        assert (Path("deploy/zenoh") / path.name).read_text() == path.read_text(), path.name


def test_the_image_runs_as_a_user_with_a_healthcheck_and_leaves_secrets_out():
    ignored = Path(".dockerignore").read_text().split()
    for entry in (".venv", ".git", "runs/", "deploy/certs/", "deploy/opcua/", "*.key", "*-key.pem", "__pycache__",
                  ".pytest_cache", "out/", "model.json"):
        assert entry in ignored, entry
    lines = [ln.split(maxsplit=1) for ln in Path("deploy/Dockerfile").read_text().splitlines()
             if ln.strip() and not ln.startswith(("#", " "))]
    user = [rest for word, rest in lines if word == "USER"]
    assert user and user[-1].split(":")[0] not in ("root", "0"), user
    assert any(word == "HEALTHCHECK" for word, _ in lines)


def test_compose_starts_each_service_after_a_healthy_router_and_names_each_run_its_own_log():
    import yaml

    compose = yaml.safe_load(open("deploy/compose.yaml"))
    services = compose["services"]
    for name, svc in services.items():
        assert svc["healthcheck"]["test"][0] == "CMD", name
        assert svc["user"].startswith("${TWINSYNC_UID"), name
        if name != "router":
            assert svc["depends_on"]["router"] == {"condition": "service_healthy"}, name
    assert "depends_on" not in services["router"] and "7447" in " ".join(services["router"]["healthcheck"]["test"])
    assert {k: v["condition"] for k, v in services["plant"]["depends_on"].items()} == {
        "router": "service_healthy", "evaluator": "service_started", "twin": "service_started",
        "proxy": "service_started"}
    assert "--log" not in services["evaluator"]["command"]  # the default: a new file per run, never an existing one
    if shutil.which("docker") and subprocess.run(["docker", "compose", "version"], capture_output=True).returncode == 0:
        r = subprocess.run(["docker", "compose", "-f", "deploy/compose.yaml", "config", "--quiet"],
                           capture_output=True, text=True)
        assert r.returncode == 0, r.stderr


def _unit_keys(path: Path) -> dict[str, list[str]]:
    keys: dict[str, list[str]] = {}
    for line in path.read_text().splitlines():
        if "=" in line and not line.startswith(("#", "[")):
            key, value = line.split("=", 1)
            keys.setdefault(key, []).append(value)
    return keys


def test_the_systemd_unit_creates_its_user_is_hardened_and_allows_the_realtime_settings(tmp_path):
    unit = Path("deploy/systemd/twinsync@.service")
    keys = _unit_keys(unit)
    sysusers = [ln.split() for ln in Path("deploy/systemd/twinsync.sysusers").read_text().splitlines()
                if ln.strip() and not ln.startswith("#")]
    assert [(f[0], f[1]) for f in sysusers] == [("u", "twinsync")] and keys["User"] == ["twinsync"]
    assert keys["StateDirectory"] == ["twinsync"] and keys["WorkingDirectory"] == ["/var/lib/twinsync"]
    assert keys["ReadWritePaths"] == ["/var/lib/twinsync"]
    for key, value in (("NoNewPrivileges", "yes"), ("ProtectSystem", "strict"), ("ProtectHome", "yes"),
                       ("PrivateTmp", "yes"), ("RestrictRealtime", "no")):
        assert keys[key] == [value], key
    assert keys["LimitRTPRIO"] == ["99"] and keys["LimitMEMLOCK"] == ["infinity"]  # [realtime]: SCHED_FIFO, mlockall
    if shutil.which("systemd-analyze"):
        shutil.copy(unit, tmp_path / unit.name)
        r = subprocess.run(["systemd-analyze", "verify", str(tmp_path / "twinsync@plant.service")],
                           capture_output=True, text=True)
        assert r.returncode == 0 and unit.name not in r.stderr, r.stderr  # no unknown key, no bad value


def test_deploy_init_writes_the_certificates_the_secret_and_the_configs_with_the_ca_key_apart(tmp_path):
    from twinsync.wire.auth import RunAuth

    out = tmp_path / "dep"
    r = twinsync("deploy", "init", str(out), "--host", "router", "--namespace", "plantA")
    assert r.returncode == 0, r.stderr
    certs, ca_dir, zen = out / "certs", out / "ca", out / "zenoh"
    roles = {"router", "plant", "proxy", "twin", "evaluator", "replay", "operator"}
    assert {p.stem for p in certs.glob("*.pem")} == roles | {"ca"} and {p.stem for p in certs.glob("*.key")} == roles
    assert not (certs / "ca.key").exists() and (ca_dir / "ca.key").is_file()  # the CA key apart: no service mounts it
    assert ca_dir.stat().st_mode & 0o777 == 0o700
    assert all(p.stat().st_mode & 0o777 == 0o600 for p in certs.glob("*.key"))
    RunAuth.from_file(certs / "run.secret")  # a usable run secret beside the certificates
    assert {p.stem for p in zen.glob("*.json5")} == roles
    assert "/certs/router.pem" in (zen / "router.json5").read_text() and "plantA" in (zen / "router.json5").read_text()
    if importlib.util.find_spec("asyncua") is not None:  # the OPC UA server's and edge's certificates, keys 0600
        opcua = out / "opcua"
        assert {p.name for p in opcua.iterdir()} == {"plant-opcua.der", "plant-opcua-key.pem", "edge.der",
                                                      "edge-key.pem"}
        assert all(p.stat().st_mode & 0o777 == 0o600 for p in opcua.glob("*-key.pem"))
    again = twinsync("deploy", "init", str(out))
    assert again.returncode == 2 and "never written into" in again.stderr and len(again.stderr.splitlines()) == 1


def test_up_deploy_secure_serves_the_plant_over_opc_ua_sign_and_encrypt_only(tmp_path, model_file, certs):
    """``up --deploy secure --plant-opcua``: the server (as the plant's Zenoh role, under the router's access control)
    serves with Basic256Sha256 sign-and-encrypt only: the edge's certificate reads y (the run's last, once ended);
    an untrusted one is refused; no OPC UA security under --deploy secure is refused in one line."""
    import asyncio
    import socket

    pytest.importorskip("asyncua")
    from twinsync.errors import BadInput
    from twinsync.services.edge.opcua import connect
    from twinsync.services.edge.ua import make_certificate

    port, log, opcua = free_ports(1)[0], tmp_path / "run.mcap", tmp_path
    endpoint = f"opc.tcp://127.0.0.1:{port}/twinsync/"
    err = io.StringIO()
    with redirect_stderr(err):
        assert cli.main(["up", "--deploy", "secure", "--plant-opcua", endpoint, "--model", str(model_file)]) == 2
    assert "secure end to end" in err.getvalue() and len(err.getvalue().strip().splitlines()) == 1, err.getvalue()
    for role in ("plant-opcua", "edge"):  # as `twinsync deploy init` writes them in opcua/
        make_certificate(opcua, role, ["127.0.0.1"])
    keys = {"endpoint": endpoint, "security": "Basic256Sha256", "server_certificate": str(opcua / "plant-opcua.der")}
    edge = OpcuaEdgeConfig(**keys, certificate=str(opcua / "edge.der"), private_key=str(opcua / "edge-key.pem"))
    # a valid certificate the server does not trust (it trusts edge.der alone): its own
    stranger = OpcuaEdgeConfig(**keys, certificate=keys["server_certificate"],
                               private_key=str(opcua / "plant-opcua-key.pem"), timeout_s=1.0)
    # (real time, 3 s: the two connections and the reads fit in the run and the server's 2 s after it on a busy host)

    async def watch() -> tuple[float, str]:
        client = await connect(edge)
        try:
            with pytest.raises(BadInput, match="edge.opcua.certificate: .*BadCertificateUntrusted"):
                await connect(stranger)
            state = client.get_node("ns=2;s=twinsync.state")
            while await state.read_value() != "ended":
                await asyncio.sleep(0.05)
            return await client.get_node("ns=2;s=twinsync.y").read_value(), client.security_policy.URI
        finally:
            await client.disconnect()

    up = subprocess.Popen([sys.executable, "-m", "twinsync.services.cli.main", "up", "--deploy", "secure", "--certs",
                           str(certs), "--opcua-certs", str(opcua), "--plant-opcua", endpoint, "--clock", "realtime",
                           "--duration", "3", "--model", str(model_file), "--log", str(log)], stdout=subprocess.PIPE,
                          stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while True:  # until the server listens
            try:
                socket.create_connection(("127.0.0.1", port), 1.0).close()
                break
            except OSError:
                assert up.poll() is None and time.monotonic() < deadline, up.communicate()
                time.sleep(0.05)
        y, policy = asyncio.run(watch())
        out, err = up.communicate(timeout=60)
    finally:
        up.kill()
    assert up.returncode == 0 and "mutual TLS" in err, (out, err)
    assert policy.endswith("#Basic256Sha256")
    assert y == load_run(log).y[-1]  # the run's last sample, read over the encrypted channel
