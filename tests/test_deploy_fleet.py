"""A fleet's secure deployment (``twinsync up --fleet N --deploy secure``,
twinsync.transport.deploy.fleet_access_control): the
fleet's keys by role as a pure function, a real router with real certificates refusing what a role does not own (a
put, a liveliness token, a queryable), and a sharded fleet with a twin process joining mid-run under the router:
the hand-over works under the access control and every plant's numbers are its in-process run's."""

from __future__ import annotations

import queue
import shutil
import subprocess
import time
import uuid

import pytest

from tests.system import fleet_metrics, secure_sessions, start_router
from twinsync.config import RunConfig
from twinsync.fleet.spec import FLEET_ID, fleet_of_size
from twinsync.scoring.result import to_json
from twinsync.services.runtime.launcher import Launcher
from twinsync.transport.deploy import FLEET_PUTS, access_control, write_configs
from twinsync.transport.zenoh_session import free_ports
from twinsync.wire.messages import Keys


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed (deploy/make-certs.sh needs it)")
    d = tmp_path_factory.mktemp("certs")
    subprocess.run(["bash", "deploy/make-certs.sh", str(d)], check=True, capture_output=True)
    return d


def _allowed(acl: dict, role: str, message: str, flow: str = "ingress") -> list[str]:
    ids = next(p["rules"] for p in acl["policies"] if p["subjects"] == [f"subject-{role}"])
    return sorted(k for r in acl["rules"] if r["id"] in ids and message in r["messages"] and flow in r["flows"]
                  for k in r["key_exprs"])


def test_a_fleets_roles_may_put_declare_and_serve_only_their_own_keys():
    acl = access_control(Keys("ns", FLEET_ID), "fleet")
    assert acl["default_permission"] == "deny"
    assert _allowed(acl, "proxy", "put") == ["ns/fleet/cloud", "ns/fleet/cloud/*", "ns/fleet/link",
                                             "ns/fleet/rejected/proxy"]
    assert _allowed(acl, "twin", "put") == ["ns/fleet/rejected/twin", "ns/fleet/twin", "ns/fleet/twin/*"]
    assert _allowed(acl, "evaluator", "put") == ["ns/fleet/control/done"]
    assert _allowed(acl, "operator", "put") == [] and _allowed(acl, "plant", "declare_queryable") == []
    # the shard liveliness tokens and the hand-over: the twin processes' alone
    assert _allowed(acl, "twin", "liveliness_token") == ["ns/fleet/alive/twin", "ns/fleet/alive/twin-$*",
                                                         "ns/fleet/twins/*"]
    assert _allowed(acl, "proxy", "liveliness_token") == ["ns/fleet/alive/proxy"]
    for role in FLEET_PUTS:
        serve, ask = _allowed(acl, role, "declare_queryable"), _allowed(acl, role, "query")
        assert (serve, ask) == ((["ns/fleet/shard/**"],) * 2 if role == "twin" else ([], [])), role
        assert _allowed(acl, role, "put", "egress") == ["ns/**"]  # everyone receives
    assert "subject-replay" not in {s["id"] for s in acl["subjects"]}  # no replay of a fleet: refused everything


def test_the_router_refuses_a_fleet_put_token_or_queryable_of_another_role(tmp_path, certs):
    ns = f"t{uuid.uuid4().hex[:10]}"
    with secure_sessions(certs, tmp_path, ns, FLEET_ID, ("evaluator", "twin", "proxy"), "fleet") as sessions:
        ev, twin, proxy = sessions["evaluator"], sessions["twin"], sessions["proxy"]
        got: queue.Queue = queue.Queue()
        sub = ev.declare_subscriber(f"{ns}/fleet/**", lambda s: got.put(str(s.key_expr)))  # noqa: F841
        tokens = [proxy.liveliness().declare_token(f"{ns}/fleet/twins/rogue"),  # a worker that would never serve
                  twin.liveliness().declare_token(f"{ns}/fleet/twins/t0")]
        queryables = [proxy.declare_queryable(f"{ns}/fleet/shard/rogue/*", lambda q: q.reply(q.key_expr, b"rogue")),
                      twin.declare_queryable(f"{ns}/fleet/shard/t0/*", lambda q: q.reply(q.key_expr, b"t0"))]
        time.sleep(0.5)  # let the subscription reach the router
        proxy.put(f"{ns}/fleet/truth", b"spoofed")  # the plant's
        twin.put(f"{ns}/fleet/cloud/0", b"spoofed")  # the proxy's
        proxy.put(f"{ns}/fleet/control/done", b"spoofed")  # the evaluator's
        # then each its own: once these arrive, what each session sent before them went through the router
        proxy.put(f"{ns}/fleet/cloud/0", b"own")
        twin.put(f"{ns}/fleet/twin/0", b"own")
        seen: list[str] = []
        deadline = time.monotonic() + 20
        while not {f"{ns}/fleet/cloud/0", f"{ns}/fleet/twin/0"} <= set(seen):
            assert time.monotonic() < deadline, seen
            try:
                seen.append(got.get(timeout=0.1))
            except queue.Empty:
                pass
        assert seen.count(f"{ns}/fleet/cloud/0") == 1 and f"{ns}/fleet/truth" not in seen, seen
        assert f"{ns}/fleet/control/done" not in seen, seen
        live = {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in
                twin.liveliness().get(f"{ns}/fleet/twins/*", timeout=2.0) if r.ok is not None}
        assert live == {"t0"}  # the proxy's shard token was refused
        replies = [r.ok.payload.to_bytes() for r in twin.get(f"{ns}/fleet/shard/*/0", timeout=2.0)
                   if r.ok is not None]
        assert replies == [b"t0"]  # the proxy's hand-over queryable was refused
        del tokens, queryables


