"""Tests of common.wire: keys, encode/decode round trips, strict validation, JSON Schemas; the msgspec wire against
the old hand-written codec's output (tests/data/wire_golden.json, made by
``.venv/bin/python bench/bench_wire.py --write-golden tests/data/wire_golden.json`` from tests/data/_old_wire.py)."""

from __future__ import annotations

import json
import math
import re
import struct
import sys
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from twinsync.config import RunConfig
from twinsync.wire import messages as wire
from twinsync.wire.messages import (
    MESSAGE_TYPES,
    WIRE_VERSION,
    CloudFrame,
    Control,
    Delivered,
    ErrorSample,
    Keys,
    LinkEvent,
    TruthSample,
    TwinSample,
    UplinkBatch,
    UplinkSample,
    WireError,
    decode,
    encode,
    from_obj,
    json_schema,
    schema_name,
    to_obj,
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
        ErrorSample("p0", 5, 0.05, 1.23e-05, -4.5e-06, 0.004),
        Control("p0", "end", {"reason": "done", "n": [1, 2.5, None]}),
        UplinkBatch(("p0", "p1"), (5, 5), (0.05, 0.05), (0.1, -0.2), (0.25, 0.5), (10, 11)),
        UplinkBatch((), (), (), (), (), ()),
    ]


# ----------------------------------------------------------------------------------------- keys


def test_keys_default_layout() -> None:
    k = Keys(RunConfig.namespace, RunConfig.plant_id)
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
        Keys("twinsync", bad)
    assert repr(bad) in str(e.value)
    with pytest.raises(ValueError, match="namespace"):
        Keys(bad, "p0")
    with pytest.raises(ValueError, match="service name"):
        Keys("twinsync", "p0").alive(bad)
    with pytest.raises(ValueError, match="control name"):
        Keys("twinsync", "p0").control(bad)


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
    assert set(s["required"]) == {k for k, p in s["properties"].items() if "default" not in p}  # added later: optional
    assert {"type", "v"} <= set(s["required"])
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
    assert json_schema(UplinkBatch)["properties"]["y"] == {
        "type": "array", "description": "measured ball position of each sample, m", "items": {"type": "number"}}


def _walk(node: Any) -> list:
    if isinstance(node, dict):
        return [node, *(x for v in node.values() for x in _walk(v))]
    if isinstance(node, list):
        return [x for v in node for x in _walk(v)]
    return []


@pytest.mark.parametrize("cls", MESSAGE_TYPES, ids=lambda c: c.__name__)
def test_json_schema_is_self_contained_and_a_fresh_copy(cls: type) -> None:
    s = json_schema(cls)
    assert not [n for n in _walk(s) if "$ref" in n or "$defs" in n or "anyOf" in n]  # Foxglove: one object schema
    assert not [n for n in _walk(s) if "minimum" in n or "maximum" in n]  # the finiteness bounds stay internal
    s["title"] = "x"
    s["properties"].clear()
    s["required"].clear()
    assert json_schema(cls)["title"] == cls.__name__ and json_schema(cls)["required"][0] == "type"


# ------------------------------------------------------------------------- the old wire (golden file)

_GOLDEN = json.loads((Path(__file__).parent / "data" / "wire_golden.json").read_text(encoding="utf-8"))
# Floats the old codec wrote in Python's repr and msgspec in its own shortest form ("1e-05" / "0.00001",
# "1e+16" / "1e16"): the same float64, spelled differently. Every other message is byte-identical.
_FLOAT_SPELLING = {"uplink-extremes", "uplink-exponents", "uplink-large", "cloud-one", "twin-unicode-arch", "error"}
_NUMBER = re.compile(rb"-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")
# Fields added since the old wire, with their defaults: a message built without them encodes as the old one with
# these before "v" (and an old payload decodes with the defaults filled in).
_ADDED = {"TwinSample": b',"health":null,"sync_est":null,"alarm":false,"stale":false,"fault":false',
          "LinkEvent": b',"cause":null,"copies":1,"corrupted":0'}


