# The hand-written wire codec as it was before the move to msgspec (common/wire.py at commit a9cd3d5), kept
# verbatim so bench/bench_wire.py can time old against new in one run and regenerate tests/data/wire_golden.json.
# Not imported by the package; do not edit.
"""The wire: Zenoh key expressions, message dataclasses, their JSON encoding and JSON Schemas.

Every message on the wire is one UTF-8 JSON object with a ``"type"`` field naming the message
(``"uplink"``, ``"truth"``, ``"cloud"``, ``"link"``, ``"twin"``, ``"error"``, ``"control"``), a schema version ``"v"``
(:data:`WIRE_VERSION`) and the message's fields, nothing else. JSON because Foxglove plots
jsonschema-encoded JSON directly, it is self-describing, and Python's float repr round-trips float64
exactly (bit-identical replays rely on that). NaN and infinities are rejected at both ends.

Decoding validates strictly (missing, extra and mistyped fields, bool is not int, int is accepted for
float) with one validator per dataclass, built once at import from the dataclass fields.

Times: ``t`` is s since run start (sample time ``k * Ts``); ``*_ns`` are Unix-epoch ns (``time.time_ns()``).
"""

from __future__ import annotations

import dataclasses
import json
import math
import operator
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypeVar, overload

WIRE_VERSION = 1
"""Schema version carried in every top-level message as ``v``."""

_BAD_ID_CHARS = frozenset("/*$?#")


class WireError(ValueError):
    """A payload that is not a valid message of this wire version (one-line message)."""


def check_id(value: str, what: str) -> str:
    """Return ``value`` if it is usable as one key-expression chunk, else raise ValueError naming it."""
    if (
        not isinstance(value, str)
        or not value
        or any(c in _BAD_ID_CHARS or c.isspace() for c in value)
    ):
        raise ValueError(f"invalid {what} {value!r}: must be non-empty, without '/*$?#' or whitespace")
    return value


@dataclass(frozen=True)
class Keys:
    """Key expressions of one plant's run, ``{namespace}/{plant}/...``."""

    namespace: str = "twinsync"
    plant: str = "p0"

    def __post_init__(self) -> None:
        check_id(self.namespace, "namespace")
        check_id(self.plant, "plant id")

    @property
    def prefix(self) -> str:
        """``{namespace}/{plant}``."""
        return f"{self.namespace}/{self.plant}"

    @property
    def uplink(self) -> str:
        """Plant -> proxy: input u and measured y (:class:`UplinkSample`)."""
        return f"{self.prefix}/uplink"

    @property
    def truth(self) -> str:
        """Plant -> evaluator: ground truth (:class:`TruthSample`)."""
        return f"{self.prefix}/truth"

    @property
    def cloud(self) -> str:
        """Proxy -> twin: delivered packets (:class:`CloudFrame`)."""
        return f"{self.prefix}/cloud"

    @property
    def link(self) -> str:
        """Proxy -> evaluator: per-packet fate including loss marks (:class:`LinkEvent`)."""
        return f"{self.prefix}/link"

    @property
    def twin(self) -> str:
        """Twin -> evaluator: twin output y' (:class:`TwinSample`)."""
        return f"{self.prefix}/twin"

    def control(self, name: str) -> str:
        """Run control channel, e.g. ``"start"``, ``"end"``, ``"done"`` (:class:`Control`)."""
        return f"{self.prefix}/control/{check_id(name, 'control name')}"

    @property
    def control_all(self) -> str:
        """Every control channel of this plant."""
        return f"{self.prefix}/control/*"

    def alive(self, service: str) -> str:
        """Liveliness token key of one service."""
        return f"{self.prefix}/alive/{check_id(service, 'service name')}"

    @property
    def alive_all(self) -> str:
        """Every liveliness token of this plant."""
        return f"{self.prefix}/alive/*"


def _f(doc: str, **kwargs: Any) -> Any:
    """A dataclass field documented (with units) for the JSON Schema."""
    return field(metadata={"doc": doc}, **kwargs)


_V_DOC = f"wire schema version (always {WIRE_VERSION})"
_PLANT_DOC = "plant id"
_K_DOC = "sample index (0-based)"
_T_DOC = "sample time, s since run start"


