"""The wire: Zenoh key expressions, message types, their JSON encoding and JSON Schemas.

Every message on the wire is one UTF-8 JSON object with a ``"type"`` field naming the message
(``"uplink"``, ``"truth"``, ``"cloud"``, ``"link"``, ``"twin"``, ``"error"``, ``"alarm"``, ``"fault"``, ``"net"``,
``"control"``,
``"uplink_batch"``), a schema version ``"v"`` (:data:`WIRE_VERSION`) and the message's fields, nothing else. JSON
because Foxglove plots jsonschema-encoded JSON directly and it is self-describing; floats are written in the
shortest form that reads back as the same float64 (bit-identical replays rely on that). NaN and infinities are
rejected at both ends.

The messages are frozen :class:`msgspec.Struct` types, tagged by ``"type"``, unknown fields forbidden: msgspec
encodes, decodes and validates them and generates their JSON Schemas. Decoding is strict (missing, extra and
mistyped fields, bool is not int, int is accepted for float, a missing or other ``v``). Encoding is checked by the
same decoder: the message is encoded, decoded back and compared, so :func:`encode` only ever emits what
:func:`decode` accepts (a NaN, which msgspec would write as ``null``, or a bool in an int field is refused; numpy
scalars and ints in float fields are written as the plain int/float the decoder returns). A Control's free body is
written by the standard library's JSON (its rules for NaN, tuples and int keys).

Times: ``t`` is s since run start (sample time ``k * Ts``); ``*_ns`` are Unix-epoch ns (``time.time_ns()``).
"""

import enum
import json
import operator
import re
import typing
from collections.abc import Iterable
from dataclasses import dataclass
from functools import cache
from typing import Annotated, Any, ClassVar, TypeVar, overload

import msgspec
import numpy as np
from msgspec import Meta

from twinsync.errors import WireError

WIRE_VERSION = 1
"""Schema version carried in every top-level message as ``v``."""

_BAD_ID_CHARS = frozenset("/*$?#")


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
    """Key expressions of one plant's run, ``{namespace}/{plant}/...`` (the run's ``namespace`` and ``plant_id``)."""

    namespace: str
    plant: str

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

    @property
    def net(self) -> str:
        """The proxy's link: its queryable (get / change the profile at run time) and its changes
        (:class:`NetChange`, proxy -> evaluator)."""
        return f"{self.prefix}/net"

    def batch(self, stream: str) -> str:
        """Lockstep: many samples of one stream in one message (:class:`Batch`), e.g. ``batch/uplink``."""
        if stream not in BATCH_STREAMS:
            raise ValueError(f"no batch stream {stream!r} (one of {', '.join(BATCH_STREAMS)})")
        return f"{self.prefix}/batch/{stream}"

    @property
    def credit(self) -> str:
        """Lockstep: the evaluator's grants to the plant (:class:`Credit`)."""
        return f"{self.prefix}/credit"

    def control(self, name: str) -> str:
        """Run control channel, e.g. ``"start"``, ``"end"``, ``"done"`` (:class:`Control`)."""
        return f"{self.prefix}/control/{check_id(name, 'control name')}"

    @property
    def control_all(self) -> str:
        """Every control channel of this plant."""
        return f"{self.prefix}/control/*"

    def rejected(self, service: str) -> str:
        """Where ``service`` publishes what it refused (:class:`Rejection`, rate-limited; the evaluator logs it)."""
        return f"{self.prefix}/rejected/{check_id(service, 'service name')}"

    @property
    def rejected_all(self) -> str:
        """Every service's rejections."""
        return f"{self.prefix}/rejected/*"

    def alive(self, service: str) -> str:
        """Liveliness token key of one service."""
        return f"{self.prefix}/alive/{check_id(service, 'service name')}"

    @property
    def alive_all(self) -> str:
        """Every liveliness token of this plant."""
        return f"{self.prefix}/alive/*"


# ---------------------------------------------------------------------------------------------------
# Field types. A float field is bounded by +-max float64: msgspec.convert (behind from_obj) then refuses NaN and
# infinities too (a JSON payload cannot carry them anyway); the bounds are left out of the published schemas.

MAX_KEY, MAX_REASON, MAX_DETAIL = 200, 64, 200  # characters of a Rejection's free-form fields

_FMAX = 1.7976931348623157e308
_Float = Annotated[float, Meta(ge=-_FMAX, le=_FMAX)]


class _Version(enum.IntEnum):
    """The ``v`` of a message built without one: equal to (and hashing as) :data:`WIRE_VERSION` and encoded as it,
    but a distinct object. msgspec fills a missing field in with its default; :func:`decode` tells a payload that
    lacks ``v`` by this object and refuses it."""

    DEFAULT = WIRE_VERSION
    __repr__ = int.__repr__


_DEFAULT_V = _Version.DEFAULT


def _doc(tp: Any, doc: str) -> Any:
    return Annotated[tp, Meta(description=doc)]


_V = _doc(int, f"wire schema version (always {WIRE_VERSION})")
_Plant = _doc(str, "plant id")
_K = _doc(int, "sample index (0-based)")
_T = _doc(_Float, "sample time, s since run start")
_U = _doc(_Float, "input: servo gear angle command, rad")
_Y = _doc(_Float, "measured ball position, m")
_SentNs = _doc(int, "time the plant sent the sample, Unix ns")


# gc=False: instances hold only scalars and tuples of such structs (no reference cycles possible), so the cyclic
# garbage collector need not track them; Control (a free dict body) and UplinkBatch keep gc on.
class _Message(msgspec.Struct, frozen=True, forbid_unknown_fields=True, tag_field="type", gc=False):
    """Base of the top-level messages (``TYPE`` is the ``"type"`` tag)."""

    TYPE: ClassVar[str]


