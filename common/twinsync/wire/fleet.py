"""A fleet's wire: one message per stage and tick for the whole fleet, column-wise (column i is the fleet's plant i,
in the order of the start message's ``plants``), on the keys ``<namespace>/fleet/<stage>``.

One message per tick rather than one per plant: the per-message cost (encode, Zenoh put, the subscriber's Python
callback, decode, an MCAP record) is paid once per tick, not N times (``bench/bench_fleet.py`` measures both).
Strict like :mod:`twinsync.wire.messages` (msgspec: unknown fields, a wrong type, NaN or an infinity refused; columns of
unequal length refused by :func:`decode`); Foxglove plots a plant as ``/fleet/truth.r[3]``.
"""

from __future__ import annotations

from typing import Annotated, Any, ClassVar, NamedTuple

import msgspec
import numpy as np
from msgspec import Meta

from twinsync.wire.messages import Delivered, WireError, check_id

_FMAX = 1.7976931348623157e308
_F = Annotated[float, Meta(ge=-_FMAX, le=_FMAX)]
_K = Annotated[int, Meta(ge=0)]
FloatCol = tuple[_F, ...]
_K64 = Annotated[int, Meta(ge=0, le=2**63 - 1)]  # (a cloud frame's columns decode into int64 arrays)
_I64 = Annotated[int, Meta(ge=-(2**63), le=2**63 - 1)]


class _FleetMessage(msgspec.Struct, frozen=True, forbid_unknown_fields=True, tag_field="type", gc=False):
    TYPE: ClassVar[str]
    COLUMNS: ClassVar[tuple[str, ...]] = ()


class FleetUplink(_FleetMessage, tag="fleet_uplink"):
    """Plant process -> proxy: every plant's sample k (input u, rad; measured y, m); ``t`` s, ``sent_ns`` Unix ns."""

    k: _K
    t: _F
    sent_ns: int
    u: FloatCol
    y: FloatCol
    COLUMNS: ClassVar[tuple[str, ...]] = ("u", "y")


class FleetTruth(_FleetMessage, tag="fleet_truth"):
    """Plant process -> evaluator: every plant's ground truth of sample k (m, m/s, rad)."""

    k: _K
    t: _F
    r: FloatCol
    rdot: FloatCol
    u: FloatCol
    y: FloatCol
    setpoint: FloatCol
    off_beam: tuple[bool, ...]
    COLUMNS: ClassVar[tuple[str, ...]] = ("r", "rdot", "u", "y", "setpoint", "off_beam")


class FleetLink(_FleetMessage, tag="fleet_link"):
    """Proxy -> evaluator: every plant's uplink packet k's fate (as :class:`twinsync.wire.messages.LinkEvent`, per
    column)."""

    k: _K
    t: _F
    sent_ns: int
    lost: tuple[bool, ...]
    delay_s: FloatCol
    arrival_ns: tuple[int | None, ...]
    cause: tuple[str | None, ...]
    copies: tuple[int, ...]
    corrupted: tuple[int, ...]
    COLUMNS: ClassVar[tuple[str, ...]] = ("lost", "delay_s", "arrival_ns", "cause", "copies", "corrupted")


class FleetCloud(_FleetMessage, tag="fleet_cloud"):
    """Proxy -> twin process: packets delivered (lockstep: the frame of tick ``tick``, one per tick, possibly empty;
    real time: what the proxy released at once, ``tick`` null), column-wise: packet j is plant ``plant[j]`` (fleet
    index), sample ``k[j]`` (``t`` s, ``u`` rad, ``y`` m, ``sent_ns``, ``arrival_ns`` Unix ns, ``crc`` as
    :class:`twinsync.wire.messages.Delivered`; null: none computed). :meth:`arrays` gives the columns as numpy
    arrays."""

    tick: int | None
    plant: tuple[Annotated[int, Meta(ge=0)], ...]
    k: tuple[_K64, ...]
    t: FloatCol
    u: FloatCol
    y: FloatCol
    sent_ns: tuple[_I64, ...]
    arrival_ns: tuple[_I64, ...]
    crc: tuple[int | None, ...]
    COLUMNS: ClassVar[tuple[str, ...]] = ()
    PACKET_COLUMNS: ClassVar[tuple[str, ...]] = ("plant", "k", "t", "u", "y", "sent_ns", "arrival_ns", "crc")

    def arrays(self) -> CloudColumns:
        """The packet columns as numpy arrays (plant, k, sent_ns, arrival_ns int64; t, u, y float64)."""
        i64 = np.int64
        return CloudColumns(np.array(self.plant, i64), np.array(self.k, i64), np.array(self.t), np.array(self.u),
                            np.array(self.y), np.array(self.sent_ns, i64), np.array(self.arrival_ns, i64))

    def packets(self) -> list[Delivered]:
        """The packets as :class:`twinsync.wire.messages.Delivered` (one core per plant)."""
        return [Delivered(*p) for p in zip(self.k, self.t, self.u, self.y, self.sent_ns, self.arrival_ns, self.crc,
                                           strict=True)]

    @classmethod
    def of(cls, tick: int | None, plant, k, t, u, y, sent_ns, arrival_ns, crc=None) -> FleetCloud:
        """A frame from its columns (sequences or arrays; ``crc`` None: none computed for any packet)."""
        col = (lambda v: tuple(v.tolist()) if isinstance(v, np.ndarray) else tuple(v))  # noqa: E731
        n = len(plant)
        return cls(tick, col(plant), col(k), col(t), col(u), col(y), col(sent_ns), col(arrival_ns),
                   (None,) * n if crc is None else col(crc))


