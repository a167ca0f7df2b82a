"""The live view: the evaluator serves the run's channels on a Foxglove WebSocket server; real clients under
either subprotocol (a Python ``websockets`` client, and the reference ``@foxglove/ws-protocol`` FoxgloveClient
under node) see every channel advertised with its JSON Schema and receive the messages of a real lockstep run as the
MCAP file has them, a late one the run's start, configuration and /net too; ``--live`` is checked before launch."""

from __future__ import annotations

import json
import re
import socket
import struct
import subprocess
import time

import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from tests.node import INTEROP, NODE
from tests.system import SERVICES, argv_for, in_fresh_namespace, one_line_error, twinsync
from twinsync.config import RunConfig
from twinsync.logs.run_log import load_run
from twinsync.services.runtime.launcher import Launcher, mesh_flags
from twinsync.services.runtime.live_view import SUBPROTOCOLS, LiveView, check_address, parse_address
from twinsync.wire.messages import TwinSample, decode, json_schema

TOPICS = {"/plant/truth", "/plant/uplink", "/link", "/cloud", "/twin", "/error", "/control", "/net"}


def test_live_addresses():
    assert parse_address("8765") == ("127.0.0.1", 8765) and parse_address("0.0.0.0:0") == ("0.0.0.0", 0)
    for bad in ("x", "70000", ":80"):
        with pytest.raises(ValueError, match="--live"):
            parse_address(bad)
    with socket.create_server(("127.0.0.1", 0)) as busy:
        port = busy.getsockname()[1]
        with pytest.raises(ValueError, match=f"--live {port}: cannot listen on 127.0.0.1:{port}"):
            check_address(str(port))
    with pytest.raises(ValueError, match=r"unknown host 'no\.\.such' \(not a host name\)"):  # (no DNS asked)
        check_address("no..such:8765")
    assert check_address(str(port)) == ("127.0.0.1", port)  # free again


@pytest.mark.parametrize("live", ["busy", "no..such:8765", "127.0.0.1:99999"])
def test_up_live_is_checked_before_anything_starts(tmp_path, live):
    with socket.create_server(("127.0.0.1", 0)) as busy:
        port = str(busy.getsockname()[1])
        r = twinsync("up", "--clock", "lockstep", "--live", port if live == "busy" else live, cwd=tmp_path)
    one_line_error(r, "--live", port if live == "busy" else live)
    assert "plant|" not in r.stdout + r.stderr and not (tmp_path / "runs").exists()  # nothing made or started


def test_live_wait_is_the_evaluators_and_the_others_wait_for_it_longer(tmp_path):
    from twinsync.services.runtime.launcher import service_commands

    cmds = service_commands(config=tmp_path / "run.toml", model=tmp_path / "m.json", log=tmp_path / "x.mcap",
                            live="0", live_wait=5.0, insecure=True)
    flag = {s: argv[argv.index("--ready-timeout") + 1] for s, argv in cmds.items()}
    assert flag == dict.fromkeys(SERVICES, "35.0") and "--live-wait" in cmds["evaluator"]
    assert not any("--live-wait" in argv for s, argv in cmds.items() if s != "evaluator")


START = {"type": "control", "plant": "p0", "kind": "start", "body": {"n": 3, "config": {"seed": 7}}}


def _early_run(view: LiveView) -> None:
    """What a run logs before a late viewer comes: its start (with its configuration), /net once, some twin
    samples."""
    view.log("/control", "Control", {}, json.dumps(START).encode(), 0)
    view.log("/net", "NetChange", {}, b'{"k": 0, "label": "start"}', 0)
    for k in range(3):
        view.log("/twin", "TwinSample", {}, json.dumps({"k": k}).encode(), k * 10_000_000)


def _wait_subscribed(view: LiveView, n: int) -> None:
    deadline = time.monotonic() + 10
    while view.subscriptions < n:
        assert time.monotonic() < deadline, f"{view.subscriptions} of {n} subscriptions"
        time.sleep(0.01)


@pytest.mark.parametrize("subprotocol", SUBPROTOCOLS)
def test_a_late_viewer_gets_the_start_its_configuration_and_net_with_either_subprotocol(subprotocol):
    view = LiveView(port=0, topics=[(t, "S", {"type": "object"}) for t in ("/control", "/twin", "/net")])
    _early_run(view)
    got: dict[str, list] = {}
    with connect(view.url, subprotocols=[subprotocol], open_timeout=10) as ws:
        assert ws.subprotocol == subprotocol and json.loads(ws.recv(timeout=10))["op"] == "serverInfo"
        channels = {c["id"]: c["topic"] for c in json.loads(ws.recv(timeout=10))["channels"]}
        ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 10 + c, "channelId": c} for c in channels]}))
        _wait_subscribed(view, 3)
        with pytest.raises(Exception, match="400"):  # no Foxglove subprotocol offered: refused
            connect(view.url, subprotocols=["chat"], open_timeout=5)
        view.log("/twin", "TwinSample", {}, b'{"k": 3}', 30_000_000)
        view.close()
        with pytest.raises(ConnectionClosed):
            while True:
                frame = ws.recv(timeout=10)
                sid, t = struct.unpack_from("<IQ", frame, 1)
                got.setdefault(channels[sid - 10], []).append((t, json.loads(frame[13:])))
    assert got == {"/control": [(0, START)], "/net": [(0, {"k": 0, "label": "start"})],
                   "/twin": [(30_000_000, {"k": 3})]}
    assert (ws.close_code, ws.close_reason) == (1000, "the run ended")