class UplinkSample(_Message, tag="uplink"):
    """Plant -> proxy: one sample as the plant sends it (input and measured output)."""

    plant: _Plant
    k: _K
    t: _T
    u: _U
    y: _Y
    sent_ns: _SentNs
    v: _V = _DEFAULT_V


class TruthSample(_Message, tag="truth"):
    """Plant -> evaluator: ground truth of one sample."""

    plant: _Plant
    k: _K
    t: _T
    r: _doc(_Float, "true ball position, m")
    rdot: _doc(_Float, "true ball velocity, m/s")
    u: _U
    y: _Y
    setpoint: _doc(_Float, "position setpoint, m")
    off_beam: _doc(bool, "ball is beyond either end of the beam")
    v: _V = _DEFAULT_V


# omit_defaults: a packet without a CRC (none computed) is written without the field
class Delivered(msgspec.Struct, frozen=True, forbid_unknown_fields=True, gc=False, omit_defaults=True):
    """One packet the proxy delivered to the twin (an element of :class:`CloudFrame`, no type/v)."""

    k: _K
    t: _T
    u: _U
    y: _Y
    sent_ns: _SentNs
    arrival_ns: _doc(int, "time the packet is delivered (after the link delay), Unix ns")
    crc: _doc(int | None, "CRC-32 of (k, t, u, y) as the plant sent them (twinsync.link.netem.sample_crc): a packet "
                          "that fails it was corrupted on the link") = None


class CloudFrame(_Message, tag="cloud"):
    """Proxy -> twin. Lockstep: one frame per tick (``tick`` = sample index, packets possibly empty);
    real time: one frame per delivered packet with ``tick=None``."""

    plant: _Plant
    tick: _doc(int | None, "lockstep tick (sample index), null in real time")
    packets: _doc(tuple[Delivered, ...], "packets delivered at this tick, oldest first")
    v: _V = _DEFAULT_V


class LinkEvent(_Message, tag="link"):
    """Proxy -> evaluator: the fate of one uplink packet on the impaired cloud link."""

    plant: _Plant
    k: _K
    t: _T
    lost: _doc(bool, "packet dropped by the link model")
    delay_s: _doc(_Float, "link delay drawn for the packet, s")
    sent_ns: _SentNs
    arrival_ns: _doc(int | None, "time the packet is delivered, Unix ns; null if lost")
    cause: _doc(str | None, "why it was lost: random, burst, outage or queue; null if delivered") = None
    copies: _doc(int, "copies the link delivers: 0 if lost, 2 for a duplicate") = 1
    corrupted: _doc(int, "copies the link corrupted (the receiver's CRC check drops them)") = 0
    v: _V = _DEFAULT_V


class TwinSample(_Message, tag="twin"):
    """Twin -> evaluator: the twin's output y' for one sample."""

    plant: _Plant
    arch: _doc(str, "twin architecture name")
    k: _K
    t: _T
    y: _doc(_Float, "twin output y' (estimated ball position), m")
    latest_k: _doc(int | None, "newest plant sample index the twin had, null if none yet")
    sent_ns: _doc(int, "time the twin sent the sample, Unix ns")
    health: _doc(_Float | None, "the twin's sync test: estimated sync error / alarm threshold (>= 1 raises the "
                                "alarm), null while it cannot tell") = None
    sync_est: _doc(_Float | None, "the twin's estimated sync error over the last second, m (null likewise)") = None
    alarm: _doc(bool, "the twin has lost sync (its sync alarm is raised)") = False
    stale: _doc(bool, "no packet has reached the twin for longer than twin.stale_after_s: its output is a "
                      "prediction only (e.g. the proxy is down)") = False
    fault: _doc(bool, "the twin's fault detector is raised: the arriving samples are inconsistent with the "
                      "identified model (twinsync.monitor.fault)") = False
    v: _V = _DEFAULT_V


class ErrorSample(_Message, tag="error"):
    """Evaluator (logged, not published): the synchronization error of one sample, e = y - y'."""

    plant: _Plant
    k: _K
    t: _T
    e_true: _doc(_Float, "true position minus twin output, m")
    e_measured: _doc(_Float, "measured position minus twin output, m")
    band: _doc(_Float, "2 % of |true position|, m (the settling band)")
    v: _V = _DEFAULT_V


class AlarmEvent(_Message, tag="alarm"):
    """Evaluator (logged, not published): a twin's sync alarm was raised or cleared at sample k."""

    plant: _Plant
    arch: _doc(str, "twin architecture name")
    k: _K
    t: _T
    raised: _doc(bool, "true: raised (the twin lost sync); false: cleared")
    health: _doc(_Float | None, "the twin's health figure at the change (see TwinSample.health)")
    sync_est: _doc(_Float | None, "the twin's estimated sync error at the change, m")
    v: _V = _DEFAULT_V


class FaultEvent(_Message, tag="fault"):
    """Evaluator (logged, not published): a twin's fault detector was raised or cleared at sample k."""

    plant: _Plant
    arch: _doc(str, "twin architecture name")
    k: _K
    t: _T
    raised: _doc(bool, "true: raised (the samples left the identified model); false: cleared")
    v: _V = _DEFAULT_V


class NetChange(_Message, tag="net", gc=True):
    """Proxy -> evaluator: the uplink's profile from sample k on (at the start, and at each run-time change)."""

    plant: _Plant
    k: _doc(int, "first uplink sample index the profile applies to")
    t: _T
    label: _doc(str, "the link in one phrase, e.g. 'netem wifi-bursty (delay 10 ms, loss 3.0%)'")
    profile: _doc(dict[str, Any], "the whole netem profile (twinsync.link.netem.NetemProfile fields, SI units)")
    source: _doc(str, "start (the run's configuration) or set (a run-time change)")
    sent_ns: _doc(int, "time the proxy applied it, Unix ns")
    v: _V = _DEFAULT_V