def _added_fields(cls_name: str) -> dict:
    """The fields added to a message since the old wire, with their defaults, in order."""
    return json.loads(b"{" + _ADDED[cls_name][1:] + b"}") if cls_name in _ADDED else {}


def _old_wire_now(case: dict) -> bytes:
    """The old wire's bytes of a golden case as this wire writes them (the added fields in place)."""
    old = case["wire"].encode("utf-8")
    added = _ADDED.get(case["cls"], b"")
    return old.replace(b',"v":1}', added + b',"v":1}') if added else old


def _build(cls_name: str, args: list) -> Any:
    args = list(args)
    if cls_name == "CloudFrame":
        args[2] = tuple(Delivered(*p) for p in args[2])
    return getattr(wire, cls_name)(*args)


def _same_but_float_spelling(a: bytes, b: bytes) -> bool:
    """Equal bytes but for the spelling of numbers, which must be the same float64 (bit for bit) or int."""
    if _NUMBER.split(a) != _NUMBER.split(b):
        return False
    def spelt_as_float(tok: bytes) -> bool:
        return any(c in tok for c in b".eE")

    for x, y in zip(_NUMBER.findall(a), _NUMBER.findall(b), strict=True):
        if x != y and not (spelt_as_float(x) and spelt_as_float(y) and _bits(float(x)) == _bits(float(y))):
            return False
    return True


def test_same_but_float_spelling() -> None:
    assert _same_but_float_spelling(b'{"a":1e-05,"b":"x1"}', b'{"a":0.00001,"b":"x1"}')
    assert not _same_but_float_spelling(b'{"a":1e-05}', b'{"a":1e-06}')
    assert not _same_but_float_spelling(b'{"a":0.0}', b'{"a":-0.0}')
    assert not _same_but_float_spelling(b'{"a":1}', b'{"a":1.0}')
    assert not _same_but_float_spelling(b'{"a":1}', b'{"b":1}')


@pytest.mark.parametrize("case", _GOLDEN["messages"], ids=lambda c: c["id"])
def test_encode_matches_the_old_wire(case: dict) -> None:
    msg = _build(case["cls"], case["args"])
    old = case["wire"].encode("utf-8")
    now = _old_wire_now(case)
    new = encode(msg)
    assert json.loads(new) == json.loads(now) == {**case["obj"], **_added_fields(case["cls"])} == to_obj(msg)
    assert _same_but_float_spelling(new, now)
    if case["id"] not in _FLOAT_SPELLING:
        assert new == now
    assert decode(old) == msg and decode(old, type(msg)) == msg
    assert encode(decode(old)) == new  # one spelling per float64


@pytest.mark.parametrize("name", sorted(_GOLDEN["schemas"]))
def test_json_schema_matches_the_old_one(name: str) -> None:
    # the same schema, key order included (the MCAP schema record is its json.dumps), but for the fields added
    # since (optional, with their defaults, before "v")
    schema = json_schema(getattr(wire, name))
    added = list(_added_fields(name))
    assert [k for k in schema["properties"] if k not in added] == list(_GOLDEN["schemas"][name]["properties"])
    assert list(schema["properties"])[len(schema["properties"]) - len(added) - 1:-1] == added
    assert all("default" in schema["properties"][k] for k in added) and not set(added) & set(schema["required"])
    for k in added:
        del schema["properties"][k]
    if name == "CloudFrame":  # Delivered's CRC, optional, added since
        item = schema["properties"]["packets"]["items"]
        assert "crc" not in item["required"] and item["properties"].pop("crc")["default"] is None
    assert json.dumps(schema) == json.dumps(_GOLDEN["schemas"][name])


def test_field_order_unchanged() -> None:
    for name, fields in _GOLDEN["fields"].items():
        if name == "Delivered":  # no v: the CRC is appended
            assert getattr(wire, name).__struct_fields__ == (*fields, "crc")
            continue
        added = tuple(_added_fields(name))
        assert getattr(wire, name).__struct_fields__ == (*fields[:-1], *added, fields[-1])  # added before v
    assert UplinkSample("p0", 1, 0.5, 0.1, 0.2, 7) == UplinkSample(plant="p0", k=1, t=0.5, u=0.1, y=0.2, sent_ns=7, v=1)


