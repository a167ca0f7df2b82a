"""The live view: the evaluator serves the run's channels to Foxglove through the foxglove-sdk WebSocket server;
a real WebSocket client (the Foxglove protocol, ``foxglove.sdk.v1``) sees every channel advertised with its
JSON Schema and receives the messages of a real lockstep run as the MCAP file has them."""

from __future__ import annotations

import json
import re
import struct
import time

import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from tests.system import SERVICES, argv_for, in_fresh_namespace
from twinsync.config import RunConfig
from twinsync.logs.run_log import load_run
from twinsync.services.runtime.launcher import Launcher, mesh_flags
from twinsync.services.runtime.live_view import parse_address
from twinsync.wire.messages import TwinSample, decode, json_schema

TOPICS = {"/plant/truth", "/plant/uplink", "/link", "/cloud", "/twin", "/error", "/control", "/net"}


def test_live_addresses():
    assert parse_address("8765") == ("127.0.0.1", 8765) and parse_address("0.0.0.0:0") == ("0.0.0.0", 0)
    for bad in ("x", "70000", ":80"):
        with pytest.raises(ValueError, match="--live"):
            parse_address(bad)


def test_a_websocket_client_sees_the_runs_channels_live(tmp_path, model_file):
    cfg = in_fresh_namespace(RunConfig(clock="lockstep", seed=1).with_overrides({"scenario.duration_s": 4.0}))
    log = tmp_path / "run.mcap"
    args = dict(model=model_file, log=log, mesh=mesh_flags(SERVICES))
    launcher = Launcher(colour=False)
    try:
        launcher.start("evaluator", argv_for("evaluator", cfg, **args, extra=["--live", "0"]))
        deadline = time.monotonic() + 30
        url = None
        while url is None:
            assert time.monotonic() < deadline, "no live view"
            m = next((re.search(r"live view on (ws://\S+)", ln) for ln in launcher.children["evaluator"].lines
                      if "live view on" in ln), None)
            url = m.group(1) if m else None
            time.sleep(0.02)
        twin_msgs, channels = [], {}
        with connect(url, subprotocols=["foxglove.sdk.v1"], open_timeout=10) as ws:
            assert json.loads(ws.recv(timeout=10))["op"] == "serverInfo"
            for name in ("twin", "proxy", "plant"):  # the run starts once the client is in
                launcher.start(name, argv_for(name, cfg, **args))
            sub_id = 0
            end = time.monotonic() + 60
            while time.monotonic() < end and not (TOPICS <= {c["topic"] for c in channels.values()}
                                                  and len(twin_msgs) >= cfg.n_samples):
                try:
                    frame = ws.recv(timeout=2)
                except TimeoutError:
                    continue
                except ConnectionClosed:  # the evaluator is done
                    break
                if isinstance(frame, str):
                    msg = json.loads(frame)
                    if msg["op"] == "advertise":
                        for c in msg["channels"]:
                            channels[c["id"]] = c
                            sub_id += 1
                            ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": c["id"],
                                                                                     "channelId": c["id"]}]}))
                elif frame[0] == 0x01:  # message data: subscription id, log time, payload
                    sid, _ = struct.unpack_from("<IQ", frame, 1)
                    if channels[sid]["topic"] == "/twin":
                        twin_msgs.append(decode(frame[13:], TwinSample))
        codes = launcher.wait(60)
    finally:
        launcher.stop()
    assert set(codes.values()) == {0}, codes
    assert TOPICS <= {c["topic"] for c in channels.values()}
    twin = next(c for c in channels.values() if c["topic"] == "/twin")
    assert twin["encoding"] == "json" and twin["schemaEncoding"] == "jsonschema"
    assert json.loads(twin["schema"]) == json_schema(TwinSample)
    run = load_run(log)
    # subscribed from the twin's first message on (advertised then): every twin sample, as logged
    assert [m.y for m in twin_msgs] == list(run.y_twin)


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
    """``--fleet --live``: every logged channel and /fleet/live, each of its messages the logged /fleet/error's
    fleet-wide mean and max |e| and the selected plants' e at its tick."""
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
                          stall_timeout=3, live="0", live_plants="p3,p1")
    launcher = Launcher(colour=False)
    live: list[dict] = []
    channels: dict[int, dict] = {}
    try:
        launcher.start("evaluator", cmds.pop("evaluator"))
        deadline = time.monotonic() + 30
        url = None
        while url is None:
            assert time.monotonic() < deadline, "no live view"
            m = next((re.search(r"live view on (ws://\S+)", ln) for ln in launcher.children["evaluator"].lines
                      if "live view on" in ln), None)
            url = m.group(1) if m else None
            time.sleep(0.02)
        with connect(url, subprotocols=["foxglove.sdk.v1"], open_timeout=10) as ws:
            assert json.loads(ws.recv(timeout=10))["op"] == "serverInfo"
            for name, argv in cmds.items():  # the run starts once the client is in
                launcher.start(name, argv)
            end = time.monotonic() + 60
            while time.monotonic() < end:
                try:
                    frame = ws.recv(timeout=2)
                except TimeoutError:
                    continue
                except ConnectionClosed:  # the evaluator is done
                    break
                if isinstance(frame, str):
                    msg = json.loads(frame)
                    if msg["op"] == "advertise":
                        for c in msg["channels"]:
                            channels[c["id"]] = c
                            if c["topic"] == LIVE_TOPIC:
                                ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": c["id"],
                                                                                         "channelId": c["id"]}]}))
                elif frame[0] == 0x01:
                    live.append(json.loads(frame[13:]))
        codes = launcher.wait(60)
    finally:
        launcher.stop()
    assert set(codes.values()) == {0}, codes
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
