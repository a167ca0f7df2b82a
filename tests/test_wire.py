"""Tests of common.wire: keys, encode/decode round trips, strict validation, JSON Schemas."""

from __future__ import annotations

import json
import math
import struct
import sys

import pytest
from hypothesis import given
from hypothesis import strategies as st

from twinsync.wire import (
    MESSAGE_TYPES,
    WIRE_VERSION,
    CloudFrame,
    Control,
    Delivered,
    Keys,
    LinkEvent,
    TruthSample,
    TwinSample,
    UplinkSample,
    WireError,
    decode,
    encode,
    json_schema,
    schema_name,
)

finite = st.floats(allow_nan=False, allow_infinity=False, allow_subnormal=True)
ns = st.integers(min_value=0, max_value=2**63 - 1)
kk = st.integers(min_value=0, max_value=2**40)


def _bits(x: float) -> bytes:
    return struct.pack("<d", x)


def _samples() -> list:
    d = Delivered(k=3, t=0.03, u=-0.1, y=0.2, sent_ns=10, arrival_ns=20)
    return [
        UplinkSample("p0", 1, 0.01, 0.5, 0.25, 123),
        TruthSample("p0", 1, 0.01, 0.24, -0.01, 0.5, 0.25, 0.3, False),
        CloudFrame("p0", 7, (d, d)),
        CloudFrame("p0", None, ()),
        LinkEvent("p0", 4, 0.04, True, 0.02, 5, None),
        LinkEvent("p0", 4, 0.04, False, 0.02, 5, 9),
        TwinSample("p0", "kf", 5, 0.05, 0.21, None, 77),
        TwinSample("p0", "kf", 5, 0.05, 0.21, 4, 77),
        Control("p0", "end", {"reason": "done", "n": [1, 2.5, None]}),
    ]


# ----------------------------------------------------------------------------------------- keys


def test_keys_default_layout() -> None:
    k = Keys()
    assert k.uplink == "twinsync/p0/uplink"
    assert k.truth == "twinsync/p0/truth"
    assert k.cloud == "twinsync/p0/cloud"
    assert k.link == "twinsync/p0/link"
    assert k.twin == "twinsync/p0/twin"
    assert k.control("end") == "twinsync/p0/control/end"
    assert k.alive("proxy") == "twinsync/p0/alive/proxy"
    assert k.alive_all == "twinsync/p0/alive/*"
    assert Keys("lab", "b2").uplink == "lab/b2/uplink"


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "$x", "q?", "#", "a b", "tab\t"])
def test_keys_reject_bad_ids(bad: str) -> None:
    with pytest.raises(ValueError, match="plant id") as e:
        Keys(plant=bad)
    assert repr(bad) in str(e.value)
    with pytest.raises(ValueError, match="namespace"):
        Keys(namespace=bad)
    with pytest.raises(ValueError, match="service name"):
        Keys().alive(bad)
    with pytest.raises(ValueError, match="control name"):
        Keys().control(bad)


# ---------------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("msg", _samples(), ids=lambda m: type(m).__name__)
def test_roundtrip_every_message(msg: object) -> None:
    b = encode(msg)  # type: ignore[arg-type]
    obj = json.loads(b)
    assert obj["type"] == type(msg).TYPE and obj["v"] == WIRE_VERSION
    assert decode(b) == msg
    assert decode(b, type(msg)) == msg


@given(k=kk, t=finite, u=finite, y=finite, s=ns)
def test_uplink_floats_roundtrip_bit_identical(k: int, t: float, u: float, y: float, s: int) -> None:
    m = UplinkSample("p0", k, t, u, y, s)
    back = decode(encode(m), UplinkSample)
    for a, b in ((back.t, t), (back.u, u), (back.y, y)):
        assert _bits(a) == _bits(b)
    assert back.sent_ns == s and back.k == k