# Payloads the old decoder accepted and the new one refuses on purpose.
_STRICTER = {
    "ok-duplicate-key-bad-first": "field 'y' must be float, got str",  # msgspec validates every occurrence of a key
    "ok-body-1e999": "field 'body' holds a number out of float range",  # an infinity, in a Control body too
}


def _payload(case: dict) -> bytes:
    return case["payload"].encode("utf-8") if "payload" in case else bytes.fromhex(case["payload_hex"])


@pytest.mark.parametrize("case", _GOLDEN["payloads"], ids=lambda c: c["id"])
def test_decode_verdicts_match_the_old_wire(case: dict) -> None:
    payload = _payload(case)
    expected = getattr(wire, case["expected"]) if case["expected"] else None
    if "refused" in case:
        with pytest.raises(WireError) as e:
            decode(payload, expected)
        assert str(e.value) == case["refused"]  # the same one-line message
    elif case["id"] in _STRICTER:
        with pytest.raises(WireError, match=re.escape(_STRICTER[case["id"]])):
            decode(payload, expected)
    else:
        assert json.dumps(to_obj(decode(payload, expected))) == json.dumps(case["accepted"])  # -0.0 is not 0.0


@pytest.mark.parametrize("case", [c for c in _GOLDEN["payloads"] if c["id"] not in _STRICTER
                                  and "payload" in c and not c.get("refused", "").startswith("payload is not JSON")],
                         ids=lambda c: c["id"])
def test_from_obj_verdicts_match_the_old_wire(case: dict) -> None:
    obj = json.loads(case["payload"])  # as an MCAP reader has it: 1e999 is inf here
    expected = getattr(wire, case["expected"]) if case["expected"] else None
    if "refused" in case:
        with pytest.raises(WireError) as e:
            from_obj(obj, expected)
        assert str(e.value) == case["refused"]
    else:
        assert json.dumps(to_obj(from_obj(obj, expected))) == json.dumps(case["accepted"])


# ------------------------------------------------------------------------------ msgspec specifics


def test_v_defaults_but_a_payload_must_carry_it() -> None:
    m = UplinkSample("p0", 1, 0.0, 0.0, 0.0, 0)
    assert m.v == WIRE_VERSION and repr(m).endswith("v=1)") and json.loads(encode(m))["v"] == 1
    back = decode(encode(m))
    assert back == m and hash(back) == hash(m) and type(back.v) is int
    with pytest.raises(WireError, match=r"^unsupported wire version 2 \(expected 1\)$"):
        decode(encode(UplinkSample("p0", 1, 0.0, 0.0, 0.0, 0, v=2)))
    obj = json.loads(encode(m))
    del obj["v"]
    with pytest.raises(WireError, match="^uplink message: missing field 'v'$"):
        from_obj(obj)


def test_messages_are_frozen_hashable_values() -> None:
    import pickle

    import msgspec

    m = CloudFrame("p0", 3, (Delivered(3, 0.03, 0.1, 0.2, 1, 2),))
    with pytest.raises(AttributeError):
        m.tick = 4  # type: ignore[misc]
    assert {m: 1}[decode(encode(m))] == 1
    assert pickle.loads(pickle.dumps(m)) == m
    assert msgspec.structs.replace(m, tick=4).tick == 4 and m.tick == 3
    assert UplinkSample.TYPE == "uplink" and {c.TYPE for c in MESSAGE_TYPES} == {
        "uplink", "truth", "cloud", "link", "twin", "error", "alarm", "fault", "net", "control", "uplink_batch",
        "rejected"}
    with pytest.raises(TypeError):
        hash(Control("p0", "end", {}))  # a dict body, as with the dataclasses