class CloudColumns(NamedTuple):
    """A cloud frame's packet columns (:meth:`FleetCloud.arrays`; the packets a fleet proxy releases at once,
    :meth:`FleetCloud.of` takes them): plant index, k, sent_ns, arrival_ns int64; t s, u rad, y m float64; ``crc``
    None: none computed (:meth:`FleetCloud.arrays` leaves it out)."""

    plant: np.ndarray
    k: np.ndarray
    t: np.ndarray
    u: np.ndarray
    y: np.ndarray
    sent_ns: np.ndarray
    arrival_ns: np.ndarray
    crc: np.ndarray | None = None

    @staticmethod
    def empty() -> CloudColumns:
        i, f = np.zeros(0, np.int64), np.zeros(0)
        return CloudColumns(i, i, f, f, f, i, i, None)

    def select(self, rows: np.ndarray) -> CloudColumns:
        """The packets at ``rows`` (an index or mask array)."""
        return CloudColumns(*(None if c is None else c[rows] for c in self))


class FleetTwin(_FleetMessage, tag="fleet_twin"):
    """Twin process -> evaluator: every twin's output y'_k (m), the newest sample it had (-1: none), its health,
    estimated sync error (m; null: cannot tell) and sync alarm; ``sent_ns`` Unix ns."""

    arch: str
    k: _K
    t: _F
    sent_ns: int
    y: FloatCol
    latest_k: tuple[int, ...]
    health: tuple[_F | None, ...]
    sync_est: tuple[_F | None, ...]
    alarm: tuple[bool, ...]
    COLUMNS: ClassVar[tuple[str, ...]] = ("y", "latest_k", "health", "sync_est", "alarm")


class FleetTwinPart(_FleetMessage, tag="fleet_twin_part"):
    """A sharded fleet's twin process (worker ``worker``) -> evaluator: the twins of the buckets ``buckets`` it
    ticked at tick k (one part per worker and tick: every bucket it serves), as :class:`FleetTwin` for those buckets'
    plants (``plant``: fleet indices, bucket after bucket in the order of ``buckets``, each bucket's plants in the
    fleet's order); on ``<namespace>/fleet/twin/<worker>``."""

    arch: str
    worker: Annotated[str, Meta(min_length=1, max_length=64)]
    buckets: tuple[Annotated[int, Meta(ge=0)], ...]
    k: _K
    t: _F
    sent_ns: int
    plant: tuple[Annotated[int, Meta(ge=0)], ...]
    y: FloatCol
    latest_k: tuple[int, ...]
    health: tuple[_F | None, ...]
    sync_est: tuple[_F | None, ...]
    alarm: tuple[bool, ...]
    COLUMNS: ClassVar[tuple[str, ...]] = ()
    PART_COLUMNS: ClassVar[tuple[str, ...]] = ("y", "latest_k", "health", "sync_est", "alarm")


class FleetError(_FleetMessage, tag="fleet_error"):
    """Evaluator (logged): every plant's synchronization error at sample k, e = r - y' and y - y' (m), and the 2 %
    band (m); NaN-free: a plant without both truth and twin output at k is null."""

    k: _K
    t: _F
    e_true: tuple[_F | None, ...]
    e_measured: tuple[_F | None, ...]
    band: tuple[_F | None, ...]
    COLUMNS: ClassVar[tuple[str, ...]] = ("e_true", "e_measured", "band")