def test_a_secure_sharded_fleet_hands_a_bucket_over_under_the_router(tmp_path, model_file, model_seed0, certs):
    from twinsync.services.cli.commands.fleet import fleet_commands, log_summary, service_names
    from twinsync.studies.experiment import run_experiment

    base = RunConfig(seed=5, clock="lockstep", namespace=f"t{uuid.uuid4().hex[:10]}").with_overrides(
        {"scenario.duration_s": 3.0})
    fleet = fleet_of_size(base, 4).sharded(4, 2)
    n = base.n_samples
    endpoint = f"tls/localhost:{free_ports(1)[0]}"
    write_configs(certs, tmp_path, connect=endpoint, listen=endpoint, namespace=base.namespace, plant=FLEET_ID,
                  layout="fleet")
    names = service_names(fleet, 1)
    mesh = {s: ["--zenoh-config", str(tmp_path / f"{s.split('-')[0]}.json5")] for s in names}
    log = tmp_path / "fleet.mcap"
    cmds = fleet_commands(fleet=fleet, folder=tmp_path, model=model_file, log=log, mesh=mesh, ready_timeout=20,
                          join_after=(None,), stall_timeout=3)
    cmds["twin-j0"] += ["--join-from", str(n // 2)]
    launcher = Launcher(colour=False)
    try:
        start_router(launcher, tmp_path / "router.json5")
        plant = cmds.pop("plant")
        for name, argv in cmds.items():
            launcher.start(name, argv)
        deadline = time.monotonic() + 60  # the plant once the newcomer has subscribed
        while not any("joining" in ln for ln in launcher.children["twin-j0"].lines):
            assert time.monotonic() < deadline, "".join(launcher.children["twin-j0"].lines)
            time.sleep(0.05)
        launcher.start("plant", plant)
        refs = [run_experiment(cfg, model_seed0, ("kalman",)) for cfg in fleet.configs()]  # while the fleet runs
        codes = {s: launcher.children[s].proc.wait(timeout=120) for s in names}
    finally:
        launcher.stop()
    assert set(codes.values()) == {0}, (codes, "".join(launcher.children["evaluator"].lines)[-2000:])
    result = log_summary(log)
    shard = result["shard"]
    assert result["fleet"]["complete"] and shard["duplicates"] == 0 and shard["missing_bucket_ticks"] == 0, shard
    assert any(rec["served"][-1][0] == "j0" for rec in shard["per_bucket"].values()), shard  # handed over
    for cfg, ref in zip(fleet.configs(), refs, strict=True):
        assert result["plants"][cfg.plant_id]["architectures"] == fleet_metrics(to_json(ref.metrics)), cfg.plant_id


@pytest.mark.parametrize(("args", "needle"), [
    (["--deploy", "secure", "--certs", "no-such-dir"], "lacks ca.pem"),
    (["--certs", "no-such-dir"], "--certs is for --deploy secure"),
    (["--live", "0", "--live-plants", "p9"], "--live-plants: p9 not in the fleet"),
])
def test_a_bad_secure_or_live_fleet_is_one_line_and_exit_2_before_anything_starts(args, needle):
    import io
    from contextlib import redirect_stderr, redirect_stdout

    from twinsync.services.cli import main as cli

    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        code = cli.main(["up", "--fleet", "4", "--clock", "lockstep", *args])
    lines = err.getvalue().strip().splitlines()
    assert code == 2 and len(lines) == 1 and needle in lines[0] and not out.getvalue(), err.getvalue()