def test_encode_is_checked_by_the_decoder() -> None:
    # what the decoder would refuse or read back differently is refused at encode
    with pytest.raises(ValueError, match="'latest_k' does not survive the wire"):
        encode(TwinSample("p0", "kf", 1, 0.0, 0.0, math.nan, 0))  # type: ignore[arg-type]  (NaN would be null)
    with pytest.raises(ValueError, match="'packets' does not survive the wire"):
        encode(CloudFrame("p0", 1, ({"k": 1, "t": 0.0, "u": 0.0, "y": 0.0, "sent_ns": 1, "arrival_ns": 2},)))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="Delivered: field 'y' is not finite"):
        encode(CloudFrame("p0", 1, (Delivered(1, 0.0, 0.0, math.inf, 1, 2),)))
    with pytest.raises(ValueError, match="'plant' must be str, got int"):
        encode(UplinkSample(3, 0, 0.0, 0.0, 0.0, 0))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="not a wire message: twinsync.wire.messages.Delivered"):
        encode(Delivered(1, 0.0, 0.0, 0.0, 1, 2))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="not encodable"):
        encode(UplinkSample("p0", 0, object(), 0.0, 0.0, 0))  # type: ignore[arg-type]
    # a list for the tuple is fine; ints in float fields are written as floats
    d = Delivered(1, 0, 1, 2, 3, 4)  # type: ignore[arg-type]
    assert encode(CloudFrame("p0", 1, [d])) == encode(CloudFrame("p0", 1, (d,)))  # type: ignore[arg-type]
    assert b'"t":0.0,"u":1.0,"y":2.0' in encode(CloudFrame("p0", 1, (d,)))


def test_control_body_is_written_as_the_standard_library_does() -> None:
    m = Control("p0", "x", {"a": (1, 2), 1: "b", "f": 1e-05, "s": "é\n"})  # type: ignore[dict-item]
    assert encode(m) == b'{"type":"control","plant":"p0","kind":"x","body":{"a":[1,2],"1":"b","f":1e-05,' \
                        b'"s":"\xc3\xa9\\n"},"v":1}'
    assert to_obj(m)["body"] == {"a": [1, 2], "1": "b", "f": 1e-05, "s": "é\n"}
    for bad in ({"s": {1}}, {"b": b"x"}, {"n": [1, math.nan]}):
        with pytest.raises(ValueError, match="control message is not encodable as JSON"):
            encode(Control("p0", "x", bad))
    with pytest.raises(ValueError, match="'body' must be a dict, got list"):
        encode(Control("p0", "x", []))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="^control message: field 'kind' must be str, got int$"):
        encode(Control("p0", 3, {}))  # type: ignore[arg-type]


def test_decode_refuses_non_bytes_and_deep_nesting() -> None:
    with pytest.raises(WireError, match="^payload must be bytes, got str$"):
        decode(encode(UplinkSample("p0", 1, 0.0, 0.0, 0.0, 0)).decode())  # type: ignore[arg-type]
    with pytest.raises(WireError, match="^payload must be bytes, got int$"):
        decode(3)  # type: ignore[arg-type]
    deep = b'{"type":"control","plant":"p0","kind":"x","body":{"a":' + b"[" * 100_000 + b"]" * 100_000 + b'},"v":1}'
    with pytest.raises(WireError, match="nested too deeply"):
        decode(deep)


def test_from_obj_refuses_non_finite_and_other_types() -> None:
    obj = json.loads(json.dumps(to_obj(UplinkSample("p0", 1, 0.0, 0.0, 0.0, 0))).replace('"y": 0.0', '"y": NaN'))
    with pytest.raises(WireError, match="^uplink message: field 'y' is not finite \\(nan\\)$"):
        from_obj(obj)
    with pytest.raises(WireError, match="expected a truth message, got uplink"):
        from_obj(to_obj(UplinkSample("p0", 1, 0.0, 0.0, 0.0, 0)), TruthSample)
    with pytest.raises(WireError, match="not a JSON object"):
        from_obj([1])
    m = TwinSample("p0", "kf", 5, 0.05, 0.21, None, 77)
    assert from_obj(to_obj(m), TwinSample) == m