def test_foxglove_reference_client_watches_a_run_it_joined_late(node_modules):
    """``@foxglove/ws-protocol``'s FoxgloveClient (``foxglove.websocket.v1``), tests/interop/watch_live.mjs."""
    view = LiveView(port=0, name="twinsync test", topics=[(t, "S", {}) for t in ("/control", "/twin", "/net")])
    _early_run(view)
    node = subprocess.Popen([NODE, str(INTEROP / "watch_live.mjs"), view.url], cwd=INTEROP, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert node.stdout.readline() == "subscribed 3\n", node.stderr.read()
        _wait_subscribed(view, 3)
        view.log("/twin", "TwinSample", {}, b'{"k": 3}', 30_000_000)
        view.close()
        out, err = node.communicate(timeout=30)
    finally:
        node.kill()
    seen = json.loads(out)
    assert (seen["subprotocol"], seen["server"], seen["close"]) == (
        "foxglove.websocket.v1", "twinsync test", {"code": 1000, "reason": "the run ended"}), err
    assert {c["topic"] for c in seen["channels"]} == {"/control", "/twin", "/net"}
    assert all(c["encoding"] == "json" and c["schemaEncoding"] == "jsonschema" for c in seen["channels"])
    assert seen["messages"] == {"/control": [START], "/net": [{"k": 0, "label": "start"}], "/twin": [{"k": 3}]}


def _watch(url: str, subprotocol: str, until: float, got: dict[str, list[bytes]], only: str | None = None):
    """A viewer: subscribes to every channel advertised (or to ``only``), keeps each message's payload in ``got``
    by topic until the server closes (or ``until``, monotonic s); (the channels by id, the close code)."""
    channels: dict[int, dict] = {}
    with connect(url, subprotocols=[subprotocol], open_timeout=10) as ws:
        assert json.loads(ws.recv(timeout=10))["op"] == "serverInfo"
        while time.monotonic() < until:
            try:
                frame = ws.recv(timeout=2)
            except TimeoutError:
                continue
            except ConnectionClosed:  # the evaluator is done
                break
            if isinstance(frame, str):
                if (msg := json.loads(frame))["op"] == "advertise":
                    channels.update({c["id"]: c for c in msg["channels"]})
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                        {"id": c["id"], "channelId": c["id"]} for c in msg["channels"] if only in (None, c["topic"])]}))
            elif frame[0] == 0x01:  # message data: subscription id, log time, payload
                sid, _ = struct.unpack_from("<IQ", frame, 1)
                got.setdefault(channels[sid]["topic"], []).append(frame[13:])
    return channels, ws.close_code


def _live_url(launcher: Launcher) -> str:
    deadline = time.monotonic() + 30
    while True:
        assert time.monotonic() < deadline, "no live view"
        if m := next((re.search(r"live view on (ws://\S+)", ln) for ln in launcher.children["evaluator"].lines
                      if "live view on" in ln), None):
            return m.group(1)
        time.sleep(0.02)