FLEET_TYPES: tuple[type, ...] = (FleetUplink, FleetTruth, FleetLink, FleetCloud, FleetTwin, FleetTwinPart, FleetError)
for _c in FLEET_TYPES:
    _c.TYPE = _c.__struct_config__.tag
STAGES = {FleetUplink: "uplink", FleetTruth: "truth", FleetLink: "link", FleetCloud: "cloud", FleetTwin: "twin"}
CLASS_OF_STAGE = {s: c for c, s in STAGES.items()}
TOPICS = {FleetUplink: "/fleet/uplink", FleetTruth: "/fleet/truth", FleetLink: "/fleet/link",
          FleetCloud: "/fleet/cloud", FleetTwin: "/fleet/twin", FleetTwinPart: "/fleet/twin_part",
          FleetError: "/fleet/error"}

_ENC = msgspec.json.Encoder()
_DEC = {c: msgspec.json.Decoder(c) for c in FLEET_TYPES}


def key(namespace: str, fleet: str, stage: str, bucket: int | None = None) -> str:
    """``<namespace>/<fleet>/<stage>``, or (a sharded fleet's cloud stream) ``.../<stage>/<bucket>``."""
    base = f"{check_id(namespace, 'namespace')}/{check_id(fleet, 'fleet id')}/{stage}"
    return base if bucket is None else f"{base}/{bucket}"


def stage_of(suffix: str) -> tuple[type | None, int | str | None]:
    """The message class and bucket or worker of a key's suffix after ``<namespace>/<fleet>/`` (None, None: not a
    stage); ``cloud/<b>`` (b a whole number: the bucket) and ``twin/<w>`` (w a worker id) are a sharded fleet's."""
    stage, _, rest = suffix.partition("/")
    if not rest:
        return CLASS_OF_STAGE.get(stage), None
    if stage == "cloud" and rest.isdigit() and len(rest) < 7:
        return FleetCloud, int(rest)
    if stage == "twin" and 0 < len(rest) <= 64 and "/" not in rest:
        return FleetTwinPart, rest
    return None, None


def encode(msg: _FleetMessage) -> bytes:
    return _ENC.encode(msg)


def decode(payload: bytes, cls: type, n: int | None = None) -> Any:
    """A ``cls`` message; WireError (one line) for a malformed one or (with ``n``) columns not ``n`` long."""
    try:
        msg = _DEC[cls].decode(payload)
    except msgspec.DecodeError as exc:
        raise WireError(f"bad {cls.TYPE} message: {str(exc)[:200]}") from None
    if n is not None:
        for name in cls.COLUMNS:
            if len(getattr(msg, name)) != n:
                raise WireError(f"{cls.TYPE} message: column {name} has {len(getattr(msg, name))} entries, not {n}")
    if cls is FleetCloud:
        m = len(msg.plant)
        if any(len(getattr(msg, c)) != m for c in cls.PACKET_COLUMNS) or (n is not None and max(msg.plant, default=-1)
                                                                          >= n):
            raise WireError("fleet_cloud message: columns of unequal length, or a plant index beyond the fleet")
    if cls is FleetTwinPart:
        m = len(msg.plant)
        wrong = any(len(getattr(msg, c)) != m for c in cls.PART_COLUMNS)
        if wrong or (n is not None and max(msg.plant, default=-1) >= n):
            raise WireError("fleet_twin_part message: columns do not match its plants or the fleet")
    return msg


def schema_for(cls: type) -> tuple[str, dict]:
    """The MCAP schema (name, JSON Schema) of a fleet message type."""
    (schema,), defs = msgspec.json.schema_components([cls], ref_template="#/$defs/{name}")
    schema = defs.get(cls.__name__, schema)
    if defs:
        schema = {**schema, "$defs": {k: v for k, v in defs.items() if k != cls.__name__}}
    return f"twinsync.{cls.__name__}", schema


__all__ = ["CLASS_OF_STAGE", "CloudColumns", "FLEET_TYPES", "FleetCloud", "FleetError", "FleetLink", "FleetTruth",
           "FleetTwin", "FleetTwinPart", "FleetUplink", "FloatCol", "STAGES", "TOPICS", "decode", "encode", "key",
           "schema_for", "stage_of"]
