"""Tests of common.zenoh_session with real Zenoh peers on 127.0.0.1, scouting off, fresh ports."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import pytest
import zenoh

from twinsync.transport.zenoh_session import (
    MissingServices,
    SessionSettings,
    announce,
    endpoint,
    free_port,
    free_ports,
    loopback_mesh,
    open_session,
    publisher_for,
    session_scope,
    wait_for,
)
from twinsync.wire.messages import Keys, UplinkSample, decode, encode

pytestmark = pytest.mark.timeout(30)


def _json(conf: zenoh.Config, key: str) -> object:
    return json.loads(conf.get_json(key))


def _recv(sub: zenoh.Subscriber, timeout_s: float) -> zenoh.Sample | None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        s = sub.try_recv()
        if s is not None:
            return s
        time.sleep(0.002)
    return None


def test_default_config_is_safe() -> None:
    conf = SessionSettings(connect=[endpoint(7447)]).to_config()
    assert _json(conf, "mode") == "peer"
    assert _json(conf, "scouting/multicast/enabled") is False
    assert _json(conf, "scouting/gossip/enabled") is False
    assert _json(conf, "listen/endpoints") == ["tcp/127.0.0.1:0"]
    assert _json(conf, "connect/endpoints") == ["tcp/127.0.0.1:7447"]
    assert _json(conf, "transport/link/tx/queue/size/data") == 16  # lossless puts absorb a receiver's short stall
    # no shared-memory copies of large payloads (its pool, made at the first, blocked that put 5-6 ms)
    assert _json(conf, "transport/shared_memory/transport_optimization/enabled") is False
    client = SessionSettings(mode="client", connect=[endpoint(7447)]).to_config()
    assert _json(client, "listen/endpoints") == []
    with pytest.raises(ValueError, match="invalid zenoh mode 'bogus'"):
        SessionSettings(mode="bogus")


def test_config_file_with_explicit_overrides(tmp_path: Path) -> None:
    f = tmp_path / "z.json5"
    f.write_text('{mode: "client", connect: {endpoints: ["tcp/127.0.0.1:1234"]}, '
                 'scouting: {multicast: {enabled: false}}}')
    conf = SessionSettings.from_env({"ZENOH_CONFIG": str(f)}).to_config()
    assert _json(conf, "mode") == "client"
    assert _json(conf, "connect/endpoints") == ["tcp/127.0.0.1:1234"]
    conf = SessionSettings.from_env({"ZENOH_CONFIG": str(f)}, connect=["tcp/127.0.0.1:99"]).to_config()
    assert _json(conf, "mode") == "client"  # from the file
    assert _json(conf, "connect/endpoints") == ["tcp/127.0.0.1:99"]  # explicit override
    assert SessionSettings.from_env({}).config_file is None
    with pytest.raises(FileNotFoundError):
        SessionSettings(config_file=str(tmp_path / "missing.json5")).to_config()


def test_mesh_settings() -> None:
    mesh = loopback_mesh(["evaluator", "plant", "proxy", "twin"], base_port=7500)
    s = mesh.settings("proxy")
    assert s.listen == ["tcp/127.0.0.1:7502"]
    assert s.connect == ["tcp/127.0.0.1:7500", "tcp/127.0.0.1:7501", "tcp/127.0.0.1:7503"]
    assert len(set(loopback_mesh(["a", "b", "c"]).endpoints.values())) == 3
    assert len(set(free_ports(5))) == 5
    with pytest.raises(KeyError, match="nobody"):
        mesh.settings("nobody")
    with pytest.raises(ValueError, match="duplicate"):
        loopback_mesh(["a", "a"])


def test_pubsub_roundtrip_of_encoded_message() -> None:
    keys = Keys("twinsync", f"t{free_port()}")
    mesh = loopback_mesh(["sub", "pub"])
    msg = UplinkSample(keys.plant, 3, 0.03, 0.1, 0.2, time.time_ns())
    with session_scope(mesh.settings("sub")) as a, session_scope(mesh.settings("pub")) as b:
        sub = a.declare_subscriber(keys.uplink)
        pub = publisher_for(b, keys.uplink, lossless=True)
        assert pub.reliability == zenoh.Reliability.RELIABLE
        assert pub.congestion_control == zenoh.CongestionControl.BLOCK
        assert publisher_for(b, keys.truth, lossless=False).congestion_control == zenoh.CongestionControl.DROP
        got = None
        deadline = time.monotonic() + 3.0
        while got is None and time.monotonic() < deadline:  # until the subscription has propagated
            pub.put(encode(msg))
            got = _recv(sub, 0.05)
        assert got is not None, "no sample received"
        assert decode(got.payload.to_bytes(), UplinkSample) == msg
        assert str(got.key_expr) == keys.uplink
        big = bytes(range(256)) * 200  # 51 kB: over the link, whole (a fleet tick's batch is of this size)
        for _ in range(3):
            pub.put(big)
        bigs = []
        while len(bigs) < 3 and (sample := _recv(sub, 3.0)) is not None:
            if (data := sample.payload.to_bytes()) != encode(msg):  # (a copy of the puts before the subscription)
                bigs.append(data)
        assert bigs == [big] * 3


def test_wait_for_present_and_missing() -> None:
    keys = Keys("twinsync", f"t{free_port()}")
    mesh = loopback_mesh(["evaluator", "plant", "proxy"])
    with (
        session_scope(mesh.settings("evaluator")) as ev,
        session_scope(mesh.settings("plant")) as pl,
        session_scope(mesh.settings("proxy")) as px,
    ):
        plant_token = announce(pl, keys, "plant")  # keep it referenced: a dropped token is undeclared
        token = announce(px, keys, "proxy")
        alive = wait_for(ev, keys, {"plant", "proxy"}, timeout_s=3.0)
        assert {"plant", "proxy"} <= alive
        t0 = time.monotonic()
        with pytest.raises(MissingServices, match="twin") as e:
            wait_for(ev, keys, {"plant", "proxy", "twin"}, timeout_s=1.0)
        assert e.value.missing == {"twin"}
        assert "plant" not in str(e.value) and "1 s" in str(e.value)
        assert time.monotonic() - t0 < 2.5
        watch = ev.liveliness().declare_subscriber(keys.alive("proxy"))
        token.undeclare()  # a service that goes away is missing again, once its DELETE has arrived
        gone = _recv(watch, 2.0)
        assert gone is not None and gone.kind == zenoh.SampleKind.DELETE
        with pytest.raises(MissingServices, match="proxy"):
            wait_for(ev, keys, {"plant", "proxy"}, timeout_s=0.5)
        plant_token.undeclare()


def test_wait_for_token_declared_later() -> None:
    keys = Keys("twinsync", f"t{free_port()}")
    mesh = loopback_mesh(["evaluator", "twin"])
    with session_scope(mesh.settings("evaluator")) as ev, session_scope(mesh.settings("twin")) as tw:
        tokens: list[zenoh.LivelinessToken] = []
        timer = threading.Timer(0.3, lambda: tokens.append(announce(tw, keys, "twin")))
        timer.start()
        try:
            assert "twin" in wait_for(ev, keys, {"twin"}, timeout_s=3.0)
        finally:
            timer.join()
        assert len(tokens) == 1


def test_dropped_token_is_undeclared() -> None:
    """Pitfall: zenoh undeclares a LivelinessToken when the Python object is garbage collected."""
    keys = Keys("twinsync", f"t{free_port()}")
    with session_scope(SessionSettings(listen=[endpoint(free_port())])) as s:
        announce(s, keys, "ghost")  # not kept
        with pytest.raises(MissingServices, match="ghost"):
            wait_for(s, keys, {"ghost"}, timeout_s=0.3)


def test_start_order_does_not_matter() -> None:
    """The connector opens first; the listener it connects to starts 1 s later; data still flows."""
    keys = Keys("twinsync", f"t{free_port()}")
    mesh = loopback_mesh(["early", "late"])
    early_ep, late_ep = mesh.endpoints["early"], mesh.endpoints["late"]
    early = open_session(SessionSettings(listen=[early_ep], connect=[late_ep]))
    late = None
    try:
        sub = early.declare_subscriber(keys.twin)
        time.sleep(1.0)
        late = open_session(SessionSettings(listen=[late_ep]))  # listens only, connects nowhere
        pub = publisher_for(late, keys.twin, lossless=True)
        got = None
        deadline = time.monotonic() + 3.0
        while got is None and time.monotonic() < deadline:
            pub.put(b"hello")
            got = _recv(sub, 0.05)
        assert got is not None and got.payload.to_bytes() == b"hello"
    finally:
        early.close()
        if late is not None:
            late.close()