@given(st.lists(st.tuples(kk, finite, finite, finite, ns, ns), max_size=5), st.none() | kk)
def test_cloud_frame_roundtrip(packets: list, tick: int | None) -> None:
    f = CloudFrame("p0", tick, tuple(Delivered(*p) for p in packets))
    back = decode(encode(f), CloudFrame)
    assert back == f
    for a, b in zip(back.packets, f.packets, strict=True):
        assert _bits(a.y) == _bits(b.y) and _bits(a.u) == _bits(b.u)


@pytest.mark.parametrize("x", [0.0, -0.0, 5e-324, -5e-324, 2.2250738585072009e-308, sys.float_info.max, 0.1])
def test_special_floats_bit_identical(x: float) -> None:
    back = decode(encode(TruthSample("p0", 0, x, x, x, x, x, x, True)), TruthSample)
    assert _bits(back.r) == _bits(x) and _bits(back.setpoint) == _bits(x)
    assert math.copysign(1.0, back.r) == math.copysign(1.0, x)


# ------------------------------------------------------------------------------------- encoding


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_encode_rejects_non_finite(bad: float) -> None:
    with pytest.raises(ValueError, match="'y' is not finite"):
        encode(UplinkSample("p0", 0, 0.0, 0.0, bad, 0))
    with pytest.raises(ValueError, match="not encodable"):
        encode(Control("p0", "end", {"x": bad}))


def test_encode_rejects_wrong_types_and_coerces_numpy() -> None:
    np = pytest.importorskip("numpy")
    with pytest.raises(ValueError, match="'k' must be int, got bool"):
        encode(UplinkSample("p0", True, 0.0, 0.0, 0.0, 0))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="'t' must be float, got str"):
        encode(UplinkSample("p0", 0, "0", 0.0, 0.0, 0))  # type: ignore[arg-type]
    m = UplinkSample("p0", np.int64(3), np.float64(0.1), 1, np.float32(0.5), np.int64(9))  # type: ignore[arg-type]
    assert decode(encode(m)) == UplinkSample("p0", 3, 0.1, 1.0, 0.5, 9)
    assert decode(encode(LinkEvent("p0", 0, 0.0, np.bool_(True), 0.0, 0, None))).lost is True  # type: ignore[arg-type]


# ------------------------------------------------------------------------------------- decoding


def _good() -> dict:
    return json.loads(encode(UplinkSample("p0", 1, 0.01, 0.5, 0.25, 123)))


def _dec(obj: object) -> object:
    return decode(json.dumps(obj).encode())


@pytest.mark.parametrize(
    ("payload", "pattern"),
    [
        (b"\xff\xfe{}", "not UTF-8"),
        (b"{not json", "not JSON"),
        (b"", "not JSON"),
        (b"NaN", "not JSON"),
        (b"[1, 2]", "not a JSON object"),
        (b'"uplink"', "not a JSON object"),
        (b'{"v": 1}', "no 'type' field"),
        (b'{"type": "bogus", "v": 1}', "unknown message type 'bogus'"),
        (b'{"type": 3, "v": 1}', "unknown message type 3"),
    ],
)
def test_decode_rejects_bad_payloads(payload: bytes, pattern: str) -> None:
    with pytest.raises(WireError, match=pattern) as e:
        decode(payload)
    assert "\n" not in str(e.value)


def test_decode_version() -> None:
    obj = _good()
    obj["v"] = 7
    with pytest.raises(WireError, match=r"^unsupported wire version 7 \(expected 1\)$"):
        _dec(obj)
    del obj["v"]
    with pytest.raises(WireError, match="missing field 'v'"):
        _dec(obj)


def test_decode_expected_type() -> None:
    with pytest.raises(WireError, match="expected a truth message, got uplink"):
        decode(encode(UplinkSample("p0", 1, 0.0, 0.0, 0.0, 0)), TruthSample)