@dataclass(frozen=True, slots=True)
class UplinkSample:
    """Plant -> proxy: one sample as the plant sends it (input and measured output)."""

    TYPE: ClassVar[str] = "uplink"
    plant: str = _f(_PLANT_DOC)
    k: int = _f(_K_DOC)
    t: float = _f(_T_DOC)
    u: float = _f("input: servo gear angle command, rad")
    y: float = _f("measured ball position, m")
    sent_ns: int = _f("time the plant sent the sample, Unix ns")
    v: int = _f(_V_DOC, default=WIRE_VERSION)


@dataclass(frozen=True, slots=True)
class TruthSample:
    """Plant -> evaluator: ground truth of one sample."""

    TYPE: ClassVar[str] = "truth"
    plant: str = _f(_PLANT_DOC)
    k: int = _f(_K_DOC)
    t: float = _f(_T_DOC)
    r: float = _f("true ball position, m")
    rdot: float = _f("true ball velocity, m/s")
    u: float = _f("input: servo gear angle command, rad")
    y: float = _f("measured ball position, m")
    setpoint: float = _f("position setpoint, m")
    off_beam: bool = _f("ball is beyond either end of the beam")
    v: int = _f(_V_DOC, default=WIRE_VERSION)


@dataclass(frozen=True, slots=True)
class Delivered:
    """One packet the proxy delivered to the twin (an element of :class:`CloudFrame`, no type/v)."""

    k: int = _f(_K_DOC)
    t: float = _f(_T_DOC)
    u: float = _f("input: servo gear angle command, rad")
    y: float = _f("measured ball position, m")
    sent_ns: int = _f("time the plant sent the sample, Unix ns")
    arrival_ns: int = _f("time the packet is delivered (after the link delay), Unix ns")


@dataclass(frozen=True, slots=True)
class CloudFrame:
    """Proxy -> twin. Lockstep: one frame per tick (``tick`` = sample index, packets possibly empty);
    real time: one frame per delivered packet with ``tick=None``."""

    TYPE: ClassVar[str] = "cloud"
    plant: str = _f(_PLANT_DOC)
    tick: int | None = _f("lockstep tick (sample index), null in real time")
    packets: tuple[Delivered, ...] = _f("packets delivered at this tick, oldest first")
    v: int = _f(_V_DOC, default=WIRE_VERSION)


@dataclass(frozen=True, slots=True)
class LinkEvent:
    """Proxy -> evaluator: the fate of one uplink packet on the impaired cloud link."""

    TYPE: ClassVar[str] = "link"
    plant: str = _f(_PLANT_DOC)
    k: int = _f(_K_DOC)
    t: float = _f(_T_DOC)
    lost: bool = _f("packet dropped by the link model")
    delay_s: float = _f("link delay drawn for the packet, s")
    sent_ns: int = _f("time the plant sent the sample, Unix ns")
    arrival_ns: int | None = _f("time the packet is delivered, Unix ns; null if lost")
    v: int = _f(_V_DOC, default=WIRE_VERSION)


@dataclass(frozen=True, slots=True)
class TwinSample:
    """Twin -> evaluator: the twin's output y' for one sample."""

    TYPE: ClassVar[str] = "twin"
    plant: str = _f(_PLANT_DOC)
    arch: str = _f("twin architecture name")
    k: int = _f(_K_DOC)
    t: float = _f(_T_DOC)
    y: float = _f("twin output y' (estimated ball position), m")
    latest_k: int | None = _f("newest plant sample index the twin had, null if none yet")
    sent_ns: int = _f("time the twin sent the sample, Unix ns")
    v: int = _f(_V_DOC, default=WIRE_VERSION)


@dataclass(frozen=True, slots=True)
class ErrorSample:
    """Evaluator (logged, not published): the synchronization error of one sample, e = y - y'."""

    TYPE: ClassVar[str] = "error"
    plant: str = _f(_PLANT_DOC)
    k: int = _f(_K_DOC)
    t: float = _f(_T_DOC)
    e_true: float = _f("true position minus twin output, m")
    e_measured: float = _f("measured position minus twin output, m")
    band: float = _f("2 % of |true position|, m (the settling band)")
    v: int = _f(_V_DOC, default=WIRE_VERSION)


@dataclass(frozen=True, slots=True)
class Control:
    """Run control (start / end / done); ``body`` is a free JSON object."""

    TYPE: ClassVar[str] = "control"
    plant: str = _f(_PLANT_DOC)
    kind: str = _f("control kind, e.g. start, end, done")
    body: dict[str, Any] = _f("free JSON object")
    v: int = _f(_V_DOC, default=WIRE_VERSION)