@pytest.mark.parametrize("msg", _samples(), ids=lambda m: type(m).__name__)
def test_to_obj_is_the_wire_json(msg: Any) -> None:
    assert to_obj(msg) == json.loads(encode(msg))
    assert list(to_obj(msg))[0] == "type" and list(to_obj(msg))[-1] == "v"


# ------------------------------------------------------------------------------------ UplinkBatch


def test_uplink_batch_of_samples_and_back() -> None:
    samples = [UplinkSample(f"p{i}", 10, 0.1, 0.01 * i, 0.2 + i, 100 + i) for i in range(4)]
    b = UplinkBatch.of(samples)
    assert b.plants == ("p0", "p1", "p2", "p3") and b.k == (10,) * 4 and b.samples() == tuple(samples)
    obj = json.loads(encode(b))
    assert obj["type"] == "uplink_batch" and obj["y"] == [0.2, 1.2, 2.2, 3.2] and obj["v"] == WIRE_VERSION
    assert decode(encode(b)) == b and decode(encode(b), UplinkBatch) == b and hash(decode(encode(b))) == hash(b)
    assert UplinkBatch.of([]).samples() == ()


def test_uplink_batch_columns_from_lists_and_arrays() -> None:
    np = pytest.importorskip("numpy")
    b = UplinkBatch(["a", "b"], np.arange(2), np.array([0.0, 0.01]), [0.5, 1], np.zeros(2), [1, 2])  # type: ignore[arg-type]
    assert all(type(getattr(b, c)) is tuple for c in ("plants", "k", "t", "u", "y", "sent_ns"))
    back = decode(encode(b), UplinkBatch)
    assert back == b and back.u == (0.5, 1.0) and type(back.k[0]) is int
    assert encode(back) == encode(b)


def test_uplink_batch_refuses_unequal_columns_and_bad_elements() -> None:
    with pytest.raises(ValueError, match=r"columns of unequal length \(plants 2, k 1,"):
        UplinkBatch(("a", "b"), (1,), (0.0,), (0.0,), (0.0,), (1,))
    good = json.loads(encode(UplinkBatch(("a", "b"), (1, 1), (0.0, 0.0), (0.0, 0.0), (0.0, 0.0), (1, 2))))
    short = {**good, "y": [0.0]}
    with pytest.raises(WireError, match=r"^uplink_batch message: columns of unequal length \(.*y 1"):
        _dec(short)
    with pytest.raises(WireError, match="^uplink_batch message: field 'k' elements must be int, got bool$"):
        _dec({**good, "k": [1, True]})
    with pytest.raises(WireError, match="^uplink_batch message: field 'y' must be a JSON array, got dict$"):
        _dec({**good, "y": {}})
    with pytest.raises(ValueError, match="^uplink_batch message: field 'y' elements must be finite, got nan$"):
        encode(UplinkBatch(("a",), (1,), (0.0,), (0.0,), (math.nan,), (1,)))


@given(st.lists(st.tuples(st.text(min_size=1, max_size=8), kk, finite, finite, finite, ns), max_size=20))
def test_uplink_batch_roundtrip_bit_identical(rows: list) -> None:
    b = UplinkBatch.of(UplinkSample(*r) for r in rows)
    back = decode(encode(b), UplinkBatch)
    assert back == b
    for col in ("t", "u", "y"):
        assert [_bits(x) for x in getattr(back, col)] == [_bits(x) for x in getattr(b, col)]


@given(st.text(max_size=12), st.integers(0, 2**62), st.tuples(*[st.floats(allow_nan=False, allow_infinity=False)
                                                                 | st.sampled_from([1e-5, 2.5e-7, 1e16, -0.0, 5e-324])
                                                                 for _ in range(4)]))