class Control(_Message, tag="control", gc=True):
    """Run control (start / end / done); ``body`` is a free JSON object."""

    plant: _Plant
    kind: _doc(str, "control kind, e.g. start, end, done")
    body: _doc(dict[str, Any], "free JSON object")
    v: _V = _DEFAULT_V


class Rejection(_Message, tag="rejected"):
    """Any service -> evaluator (logged on ``/rejected``): a message the service refused, counted by reason. Sent
    for the first few of each (key, reason) and then at most once a second with the running count."""

    plant: _Plant
    service: _doc(Annotated[str, Meta(max_length=32)], "the service that refused it")
    key: _doc(Annotated[str, Meta(max_length=MAX_KEY)], "the key it came on (cut to its first characters)")
    reason: _doc(Annotated[str, Meta(max_length=MAX_REASON)], "why, as a short code of ours (e.g. duplicate, "
                                                                "future, out-of-range, malformed)")
    detail: _doc(Annotated[str, Meta(max_length=MAX_DETAIL)], "the refusal in one line (a sanitised, cut excerpt)")
    k: _doc(int | None, "the sample index concerned, null if none")
    count: _doc(int, "refusals of this key and reason by this service so far (>= 1)")
    v: _V = _DEFAULT_V


# ---------------------------------------------------------------------------------------------------
# Control bodies, typed: a Control's body stays a free JSON object on the wire (every log ever written decodes),
# and a live consumer validates it as the Struct of its kind (control_body): strict, unknown fields refused.

_MAX_SAMPLES = 10**8  # as twinsync.wire.run_start.MAX_SAMPLES (no run is longer)
_RUN_ID = "^[0-9a-f]{8,32}$"  # as twinsync.wire.run_start.RUN_ID_PATTERN (a run id)
_Text = Annotated[str, Meta(max_length=4096)]