Message = UplinkSample | TruthSample | CloudFrame | LinkEvent | TwinSample | ErrorSample | Control
MESSAGE_TYPES: tuple[type, ...] = (UplinkSample, TruthSample, CloudFrame, LinkEvent, TwinSample, ErrorSample,
                                   Control)
M = TypeVar("M", UplinkSample, TruthSample, CloudFrame, LinkEvent, TwinSample, ErrorSample, Control)

# ---------------------------------------------------------------------------------------------------
# Per-class codecs, built once from the dataclass fields.

_Check = Callable[[Any, str], Any]  # (value, "where") -> validated value, raises WireError
_Conv = Callable[[Any, str], Any]  # (value, "where") -> JSON-ready value, raises ValueError


def _tname(x: Any) -> str:
    if x is None:
        return "null"
    t = type(x)
    return t.__name__ if t.__module__ == "builtins" else f"{t.__module__}.{t.__qualname__}"


def _chk_int(x: Any, where: str) -> int:
    if type(x) is int:
        return x
    raise WireError(f"{where} must be int, got {_tname(x)}")


def _chk_float(x: Any, where: str) -> float:
    if type(x) is float:
        if x - x == 0.0:  # finite
            return x
        raise WireError(f"{where} is not finite ({x})")
    if type(x) is int:
        try:
            return float(x)
        except OverflowError:
            raise WireError(f"{where} is out of float range") from None
    raise WireError(f"{where} must be float, got {_tname(x)}")


def _chk_str(x: Any, where: str) -> str:
    if type(x) is str:
        return x
    raise WireError(f"{where} must be str, got {_tname(x)}")


def _chk_bool(x: Any, where: str) -> bool:
    if type(x) is bool:
        return x
    raise WireError(f"{where} must be bool, got {_tname(x)}")


def _chk_dict(x: Any, where: str) -> dict[str, Any]:
    if type(x) is dict:
        return x
    raise WireError(f"{where} must be a JSON object, got {_tname(x)}")


def _chk_optional(inner: _Check) -> _Check:
    def chk(x: Any, where: str) -> Any:
        return None if x is None else inner(x, where)

    return chk


def _conv_int(x: Any, where: str) -> int:
    if type(x) is int:
        return x
    if isinstance(x, bool):
        raise ValueError(f"{where} must be int, got bool")
    try:
        return operator.index(x)  # numpy integers
    except TypeError:
        raise ValueError(f"{where} must be int, got {_tname(x)}") from None


def _conv_float(x: Any, where: str) -> float:
    if type(x) is not float:
        if isinstance(x, bool) or not isinstance(x, (int, float)) and not hasattr(x, "__float__"):
            raise ValueError(f"{where} must be float, got {_tname(x)}")
        x = float(x)
    if not math.isfinite(x):
        raise ValueError(f"{where} is not finite ({x})")
    return x


def _conv_str(x: Any, where: str) -> str:
    if type(x) is str:
        return x
    raise ValueError(f"{where} must be str, got {_tname(x)}")


def _conv_bool(x: Any, where: str) -> bool:
    if type(x) is not bool and getattr(getattr(x, "dtype", None), "kind", None) == "b":  # numpy bool
        x = bool(x)
    if type(x) is bool:
        return x
    raise ValueError(f"{where} must be bool, got {_tname(x)}")


def _conv_dict(x: Any, where: str) -> dict[str, Any]:
    if not isinstance(x, dict):
        raise ValueError(f"{where} must be a dict, got {_tname(x)}")
    return x


def _conv_optional(inner: _Conv) -> _Conv:
    def conv(x: Any, where: str) -> Any:
        return None if x is None else inner(x, where)

    return conv


@dataclass(frozen=True)
class _Codec:
    cls: type
    name: str  # "uplink message" / "Delivered"
    names: tuple[str, ...]
    name_set: frozenset[str]
    checks: tuple[tuple[str, _Check, str], ...]  # (field, checker, "where" for error messages)
    convs: tuple[tuple[str, _Conv, str], ...]
    schemas: tuple[tuple[str, dict[str, Any]], ...]

    def from_obj(self, d: dict[str, Any], ignore: frozenset[str] = frozenset()) -> Any:
        vals: dict[str, Any] = {}
        for fname, chk, where in self.checks:
            try:
                x = d[fname]
            except KeyError:
                raise WireError(f"{self.name}: missing field {fname!r}") from None
            vals[fname] = chk(x, where)
        if len(d) != len(self.checks) + len(ignore):
            extra = sorted(set(d) - self.name_set - ignore)
            raise WireError(f"{self.name}: unexpected field(s) {', '.join(map(repr, extra))}")
        return self.cls(**vals)

    def to_obj(self, msg: Any) -> dict[str, Any]:
        return {fname: conv(getattr(msg, fname), where) for fname, conv, where in self.convs}