def test_a_websocket_client_sees_the_runs_channels_live(tmp_path, model_file):
    """``--live-wait``: the four services started at once, the run held until a viewer (``foxglove.websocket.v1``)
    subscribes; a second (``foxglove.sdk.v1``) that joins once samples flow still gets the start, its
    configuration and /net (sent once, at k = 0). Real time: the run lasts its 3 s, whatever the host's speed."""
    import threading

    cfg = in_fresh_namespace(RunConfig(clock="realtime", seed=1).with_overrides({"scenario.duration_s": 3.0}))
    log = tmp_path / "run.mcap"
    args = dict(model=model_file, log=log, mesh=mesh_flags(SERVICES))
    launcher = Launcher(colour=False)
    got: dict[str, list[bytes]] = {}
    late: dict[str, list[bytes]] = {}
    try:
        launcher.start("evaluator", argv_for("evaluator", cfg, **args, extra=["--live", "0", "--live-wait", "60"]))
        for name in ("twin", "proxy", "plant"):
            launcher.start(name, argv_for(name, cfg, **args, extra=["--ready-timeout", "90"]))
        url, until = _live_url(launcher), time.monotonic() + 60

        def join_late() -> None:
            while len(got.get("/twin", ())) < 20 and time.monotonic() < until:
                time.sleep(0.005)
            late["close"] = _watch(url, "foxglove.sdk.v1", until, late)[1]

        joiner = threading.Thread(target=join_late, daemon=True)
        joiner.start()
        channels, close = _watch(url, "foxglove.websocket.v1", until, got)
        joiner.join(30)
        codes = launcher.wait(60)
    finally:
        launcher.stop()
    assert set(codes.values()) == {0}, codes
    assert close == 1000 and late.pop("close") == 1000  # a clean close at the run's end
    assert TOPICS <= {c["topic"] for c in channels.values()}
    twin = next(c for c in channels.values() if c["topic"] == "/twin")
    assert twin["encoding"] == "json" and twin["schemaEncoding"] == "jsonschema"
    assert json.loads(twin["schema"]) == json_schema(TwinSample)
    run = load_run(log)
    # subscribed before the run started (it was held for it): every twin sample, as logged
    assert [decode(p, TwinSample).y for p in got["/twin"]] == list(run.y_twin)
    assert any("a viewer subscribed: starting" in ln for ln in launcher.children["evaluator"].lines)
    assert json.loads(late["/twin"][0])["k"] >= 20  # it joined after 20 twin samples ...
    (start,) = (c for c in (json.loads(p) for p in late["/control"]) if c["kind"] == "start")  # ... yet has the start
    assert start in [json.loads(p) for p in got["/control"]] and RunConfig.from_dict(start["body"]["config"]) == cfg
    net = [json.loads(p) for p in late["/net"]]
    assert [n["k"] for n in net] == [0]  # and /net, sent once at k = 0


def test_a_fleets_live_summary_is_the_fleet_wide_and_the_selected_plants_error():
    from twinsync.fleet.live import FleetLiveView, selected_plants

    ids = ("a", "b", "c", "d", "e")
    assert selected_plants(ids, None) == ("a", "b", "c", "d") and selected_plants(ids, "e, b,e") == ("e", "b")
    for bad in ("x", "a,zz", " , "):
        with pytest.raises(ValueError, match="--live-plants"):
            selected_plants(ids, bad)
    view = FleetLiveView(ids, ("b", "e"), Ts=0.01)
    assert view.every == 10 and view.due(20) and not view.due(21)
    s = view.summary(20, 0.2, (0.1, -0.4, None, 0.2, None))
    assert (s.scored, s.worst, s.max_abs_e, s.selected) == (3, "b", 0.4, {"b": -0.4, "e": None})
    assert s.mean_abs_e == pytest.approx(0.7 / 3)
    assert view.summary(0, 0.0, (None,) * 5).mean_abs_e is None


def test_a_websocket_client_watches_a_fleet_live(tmp_path, model_file):
    """``--fleet --live --live-wait``: every logged channel and /fleet/live, each of its messages the logged
    /fleet/error's fleet-wide mean and max |e| and the selected plants' e at its tick."""
    import uuid

    from twinsync.fleet.live import LIVE_TOPIC
    from twinsync.fleet.spec import fleet_of_size
    from twinsync.logs.mcap_log import read_log
    from twinsync.services.cli.commands.fleet import fleet_commands

    base = RunConfig(seed=4, clock="lockstep", namespace=f"t{uuid.uuid4().hex[:10]}").with_overrides(
        {"scenario.duration_s": 3.0})
    fleet = fleet_of_size(base, 4)
    log = tmp_path / "fleet.mcap"
    cmds = fleet_commands(fleet=fleet, folder=tmp_path, model=model_file, log=log, ready_timeout=20,
                          stall_timeout=3, live="0", live_plants="p3,p1", live_wait=30.0)
    launcher = Launcher(colour=False)
    got: dict[str, list[bytes]] = {}
    try:
        for name, argv in cmds.items():  # the run starts once the client has subscribed (--live-wait)
            launcher.start(name, argv)
        channels, close = _watch(_live_url(launcher), "foxglove.sdk.v1", time.monotonic() + 60, got, only=LIVE_TOPIC)
        codes = launcher.wait(60)
    finally:
        launcher.stop()
    assert set(codes.values()) == {0} and close == 1000, (codes, close)
    live = [json.loads(p) for p in got[LIVE_TOPIC]]
    assert {"/fleet/truth", "/fleet/twin", "/fleet/error", "/fleet/link", LIVE_TOPIC} <= {
        c["topic"] for c in channels.values()}
    errors = {m["k"]: m for _, _, m in read_log(log).messages("/fleet/error")}
    assert [m["k"] for m in live] == list(range(0, base.n_samples, 10))  # every 0.1 s of the run, from its start
    for m in live:
        e = errors[m["k"]]["e_true"]
        scored = [(abs(x), i) for i, x in enumerate(e) if x is not None]
        assert scored and m["scored"] == len(scored)
        assert (m["max_abs_e"], m["worst"]) == (max(scored)[0], f"p{max(scored)[1]}")
        assert m["mean_abs_e"] == pytest.approx(sum(a for a, _ in scored) / len(scored), rel=1e-12)
        assert m["selected"] == {"p3": e[3], "p1": e[1]}