class StartBody(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The body of a run's ``control/start``: the run's timing and the whole configuration (the plant's; a
    replay's also says what it replays)."""

    n: _doc(Annotated[int, Meta(ge=1, le=_MAX_SAMPLES)], "samples in the run")
    t0_ns: _doc(Annotated[int, Meta(ge=0)], "sample 0's time, Unix ns") = 0
    Ts: _doc(Annotated[float, Meta(gt=0, lt=3600)] | None, "wall period of a sample, s") = None
    clock: _doc(typing.Literal["realtime", "lockstep"] | None, "the run's clock") = None
    seed: _doc(Annotated[int, Meta(ge=0)] | None, "the run's seed") = None
    scenario: _doc(Annotated[str, Meta(max_length=200)] | None, "the scenario's name") = None
    config: _doc(dict[str, Any] | None, "the whole run configuration (twinsync.config.RunConfig.to_dict)") = None
    replay_of: _doc(_Text | None, "replay: the log replayed") = None
    stream: _doc(typing.Literal["uplink", "cloud"] | None, "replay: the stream replayed") = None
    speed: _doc(Annotated[float, Meta(gt=0, le=1e6)] | None, "replay: the speed-up") = None
    fleet: _doc(_Text | None, "a fleet's run: the digest of its definition (twinsync.fleet.spec)") = None
    plants: _doc(list[_Text] | None, "a fleet's run: its plant ids") = None
    run_id: _doc(Annotated[str, Meta(pattern=_RUN_ID)] | None, "the run's id (twinsync.wire.run_start.new_run_id)") \
        = None


class EndBody(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The body of the plant's ``control/end``: samples sent and where the ball left the beam."""

    n: _doc(Annotated[int, Meta(ge=0, le=_MAX_SAMPLES)], "samples sent")
    samples_off_beam: _doc(Annotated[int, Meta(ge=0, le=_MAX_SAMPLES)], "samples with the ball off the beam") = 0
    first_off_beam_s: _doc(Annotated[float, Meta(ge=0, le=_FMAX)] | None, "first time off the beam, s") = None


class DoneBody(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The body of the evaluator's ``control/done``: the log it wrote."""

    log: _doc(_Text, "the run log's path") = ""
    messages: _doc(Annotated[int, Meta(ge=0)] | None, "messages a counting sink took in (bench/replay_sink.py)") = None


CONTROL_BODIES: dict[str, type] = {"start": StartBody, "end": EndBody, "done": DoneBody}


def control_body(msg: Control) -> StartBody | EndBody | DoneBody:
    """A Control's body as the typed struct of its kind (:data:`CONTROL_BODIES`); WireError (one line) for an
    unknown kind or a body that is not that struct's."""
    cls = CONTROL_BODIES.get(msg.kind)
    if cls is None:
        raise WireError(f"control message of unknown kind {msg.kind[:40]!r} (known: {', '.join(CONTROL_BODIES)})")
    try:
        return msgspec.convert(msg.body, cls)
    except msgspec.ValidationError as e:
        raise WireError(f"control {msg.kind} body: {e}") from None
    except RecursionError:
        raise WireError(f"control {msg.kind} body is nested too deeply") from None


_COLUMNS = ("plants", "k", "t", "u", "y", "sent_ns")


class UplinkBatch(_Message, tag="uplink_batch", gc=True):
    """Plant(s) -> proxy: many uplink samples in one frame, column-wise (sample i is element i of every column).

    For a fleet (many plants' samples of one tick) or a run of one plant's samples: one message instead of many.
    :meth:`of` builds one from :class:`UplinkSample` messages, :meth:`samples` gives them back."""

    plants: _doc(tuple[str, ...], "plant id of each sample")
    k: _doc(tuple[int, ...], "sample index of each sample (0-based)")
    t: _doc(tuple[_Float, ...], "sample time of each sample, s since run start")
    u: _doc(tuple[_Float, ...], "input of each sample: servo gear angle command, rad")
    y: _doc(tuple[_Float, ...], "measured ball position of each sample, m")
    sent_ns: _doc(tuple[int, ...], "time the plant sent each sample, Unix ns")
    v: _V = _DEFAULT_V

    def __post_init__(self) -> None:
        # Columns given as lists or arrays are kept as tuples (hashable, equal to what decode returns).
        for name in _COLUMNS:
            col = getattr(self, name)
            if type(col) is not tuple:
                msgspec.structs.force_setattr(self, name, tuple(col))
        n = len(self.plants)
        if any(len(getattr(self, name)) != n for name in _COLUMNS):
            sizes = ", ".join(f"{name} {len(getattr(self, name))}" for name in _COLUMNS)
            raise ValueError(f"columns of unequal length ({sizes})")

    @classmethod
    def of(cls, samples: Iterable[UplinkSample]) -> "UplinkBatch":
        """The batch of these samples, in order."""
        s = tuple(samples)
        return cls(tuple(x.plant for x in s), tuple(x.k for x in s), tuple(x.t for x in s), tuple(x.u for x in s),
                   tuple(x.y for x in s), tuple(x.sent_ns for x in s))

    def samples(self) -> tuple[UplinkSample, ...]:
        """The batch as one :class:`UplinkSample` per sample."""
        return tuple(UplinkSample(*row) for row in zip(self.plants, self.k, self.t, self.u, self.y, self.sent_ns,
                                                      strict=True))


# ---------------------------------------------------------------------------------------------------
# Lockstep batches and credit: a run's samples B at a time on the batch keys, the plant held W samples ahead of
# the evaluator at most. Not in MESSAGE_TYPES: a batch is never logged (its items are, one MCAP message each).

BATCH_STREAMS = ("uplink", "truth", "link", "cloud", "twin")
MAX_BATCH = 10_000  # items in one batch at most (config.LockstepConfig.batch is at most this)


class Batch(msgspec.Struct, frozen=True, forbid_unknown_fields=True, tag_field="type", tag="batch", gc=False):
    """Lockstep: many messages of one stream in one (plant -> proxy and evaluator, proxy -> twin and evaluator,
    twin -> evaluator). Each item is the whole JSON of one message of the stream's type, exactly as it goes alone
    on the stream's own key: a consumer decodes and checks each on its own (a bad one is refused, the rest taken),
    and the evaluator logs each item's bytes as they came. Arrays of messages, not columns: the items' bytes are
    what is logged, so they are written once, by the sender, and never re-encoded."""

    plant: _Plant
    stream: _doc(typing.Literal["uplink", "truth", "link", "cloud", "twin"], "the stream of every item")
    items: _doc(Annotated[tuple[msgspec.Raw, ...], Meta(max_length=MAX_BATCH)],
                "the stream's messages, in the order they were sent")
    v: _V = _DEFAULT_V


class Credit(msgspec.Struct, frozen=True, forbid_unknown_fields=True, tag_field="type", tag="credit", gc=False):
    """Lockstep, evaluator -> plant: the plant may send every sample k < ``upto``. An absolute index, so a later
    grant supersedes one that was lost; the evaluator repeats its newest grant on a timer."""

    plant: _Plant
    upto: _doc(Annotated[int, Meta(ge=0, le=10**9)], "samples below this index may be sent")
    v: _V = _DEFAULT_V


_BATCH_ENCODER = msgspec.json.Encoder()
_BATCH_DECODER = msgspec.json.Decoder(Batch)
_CREDIT_DECODER = msgspec.json.Decoder(Credit)


def encode_batch(plant: str, stream: str, payloads: Iterable[bytes]) -> bytes:
    """The :class:`Batch` of already encoded messages (each :func:`encode`'s bytes) of one stream."""
    return _BATCH_ENCODER.encode(Batch(plant, stream, tuple(msgspec.Raw(p) for p in payloads)))


def encode_messages_batch(plant: str, stream: str, msgs: list) -> bytes:
    """``encode_batch(plant, stream, [encode(m) for m in msgs])``, byte for byte, for messages of one type: checked
    by one strict decode of them all as an array (what is written is what it returned, as :func:`encode` does); if
    any fails, each is encoded alone (and :func:`encode`'s error raised). Cheaper per message than encode."""
    cls = type(msgs[0]) if msgs else None
    dec = None if cls is Control else _LIST_DECODERS.get(cls)
    back = None
    if dec is not None and all(type(m) is cls for m in msgs):
        try:
            back = dec.decode(_ENCODER.encode(msgs))
        except (msgspec.ValidationError, TypeError, OverflowError, UnicodeEncodeError):
            back = None
    if back is None or back != msgs:
        return encode_batch(plant, stream, [encode(m) for m in msgs])
    # items as structs, not Raw: msgspec writes each as _ENCODER would alone (the bytes encode() returns)
    return _BATCH_ENCODER.encode(Batch(plant, stream, tuple(back)))


def decode_batch(payload: bytes | bytearray | memoryview) -> Batch:
    """A :class:`Batch` envelope (its items still raw: decode each with :func:`decode`); WireError (one line)."""
    return _decode_envelope(_BATCH_DECODER, payload, "batch")


def encode_credit(plant: str, upto: int) -> bytes:
    return _BATCH_ENCODER.encode(Credit(plant, int(upto)))


def decode_credit(payload: bytes | bytearray | memoryview) -> Credit:
    """A :class:`Credit`; WireError (one line)."""
    return _decode_envelope(_CREDIT_DECODER, payload, "credit")


def _decode_envelope(decoder: msgspec.json.Decoder, payload, what: str):
    """A lockstep envelope (batch, credit) decoded strictly, its wire version checked; WireError (one line)."""
    try:
        msg = decoder.decode(payload)
    except msgspec.ValidationError as e:
        raise WireError(f"{what} message: {e}") from None
    except (msgspec.DecodeError, RecursionError, TypeError) as e:
        raise WireError(f"{what} message is not JSON we accept ({str(e)[:80]})") from None
    if msg.v is _DEFAULT_V or msg.v != WIRE_VERSION:
        raise WireError(f"{what} message: missing or unsupported wire version {msg.v!r}")
    return msg


Message = (UplinkSample | TruthSample | CloudFrame | LinkEvent | TwinSample | ErrorSample | AlarmEvent | FaultEvent
           | NetChange | Control | UplinkBatch | Rejection)
MESSAGE_TYPES: tuple[type, ...] = (UplinkSample, TruthSample, CloudFrame, LinkEvent, TwinSample, ErrorSample,
                                   AlarmEvent, FaultEvent, NetChange, Control, UplinkBatch, Rejection)
M = TypeVar("M", UplinkSample, TruthSample, CloudFrame, LinkEvent, TwinSample, ErrorSample, AlarmEvent, FaultEvent,
            NetChange, Control, UplinkBatch, Rejection)

for _cls in MESSAGE_TYPES:
    _cls.TYPE = _cls.__struct_config__.tag
_BY_TYPE: dict[str, type] = {c.TYPE: c for c in MESSAGE_TYPES}

# ---------------------------------------------------------------------------------------------------
# Codec


def _tname(x: Any) -> str:
    if x is None:
        return "null"
    t = type(x)
    return t.__name__ if t.__module__ == "builtins" else f"{t.__module__}.{t.__qualname__}"


def _enc_hook(x: Any) -> Any:
    """What msgspec does not encode itself (numpy scalars, int and float subclasses, other numbers) as the plain
    value; whether it suits its field is the decoder's call, in :func:`encode`."""
    if getattr(x, "shape", None) == () and hasattr(x, "item"):  # a numpy scalar
        return x.item()
    for plain in (float, int, str):
        if isinstance(x, plain):
            return plain(x)
    try:
        return operator.index(x)
    except TypeError:
        pass
    if hasattr(x, "__float__"):
        return float(x)
    raise TypeError(f"{_tname(x)} is not a JSON value")


_UNION = typing.Union[MESSAGE_TYPES]  # noqa: UP007 (the union of a tuple of types)
_ENCODER = msgspec.json.Encoder(enc_hook=_enc_hook)
_DECODERS: dict[Any, msgspec.json.Decoder] = {c: msgspec.json.Decoder(c) for c in MESSAGE_TYPES}
_ANY_MESSAGE = msgspec.json.Decoder(_UNION)  # the "type" tag picks the class
# an array of one message type: decode_all, and encode_messages_batch's check (not for a Control: its body is
# written by the standard library's JSON, see _encode_control)
_LIST_DECODERS: dict[Any, msgspec.json.Decoder] = {c: msgspec.json.Decoder(list[c]) for c in MESSAGE_TYPES}
_JSON = msgspec.json.Decoder()  # any JSON value, as builtins
_BODY_JSON = json.JSONEncoder(allow_nan=False, separators=(",", ":"), ensure_ascii=False)  # a Control body
_EMPTY = msgspec.Raw(b"{}")
_json_str = json.encoder.encode_basestring  # a str as _BODY_JSON writes it (ensure_ascii off)


def _encode_control(msg: Control, dec: msgspec.json.Decoder) -> bytes:
    """A Control's free body is written by the standard library's JSON (it refuses NaN and values that are not
    JSON, takes tuples and int keys); its other fields are checked by decoding them back."""
    body = msg.body
    if not isinstance(body, dict):
        raise ValueError(f"control message: field 'body' must be a dict, got {_tname(body)}")
    try:
        raw = msgspec.Raw(_BODY_JSON.encode(body).encode("utf-8"))
    except (TypeError, ValueError, RecursionError) as e:
        raise ValueError(f"control message is not encodable as JSON: {e}") from None
    dec.decode(_ENCODER.encode(msgspec.structs.replace(msg, body=_EMPTY)))
    return _ENCODER.encode(msgspec.structs.replace(msg, body=raw))


# msgspec's validation errors, "<what>[ - at `$<path>`]"; a path is .field, [index] or [...] (a dict value).
_ERROR = re.compile(r"(?P<what>.*?)(?: - at `\$(?P<path>[^`]*)`)?", re.DOTALL)
_SEGMENT = re.compile(r"\.(\w+)|\[(\d+|\.\.\.)\]")
_EXPECTED = re.compile(r"Expected `(?P<t>[^`]+)`(?:, got `(?P<got>[^`]+)`)?.*", re.DOTALL)
_A = {"object": "a JSON object", "array": "a JSON array", "int | null": "int"}
_PLURAL = {"object": "JSON objects", "array": "JSON arrays", "int | null": "int"}
_GOT = {"object": "dict", "array": "list"}  # msgspec's names of JSON values, as Python's


@cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _is_struct(tp: Any) -> bool:
    return isinstance(tp, type) and issubclass(tp, msgspec.Struct)


def _explain(error: str, root: Any, cls: type) -> str:
    """A msgspec validation error of a ``cls`` message as one line naming the message (or nested struct), the
    field and what is wrong; ``root`` is what was validated (the message, or the JSON value), to look values up."""
    m = _ERROR.fullmatch(error)
    what = m["what"] if m else error
    owner, tp, value = f"{cls.TYPE} message", cls, root
    field: str | None = None
    element: str | None = None
    for name, index in _SEGMENT.findall((m["path"] if m else None) or ""):
        if name:
            if _is_struct(tp) and tp is not cls:
                owner = tp.__name__
            field, element = name, None
            tp = _hints(tp).get(name) if _is_struct(tp) else None
            value = value.get(name) if isinstance(value, dict) else getattr(value, name, None)
        else:
            element = index
            args = typing.get_args(tp) if typing.get_origin(tp) in (tuple, list) else ()
            tp = args[0] if args else None
            ok = index.isdigit() and isinstance(value, (list, tuple)) and int(index) < len(value)
            value = value[int(index)] if ok else None
    where = f"{owner}: field {field!r}" if field else owner
    if what.startswith(("Object missing required field", "Object contains unknown field")):
        here = tp.__name__ if _is_struct(tp) and tp is not cls else f"{cls.TYPE} message"
        if what.startswith("Object missing"):
            return f"{here}: missing field {what.split('`')[1]!r}"
        known = set(tp.__struct_fields__) if _is_struct(tp) else set()
        if _is_struct(tp) and tp.__struct_config__.tag_field:
            known.add(tp.__struct_config__.tag_field)
        extra = sorted(set(value) - known) if isinstance(value, dict) and set(value) - known else \
            [what.split("`")[1]]
        return f"{here}: unexpected field(s) {', '.join(map(repr, extra))}"
    # NaN (which msgspec writes as null) or an infinity in a float field
    non_finite = tp is float and isinstance(value, float) and value - value != 0.0
    if what.startswith("Number out of range"):
        if tp is int:
            return f"{where} must be int, got float"
        if element == "...":
            return f"{where} holds a number out of float range"
        return f"{where} is not finite ({value if non_finite else 'out of float range'})"
    e = _EXPECTED.fullmatch(what)
    if e is None:
        return f"{where}: {what}"
    t, got = e["t"], e["got"]
    if non_finite:
        return f"{where} elements must be finite, got {value}" if element else f"{where} is not finite ({value})"
    got = _GOT.get(got, got) if got else _tname(value)
    if element and element != "...":
        return f"{where} elements must be {_PLURAL.get(t, t)}, got {got}"
    return f"{where} must be {_A.get(t, t)}, got {got}"


def _reject_constant(name: str) -> Any:
    raise WireError(f"payload is not JSON: non-finite number {name}")


def _syntax_error(payload: Any, error: msgspec.DecodeError) -> WireError:
    """The WireError of a payload that is not (UTF-8) JSON, in the words of the standard library's reader."""
    try:
        text = bytes(payload).decode("utf-8")
    except UnicodeDecodeError as u:
        return WireError(f"payload is not UTF-8 ({u.reason} at byte {u.start})")
    try:
        json.loads(text, parse_constant=_reject_constant)
    except WireError as w:
        return w
    except json.JSONDecodeError as j:
        return WireError(f"payload is not JSON ({j.msg} at line {j.lineno} column {j.colno})")
    except RecursionError:
        return WireError("payload is not JSON we accept (nested too deeply)")
    return WireError(f"payload is not JSON ({str(error).removeprefix('JSON is malformed: ')})")


def _decode_error(payload: Any, error: str, expected: type | None, obj: Any = msgspec.UNSET) -> WireError:
    """The WireError of a payload (or JSON value ``obj``) that failed validation, checked in the order the
    reader needs: an object, its type, the expected type, the version, then the fields."""
    if obj is msgspec.UNSET:
        try:
            obj = json.loads(bytes(payload))  # this path only: reads 1e999 as inf, to name it
        except (ValueError, RecursionError):
            return WireError(f"payload is not a valid message ({error})")
    if type(obj) is not dict:
        return WireError(f"payload is not a JSON object (got {_tname(obj)})")
    if "type" not in obj:
        return WireError("message has no 'type' field")
    tname = obj["type"]
    cls = _BY_TYPE.get(tname) if type(tname) is str else None
    if cls is None:
        return WireError(f"unknown message type {tname!r}")
    if expected is not None and cls is not expected:
        return WireError(f"expected a {getattr(expected, 'TYPE', getattr(expected, '__name__', expected))} "
                         f"message, got {tname}")
    v = obj.get("v")
    if v is None:
        return WireError(f"{tname} message: missing field 'v'")
    if v != WIRE_VERSION or type(v) is not int:
        return WireError(f"unsupported wire version {v!r} (expected {WIRE_VERSION})")
    return WireError(_explain(error, obj, cls))


def _refused(msg: Any, expected: type | None) -> WireError:
    """The WireError of a message that decoded but is not acceptable (the version; the expected type)."""
    if msg.v is _DEFAULT_V:
        return WireError(f"{msg.TYPE} message: missing field 'v'")
    if msg.v != WIRE_VERSION:
        return WireError(f"unsupported wire version {msg.v!r} (expected {WIRE_VERSION})")
    return WireError(f"expected a {getattr(expected, 'TYPE', getattr(expected, '__name__', expected))} message, "
                     f"got {msg.TYPE}")


# ---------------------------------------------------------------------------------------------------
# Public API


def encode(msg: Message | ErrorSample) -> bytes:
    """UTF-8 JSON of ``msg``. ValueError on NaN/inf or a mistyped field.

    Checked by decoding it back with the strict decoder; what is written is what the decoder returned (plain ints
    and floats: ``1.0`` for an int in a float field, numpy scalars as Python's)."""
    cls = type(msg)
    dec = _DECODERS.get(cls)
    if dec is None:
        raise ValueError(f"not a wire message: {_tname(msg)}")
    try:
        if cls is Control:
            return _encode_control(msg, dec)
        back = dec.decode(_ENCODER.encode(msg))
    except msgspec.ValidationError as e:
        raise ValueError(_explain(str(e), msg, cls)) from None
    except (TypeError, OverflowError, UnicodeEncodeError) as e:
        raise ValueError(f"{cls.TYPE} message is not encodable as JSON: {e}") from None
    if back != msg:  # e.g. NaN in an int-or-null field (written as null)
        for name in cls.__struct_fields__:
            a, b = getattr(msg, name), getattr(back, name)
            if a != b and not (type(a) is list and tuple(a) == b):
                raise ValueError(f"{cls.TYPE} message: field {name!r} does not survive the wire ({a!r} is read "
                                 f"back as {b!r})")
    return _ENCODER.encode(back)


def to_obj(msg: Message | ErrorSample) -> dict[str, Any]:
    """The JSON object of ``msg`` (``{"type": ..., fields..., "v": ...}``), as :func:`encode` writes it (what goes
    into an MCAP log); ValueError if not encodable."""
    return _JSON.decode(encode(msg))


def logged_json(msg: Message | ErrorSample | AlarmEvent) -> bytes:
    """``msg`` as a run log holds a message it derives (the standard library's compact JSON of :func:`to_obj`,
    UTF-8: what :func:`twinsync.logs.mcap_log.json_bytes` writes of it), the same bytes. An :class:`ErrorSample` of
    plain finite floats (the evaluator's, one per sample) is formatted directly, without the round trips; anything
    else (or a value that is not plainly encodable) goes through :func:`to_obj` (ValueError if not encodable)."""
    if type(msg) is ErrorSample:
        k, t, a, b, c = msg.k, msg.t, msg.e_true, msg.e_measured, msg.band
        if (type(k) is int and type(t) is float and type(a) is float and type(b) is float and type(c) is float
                and type(msg.plant) is str and msg.v == WIRE_VERSION
                and -_FMAX <= t <= _FMAX and -_FMAX <= a <= _FMAX and -_FMAX <= b <= _FMAX and -_FMAX <= c <= _FMAX):
            return (f'{{"type":"error","plant":{_json_str(msg.plant)},"k":{k!r},"t":{t!r},"e_true":{a!r},'
                    f'"e_measured":{b!r},"band":{c!r},"v":{WIRE_VERSION}}}').encode()
    return _BODY_JSON.encode(to_obj(msg)).encode("utf-8")


def logged_errors(plant: str, k: list[int], t: list[float], e_true: list[float], e_measured: list[float],
                  band: list[float]) -> list[bytes]:
    """:func:`logged_json` of each ``ErrorSample(plant, k[i], t[i], e_true[i], e_measured[i], band[i])``, from
    columns of plain ints and floats (a list's ``tolist()``, msgspec's fields): the same bytes, formatted at
    once; a column with a value that is not finite goes through :func:`logged_json` sample by sample."""
    with np.errstate(invalid="ignore"):
        finite = bool((np.abs(np.array((t, e_true, e_measured, band), dtype=float)) <= _FMAX).all())
    if not finite or type(plant) is not str:
        return [logged_json(ErrorSample(plant, *row)) for row in zip(k, t, e_true, e_measured, band, strict=True)]
    head = f'{{"type":"error","plant":{_json_str(plant)},"k":'
    tail = f',"v":{WIRE_VERSION}}}'
    return [f'{head}{a!r},"t":{b!r},"e_true":{c!r},"e_measured":{d!r},"band":{e!r}{tail}'.encode()
            for a, b, c, d, e in zip(k, t, e_true, e_measured, band, strict=True)]


@overload
def decode(payload: bytes | bytearray | memoryview, expected: type[M]) -> M: ...
@overload
def decode(payload: bytes | bytearray | memoryview, expected: None = None) -> Message: ...
def decode(payload: bytes | bytearray | memoryview, expected: type | None = None) -> Any:
    """Parse and validate one payload; ``expected`` restricts the message class. Raises WireError."""
    if isinstance(payload, str):
        raise WireError("payload must be bytes, got str")
    try:
        msg = _DECODERS.get(expected, _ANY_MESSAGE).decode(payload)
    except msgspec.ValidationError as e:
        raise _decode_error(payload, str(e), expected) from None
    except msgspec.DecodeError as e:
        raise _syntax_error(payload, e) from None
    except RecursionError:
        raise WireError("payload is not JSON we accept (nested too deeply)") from None
    except TypeError:
        raise WireError(f"payload must be bytes, got {_tname(payload)}") from None
    v = msg.v
    if v != WIRE_VERSION or v is _DEFAULT_V or (expected is not None and type(msg) is not expected):
        raise _refused(msg, expected)
    return msg


def decode_many(payloads: Iterable[bytes | bytearray | memoryview], expected: type[M]) -> list[M]:
    """:func:`decode` of each payload (all of type ``expected``), with the per-message checks done once for the
    lot: fast for a log's worth of one topic. WireError (the first bad payload's) as decode raises it."""
    payloads = payloads if isinstance(payloads, list) else list(payloads)
    dec = _DECODERS.get(expected)
    if dec is None:
        raise ValueError(f"not a wire message class: {expected!r}")
    try:
        msgs = [dec.decode(p) for p in payloads]
        good = all(m.v == WIRE_VERSION and m.v is not _DEFAULT_V for m in msgs)
    except (ValueError, TypeError, RecursionError):  # msgspec's errors are ValueErrors
        good = False
    if not good:
        msgs = [decode(p, expected) for p in payloads]  # raises the WireError of the first bad one
    return msgs


def decode_all(payloads: list, expected: type[M]) -> list[M] | None:
    """Already-split JSON messages (e.g. a :class:`Batch`'s raw items) of type ``expected`` decoded in one call
    (as one JSON array): the messages, or None if any is one that :func:`decode` would refuse (decode each
    then, for its error)."""
    dec = _LIST_DECODERS.get(expected)
    if dec is None:
        raise ValueError(f"not a wire message class: {expected!r}")
    try:
        msgs = dec.decode(b"[" + b",".join(payloads) + b"]")
    except (ValueError, TypeError, RecursionError):  # msgspec's errors are ValueErrors
        return None
    if len(msgs) != len(payloads):  # an item that was not one JSON value (e.g. "1,2")
        return None
    vs = [m.v for m in msgs]  # every one WIRE_VERSION, as a plain int (a missing v is msgspec's _DEFAULT_V)
    if vs.count(WIRE_VERSION) != len(vs) or (vs and set(map(type, vs)) != {int}):
        return None
    return msgs


@overload
def from_obj(obj: Any, expected: type[M]) -> M: ...
@overload
def from_obj(obj: Any, expected: None = None) -> Message: ...
def from_obj(obj: Any, expected: type | None = None) -> Any:
    """Validate a decoded JSON value (e.g. a message read back from an MCAP log) and build its message, as
    :func:`decode` does a payload; WireError naming the problem."""
    if type(obj) is not dict:
        raise WireError(f"payload is not a JSON object (got {_tname(obj)})")
    try:
        msg = msgspec.convert(obj, expected if expected in _DECODERS else _UNION)
    except msgspec.ValidationError as e:
        raise _decode_error(None, str(e), expected, obj) from None
    except RecursionError:
        raise WireError("message is nested too deeply") from None
    if msg.v is _DEFAULT_V or msg.v != WIRE_VERSION or (expected is not None and type(msg) is not expected):
        raise _refused(msg, expected)
    return msg


def message_type(cls: type) -> str:
    """The ``"type"`` string of a message class."""
    if cls not in _DECODERS:
        raise ValueError(f"not a wire message class: {cls!r}")
    return cls.TYPE


def schema_name(cls: type) -> str:
    """Name of the message's JSON Schema (e.g. for MCAP): ``twinsync.UplinkSample``."""
    message_type(cls)
    return f"twinsync.{cls.__name__}"


_KEY_ORDER = ("$schema", "type", "title", "description", "items", "properties", "required", "additionalProperties",
              "const")


def _tidy(node: Any, defs: dict[str, Any]) -> Any:
    """msgspec's schema node, self-contained: references inlined, ``anyOf`` of plain types as a type list, the
    float bounds dropped, a struct's description cut to its docstring's first line, keys in a fixed order."""
    if isinstance(node, list):
        return [_tidy(x, defs) for x in node]
    if not isinstance(node, dict):
        return node
    if "$ref" in node:
        return _tidy({**defs[node["$ref"].rsplit("/", 1)[1]], **{k: v for k, v in node.items() if k != "$ref"}},
                     defs)
    out = {k: _tidy(v, defs) for k, v in node.items() if k not in ("minimum", "maximum") or abs(v) != _FMAX}
    alts = out.get("anyOf")
    if alts and all(set(a) == {"type"} and isinstance(a["type"], str) for a in alts):
        del out["anyOf"]
        out["type"] = [a["type"] for a in alts]
    if out.get("type") == "object" and "title" in out:
        out["description"] = out.get("description", "").split("\n")[0].strip()
    rank = {k: i for i, k in enumerate(_KEY_ORDER)}
    return dict(sorted(out.items(), key=lambda kv: rank.get(kv[0], len(rank))))


@cache
def _schema(cls: type) -> dict[str, Any]:
    gen = msgspec.json.schema(cls)
    s = _tidy(gen["$defs"][cls.__name__], gen["$defs"])
    props = s["properties"]
    props["type"] = {"type": "string", "const": cls.TYPE, "description": "message type"}
    props["v"] = {**props["v"], "const": WIRE_VERSION}
    props["v"].pop("default", None)
    # every field but those added later with a default (an older payload lacks them); v too: without one, refused
    s["required"] = [name for name in props if "default" not in props[name]]
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", **s}


def json_schema(cls: type) -> dict[str, Any]:
    """JSON Schema (draft 2020-12) of one top-level message class: one self-contained ``"type": "object"`` schema
    (what Foxglove needs to plot the fields), generated by msgspec; descriptions carry units."""
    message_type(cls)
    s = _schema(cls)
    return {**s, "properties": dict(s["properties"]), "required": list(s["required"])}


__all__ = ["AlarmEvent", "BATCH_STREAMS", "Batch", "CONTROL_BODIES", "CloudFrame", "Control", "Credit", "Delivered",
           "DoneBody", "EndBody", "ErrorSample", "FaultEvent",
           "Keys", "LinkEvent", "MAX_BATCH", "MAX_DETAIL", "MAX_KEY",
           "MAX_REASON", "MESSAGE_TYPES", "Message", "NetChange", "Rejection", "StartBody", "TruthSample", "TwinSample",
           "UplinkBatch", "UplinkSample", "WIRE_VERSION", "WireError", "check_id", "control_body", "decode",
           "decode_all", "decode_batch", "decode_credit", "decode_many", "encode", "encode_batch", "encode_credit",
           "encode_messages_batch", "from_obj", "json_schema", "logged_errors", "logged_json", "message_type",
           "schema_name", "to_obj"]