_SCALARS: dict[Any, tuple[_Check, _Conv, dict[str, Any]]] = {
    int: (_chk_int, _conv_int, {"type": "integer"}),
    float: (_chk_float, _conv_float, {"type": "number"}),
    str: (_chk_str, _conv_str, {"type": "string"}),
    bool: (_chk_bool, _conv_bool, {"type": "boolean"}),
}


def _field_codec(hint: Any, doc: str) -> tuple[_Check, _Conv, dict[str, Any]]:
    if hint in _SCALARS:
        chk, conv, sch = _SCALARS[hint]
        return chk, conv, {**sch, "description": doc}
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (types.UnionType, typing.Union) and len(args) == 2 and type(None) in args:
        (inner,) = [a for a in args if a is not type(None)]
        chk, conv, sch = _SCALARS[inner]
        return _chk_optional(chk), _conv_optional(conv), {"type": [sch["type"], "null"], "description": doc}
    if origin is dict or hint is dict:
        return _chk_dict, _conv_dict, {"type": "object", "description": doc}
    if origin is tuple and len(args) == 2 and args[1] is Ellipsis and dataclasses.is_dataclass(args[0]):
        sub = _build_codec(args[0], args[0].__name__)

        def chk(x: Any, where: str) -> tuple[Any, ...]:
            if type(x) is not list:
                raise WireError(f"{where} must be a JSON array, got {_tname(x)}")
            out = []
            for e in x:
                if type(e) is not dict:
                    raise WireError(f"{where} elements must be JSON objects, got {_tname(e)}")
                out.append(sub.from_obj(e))
            return tuple(out)

        def conv(x: Any, where: str) -> list[dict[str, Any]]:
            if not isinstance(x, (tuple, list)):
                raise ValueError(f"{where} must be a tuple, got {_tname(x)}")
            out = []
            for e in x:
                if not isinstance(e, sub.cls):
                    raise ValueError(f"{where} elements must be {sub.cls.__name__}, got {_tname(e)}")
                out.append(sub.to_obj(e))
            return out

        return chk, conv, {"type": "array", "description": doc, "items": _object_schema(sub, {})}
    raise TypeError(f"unsupported wire field type {hint!r}")


def _build_codec(cls: type, name: str) -> _Codec:
    hints = typing.get_type_hints(cls)
    checks, convs, schemas = [], [], []
    for f in dataclasses.fields(cls):
        chk, conv, sch = _field_codec(hints[f.name], f.metadata.get("doc", ""))
        where = f"{name}: field {f.name!r}"
        checks.append((f.name, chk, where))
        convs.append((f.name, conv, where))
        schemas.append((f.name, sch))
    names = tuple(n for n, _, _ in checks)
    return _Codec(cls, name, names, frozenset(names), tuple(checks), tuple(convs), tuple(schemas))


def _object_schema(codec: _Codec, head: dict[str, Any]) -> dict[str, Any]:
    props = {**head, **dict(codec.schemas)}
    return {
        "type": "object",
        "title": codec.cls.__name__,
        "description": (codec.cls.__doc__ or "").split("\n")[0].strip(),
        "properties": props,
        "required": list(props),
        "additionalProperties": False,
    }


_CODECS: dict[type, _Codec] = {c: _build_codec(c, f"{c.TYPE} message") for c in MESSAGE_TYPES}
_BY_TYPE: dict[str, _Codec] = {c.TYPE: _CODECS[c] for c in MESSAGE_TYPES}
_TYPE_AND_V = frozenset({"type"})


def _reject_constant(name: str) -> Any:
    raise WireError(f"payload is not JSON: non-finite number {name}")


_DECODER = json.JSONDecoder(parse_constant=_reject_constant)
_ENCODER = json.JSONEncoder(allow_nan=False, separators=(",", ":"), ensure_ascii=False)

# ---------------------------------------------------------------------------------------------------
# Public API