@pytest.mark.parametrize(
    ("field", "value", "pattern"),
    [
        ("k", True, "'k' must be int, got bool"),
        ("k", 1.0, "'k' must be int, got float"),
        ("k", None, "'k' must be int, got null"),
        ("y", "0.1", "'y' must be float, got str"),
        ("y", False, "'y' must be float, got bool"),
        ("y", 1e999, "'y' is not finite"),
        ("plant", 0, "'plant' must be str, got int"),
        ("sent_ns", 1e18, "'sent_ns' must be int, got float"),
    ],
)
def test_decode_rejects_wrong_field_types(field: str, value: object, pattern: str) -> None:
    obj = _good()
    obj[field] = value
    payload = json.dumps(obj).replace("Infinity", "1e999").encode()
    with pytest.raises(WireError, match=pattern):
        decode(payload)


def test_decode_accepts_int_for_float() -> None:
    obj = _good()
    obj["y"] = 1
    m = _dec(obj)
    assert isinstance(m, UplinkSample) and type(m.y) is float and m.y == 1.0


def test_decode_missing_and_extra_fields() -> None:
    obj = _good()
    del obj["y"]
    with pytest.raises(WireError, match="uplink message: missing field 'y'"):
        _dec(obj)
    obj = _good()
    obj["extra"] = 1
    with pytest.raises(WireError, match="unexpected field\\(s\\) 'extra'"):
        _dec(obj)


def test_decode_nested_packets_validated() -> None:
    obj = json.loads(encode(CloudFrame("p0", 1, (Delivered(1, 0.0, 0.0, 0.0, 1, 2),))))
    obj["packets"][0]["k"] = "1"
    with pytest.raises(WireError, match="Delivered: field 'k' must be int"):
        _dec(obj)
    obj["packets"] = [1]
    with pytest.raises(WireError, match="elements must be JSON objects"):
        _dec(obj)
    obj["packets"] = {}
    with pytest.raises(WireError, match="'packets' must be a JSON array"):
        _dec(obj)
    obj = json.loads(encode(Control("p0", "start", {})))
    obj["body"] = []
    with pytest.raises(WireError, match="'body' must be a JSON object"):
        _dec(obj)


def test_decode_accepts_bytearray_and_memoryview() -> None:
    b = encode(UplinkSample("p0", 1, 0.0, 0.0, 0.0, 0))
    assert decode(bytearray(b)) == decode(memoryview(b)) == decode(b)


# -------------------------------------------------------------------------------------- schemas


@pytest.mark.parametrize("cls", MESSAGE_TYPES, ids=lambda c: c.__name__)
def test_json_schema_shape(cls: type) -> None:
    s = json_schema(cls)
    assert s["$schema"].endswith("2020-12/schema")
    assert s["type"] == "object" and s["additionalProperties"] is False
    assert s["properties"]["type"]["const"] == cls.TYPE
    assert s["properties"]["v"]["const"] == WIRE_VERSION
    assert set(s["required"]) == set(s["properties"])
    assert all(p.get("description") for p in s["properties"].values())
    json.dumps(s)  # serialisable as an MCAP schema
    assert schema_name(cls) == f"twinsync.{cls.__name__}"


def test_json_schema_types_and_units() -> None:
    s = json_schema(UplinkSample)["properties"]
    assert s["k"]["type"] == "integer" and s["y"]["type"] == "number"
    assert "rad" in s["u"]["description"] and s["y"]["description"].endswith(", m")
    assert "s since run start" in s["t"]["description"]
    assert json_schema(TwinSample)["properties"]["latest_k"]["type"] == ["integer", "null"]
    packets = json_schema(CloudFrame)["properties"]["packets"]
    assert packets["type"] == "array" and packets["items"]["properties"]["arrival_ns"]["type"] == "integer"
    assert json_schema(TruthSample)["properties"]["off_beam"]["type"] == "boolean"
    with pytest.raises(ValueError):
        json_schema(Delivered)