def test_logged_json_is_the_standard_librarys_json_of_to_obj(plant, k, floats):
    """An error sample's logged bytes (formatted directly) are those json_bytes(to_obj()) wrote before, whatever the
    floats (exponents, subnormals, -0.0) and the plant id (quotes, control and non-ASCII characters); an int in a
    float field, and an alarm event, take the general path to the same bytes."""
    from twinsync.logs.mcap_log import json_bytes

    t, a, b, c = floats
    for msg in (wire.ErrorSample(plant, k, t, a, b, c), wire.ErrorSample(plant, k, 1, a, b, 2),
                wire.AlarmEvent(plant, "kalman", k, t, True, None, abs(a))):
        assert wire.logged_json(msg) == json_bytes(wire.to_obj(msg))


@settings(max_examples=30)
@given(st.lists(st.tuples(kk, finite, finite, finite, finite | st.integers(-5, 5), st.booleans()), max_size=12))
def test_a_batch_of_messages_is_the_batch_of_their_encodings(rows: list) -> None:
    """encode_messages_batch (one strict decode of the array) writes the bytes of encode_batch over encode() of each,
    an int in a float field written as encode writes it (1.0) and numpy floats as Python's."""
    import numpy as np

    ups = [UplinkSample("p1", k, t, np.float64(u), y, 7) for k, t, u, y, _, _ in rows]
    truths = [wire.TruthSample("p1", k, t, y, u, u, y, sp, off) for k, t, u, y, sp, off in rows]
    for stream, msgs in (("uplink", ups), ("truth", truths)):
        assert wire.encode_messages_batch("p1", stream, msgs) == wire.encode_batch("p1", stream,
                                                                                   [encode(m) for m in msgs])


def test_a_batch_of_messages_refuses_what_encode_refuses():
    good = UplinkSample("p1", 0, 0.0, 0.1, 0.2, 7)
    with pytest.raises(ValueError) as alone:
        encode(UplinkSample("p1", 1, 0.01, math.nan, 0.2, 7))
    with pytest.raises(ValueError) as batched:
        wire.encode_messages_batch("p1", "uplink", [good, UplinkSample("p1", 1, 0.01, math.nan, 0.2, 7)])
    assert str(batched.value) == str(alone.value)


def test_the_link_cloud_and_twin_batches_are_the_batches_of_their_encodings():
    """encode_messages_batch on the lockstep proxy's and twin's streams (LinkEvent, CloudFrame with its Delivered
    packets, TwinSample with None fields): the bytes of encode_batch over encode, and encode's refusals."""
    import msgspec
    import numpy as np

    from twinsync.wire.messages import CloudFrame, Delivered, LinkEvent, TwinSample, encode_batch, encode_messages_batch

    twins = [TwinSample("p0", "kalman", k, k * 0.01, 0.1 * k - 0.3, k - 4 if k > 4 else None, 10**18 + k,
                        None if k < 3 else 0.5 / (k + 1), None if k < 3 else 1e-3 * k, k % 7 == 0, False)
             for k in range(40)]
    links = [LinkEvent("p0", k, k * 0.01, k % 5 == 0, 0.0 if k % 5 == 0 else 0.04, 10**18 + k,
                       None if k % 5 == 0 else 10**18 + k + 4 * 10**7, "random" if k % 5 == 0 else None,
                       0 if k % 5 == 0 else 1 + (k % 11 == 0), int(k % 13 == 0)) for k in range(40)]
    frames = [CloudFrame("p0", k, tuple(Delivered(j, j * 0.01, 0.2, -0.1 * j, 10**18 + j, 10**18 + k, j * 977)
                                        for j in range(max(0, k - 5), k - 3))) for k in range(40)]
    replace = msgspec.structs.replace
    odd = [replace(twins[5], y=1), replace(twins[6], y=np.float64(0.25)), replace(twins[7], t=np.float32(0.07))]
    for msgs in (twins, links, frames, odd, twins[:1], []):
        assert encode_messages_batch("p0", "twin", msgs) == encode_batch("p0", "twin", [encode(m) for m in msgs])
    for bad in (replace(twins[3], y=math.nan), replace(twins[3], k=1.5)):
        with pytest.raises(ValueError) as alone:
            encode(bad)
        with pytest.raises(ValueError) as together:
            encode_messages_batch("p0", "twin", [twins[0], bad])
        assert str(together.value) == str(alone.value)