def to_obj(msg: Message) -> dict[str, Any]:
    """The JSON object of ``msg`` (``{"type": ..., "v": ..., fields...}``); ValueError if not encodable."""
    codec = _CODECS.get(type(msg))
    if codec is None:
        raise ValueError(f"not a wire message: {_tname(msg)}")
    return {"type": codec.cls.TYPE, **codec.to_obj(msg)}


def encode(msg: Message) -> bytes:
    """UTF-8 JSON of ``msg``. ValueError on NaN/inf or a mistyped field."""
    obj = to_obj(msg)
    try:
        return _ENCODER.encode(obj).encode("utf-8")
    except (TypeError, ValueError) as e:  # only a Control body can get here
        raise ValueError(f"{obj['type']} message is not encodable as JSON: {e}") from None


@overload
def from_obj(obj: Any, expected: type[M]) -> M: ...
@overload
def from_obj(obj: Any, expected: None = None) -> Message: ...
def from_obj(obj: Any, expected: type | None = None) -> Any:
    """Validate a decoded JSON value and build its message; WireError naming the problem."""
    if type(obj) is not dict:
        raise WireError(f"payload is not a JSON object (got {_tname(obj)})")
    try:
        tname = obj["type"]
    except KeyError:
        raise WireError("message has no 'type' field") from None
    codec = _BY_TYPE.get(tname) if type(tname) is str else None
    if codec is None:
        raise WireError(f"unknown message type {tname!r}")
    if expected is not None and codec.cls is not expected:
        exp = getattr(expected, "TYPE", getattr(expected, "__name__", str(expected)))
        raise WireError(f"expected a {exp} message, got {tname}")
    v = obj.get("v", None)
    if v is None:
        raise WireError(f"{codec.name}: missing field 'v'")
    if v != WIRE_VERSION or type(v) is not int:
        raise WireError(f"unsupported wire version {v!r} (expected {WIRE_VERSION})")
    return codec.from_obj(obj, _TYPE_AND_V)


@overload
def decode(payload: bytes | bytearray | memoryview, expected: type[M]) -> M: ...
@overload
def decode(payload: bytes | bytearray | memoryview, expected: None = None) -> Message: ...
def decode(payload: bytes | bytearray | memoryview, expected: type | None = None) -> Any:
    """Parse and validate one payload; ``expected`` restricts the message class. Raises WireError."""
    try:
        text = payload.decode("utf-8") if type(payload) is bytes else bytes(payload).decode("utf-8")
    except UnicodeDecodeError as e:
        raise WireError(f"payload is not UTF-8 ({e.reason} at byte {e.start})") from None
    except (TypeError, AttributeError):
        raise WireError(f"payload must be bytes, got {_tname(payload)}") from None
    try:
        obj = _DECODER.decode(text)
    except json.JSONDecodeError as e:
        raise WireError(f"payload is not JSON ({e.msg} at line {e.lineno} column {e.colno})") from None
    except RecursionError:
        raise WireError("payload is not JSON we accept (nested too deeply)") from None
    return from_obj(obj, expected)


def message_type(cls: type) -> str:
    """The ``"type"`` string of a message class."""
    if cls not in _CODECS:
        raise ValueError(f"not a wire message class: {cls!r}")
    return cls.TYPE


def schema_name(cls: type) -> str:
    """Name of the message's JSON Schema (e.g. for MCAP): ``twinsync.UplinkSample``."""
    message_type(cls)
    return f"twinsync.{cls.__name__}"


def json_schema(cls: type) -> dict[str, Any]:
    """JSON Schema (draft 2020-12) of one top-level message class; descriptions carry units."""
    codec = _CODECS.get(cls)
    if codec is None:
        raise ValueError(f"not a wire message class: {cls!r}")
    head = {"type": {"type": "string", "const": cls.TYPE, "description": "message type"}}
    schema = _object_schema(codec, head)
    schema["properties"]["v"] = {**schema["properties"]["v"], "const": WIRE_VERSION}
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", **schema}


__all__ = [
    "WIRE_VERSION",
    "Control",
    "CloudFrame",
    "Delivered",
    "Keys",
    "LinkEvent",
    "MESSAGE_TYPES",
    "Message",
    "TruthSample",
    "TwinSample",
    "UplinkSample",
    "WireError",
    "check_id",
    "decode",
    "encode",
    "from_obj",
    "json_schema",
    "message_type",
    "schema_name",
    "to_obj",
]
