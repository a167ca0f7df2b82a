"""Link impairment "as real links behave", in the vocabulary of Linux ``tc netem`` (pure: no transport, no clock).

A :class:`NetemProfile` describes the link with netem's parameters in SI units (seconds, probabilities in
[0, 1], bits per second); :class:`NetemLink` applies it to packets one at a time in send order and gives each
packet's fate: ``send(k, t)`` returns ``[]`` if the packet is lost, one :class:`Delivery` (its one-way delay and
whether it arrives corrupted) normally, two for a duplicate. Profiles live in ``configs/net/*.toml``
(:func:`load_profile`); :func:`parse_assignments` reads ``delay=40ms``-style overrides and :func:`parse_netem`
a ``tc qdisc ... netem`` argument string.

Mechanisms, in the order netem applies them to a packet (each has its own counter in :meth:`NetemLink.stats`):

- **outage / flapping** (not netem; checked first): a packet sent while the link is down is lost
  (``lost_outage``). ``outages``: windows ``t1 <= t < t2``; flapping: down for ``flap_down_s`` every
  ``flap_period_s`` seconds from ``flap_start_s``. Times within 1 ns of a boundary count as on it, so sample
  times ``k * Ts`` with rounding noise land on the intended side.
- **loss** (``loss_model``): ``random`` -- independent loss with probability ``loss`` (``lost_random``),
  optionally correlated the netem way (below); ``gemodel`` -- Gilbert-Elliott: states Good/Bad, p = P(G -> B),
  r = P(B -> G), loss probability 1-k in Good (``lost_random``) and 1-h in Bad (``lost_burst``); the packet's
  loss is drawn in the state it found, then the state moves (as netem's ``loss_gilb_ell``). Stationary loss
  r/(p+r) (1-k) + p/(p+r) (1-h); for the simple Gilbert case (1-h = 1, 1-k = 0) bursts are geometric with mean
  1/r. ``state`` -- the 4-state Markov chain of Salsano et al. (netem's ``loss_4state``, with the 2026 kernel fix
  that makes the ranges contiguous): 1 = received in a gap, 2 = received in a burst, 3 = lost in a burst
  (``lost_burst``), 4 = isolated loss (``lost_random``); 1 -> 3 p13, 1 -> 4 p14, 3 -> 1 p31, 3 -> 2 p32,
  2 -> 3 p23, 4 -> 1 always; a packet is lost when the state it moves to is 3 or 4.
- **corrupt** with probability ``corrupt``: delivered, flagged ``corrupt`` with the payload bit to flip
  (``corrupt_bit``; :func:`corrupt_values` flips it, :func:`sample_crc` is the check that detects it).
- **queue limit** (netem's ``limit``, packets): a packet finding ``limit`` packets held in the link (delayed or
  waiting to be serialised) is dropped (``lost_queue``). Default 1000, as netem.
- **reorder** (netem's ``reorder PERCENT gap DISTANCE``): after ``reorder_gap - 1`` packets sent normally, each
  packet is, with probability ``reorder``, sent at once (delay 0, ahead of the ones in flight: ``reordered``),
  which restarts the gap count. Needs a delay (netem refuses reordering without one).
- **delay** ``delay_s`` with ``jitter_s`` drawn from ``distribution`` (below), never negative. With no rate,
  jitter also reorders packets naturally (the receiver orders by due time).
- **rate** ``rate_bps`` (0 = unlimited): each packet takes (packet_bytes + packet_overhead) * 8 / rate_bps s on
  the wire (with ``cell_size`` > 0: whole cells of cell_size + cell_overhead bytes), after its delay and behind
  the previous packet: departure = max(t + delay, previous departure) + transmission time (netem's rate model:
  order is kept, the backlog grows when the offered load exceeds the rate, and the limit then drops).
- **duplicate** with probability ``duplicate``: a second :class:`Delivery` (``duplicate=True``) with its own
  delay (same distribution, uncorrelated), its own corruption draw, behind the original on the rate queue and
  only if the queue has room.

Correlation (``*_correlation`` = c), as netem's ``get_crandom``: the uniform of a mechanism is
``(1 - c) * fresh + c * previous``; the first packet takes the fresh value. As netem's own documentation warns,
this narrows the uniform's spread, so with c > 0 the marginal rates and jitter quantiles are no longer the
configured ones (a 1 % loss at c = 0.5 comes out well under 1 %); use ``gemodel``/``state`` for bursty loss.

Jitter distributions (the delay is ``delay_s + jitter_s * x``, x from the packet's uniform u in [0, 1) through
the inverse CDF, as netem's tables are): ``uniform`` x = 2u - 1 (netem's default: [delay - jitter, delay +
jitter)); ``normal`` x = Phi^-1(u) (mean delay, standard deviation jitter; u clipped to [1/8192, 1 - 1/8192],
i.e. at +-3.77 sigma, as netem's 4096-entry table never goes much beyond +-4 sigma); ``pareto`` netem's
pareto.c: x = ((1 - u)^(-1/3) - 1.5) * 4/3, a Pareto of shape 3 centred on its mean 1.5 and scaled by 4/3, cut
at 32767/8192 (~4), so x is in [-2/3, 4) and its median is -0.32 (skewed: most packets a little early, a few
very late); ``paretonormal`` netem's paretonormal.c: x = 0.25 * normal(u) + 0.75 * pareto(u) (the two
quantiles at the same u, combined as netem's table combines them), kept within [-4, 32767/8192].

Determinism: the generator passed in drives the loss model only (one uniform per packet for ``random`` and
``state``, two for ``gemodel``; lost if u < loss), so a profile with only ``delay_s`` and ``loss`` gives exactly
the fates of a fixed delay with Bernoulli loss (tests/reference_links.py) on the same generator. Every other
mechanism draws from its own child generator spawned from it (``rng.spawn``: delay, duplicate, corrupt, reorder,
the duplicate copy's delay and corruption, the corrupted bit; new mechanisms must be appended to
:data:`_STREAMS`), a fixed number of uniforms per packet whether or not the mechanism is active, so changing one
parameter never shifts another stream.

Differences from netem, on purpose: a lost packet is never duplicated (netem's count arithmetic lets a
duplicated packet survive a loss draw, and sends the clone through loss again); the uniforms are drawn for every
packet (netem skips the reorder draw inside the gap and the delay draw when jitter is 0); loss is decided when a
packet is sent, so a packet in flight when an outage starts still arrives.
"""

from __future__ import annotations

import dataclasses
import heapq
import math
import re
import struct
import zlib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from statistics import NormalDist
from typing import TYPE_CHECKING, Any, NamedTuple

from twinsync import toml_input
from twinsync.errors import ConfigError, NetemError

if TYPE_CHECKING:
    import numpy as np  # imported where used: reading and naming profiles needs no numpy

    from twinsync.config import RunConfig

DISTRIBUTIONS = ("uniform", "normal", "pareto", "paretonormal")
LOSS_MODELS = ("random", "gemodel", "state")

#: Built-in profiles: ``configs/net/<name>.toml`` in the repository.
PROFILE_DIR = Path(__file__).resolve().parent / "profiles"  # package data; configs/net/ in a checkout links here

_TABLE_MAX = 32767 / 8192  # netem's tables hold s16 values in units of sigma / NETEM_DIST_SCALE (8192)
_TABLE_MIN = -32768 / 8192
_NORMAL_Q = 1.0 / 8192  # the normal quantile is clipped to [_NORMAL_Q, 1 - _NORMAL_Q]
_EPS_S = 1e-9  # outage boundaries: a time within 1 ns of one counts as on it
_STREAMS = ("delay", "duplicate", "corrupt", "reorder", "copy", "corrupt_bit")  # child generators, spawn order:
# append only (a new stream must not renumber the others)
PAYLOAD_BITS = 128  # a corrupted copy has one bit of its (u, y) payload flipped: u is bits 0-63, y 64-127 (float64 LE)


# ---- the profile ---------------------------------------------------------------------------------------
_PROB = ("loss", "loss_correlation", "delay_correlation", "gemodel_p", "gemodel_r", "gemodel_one_minus_h",
         "gemodel_one_minus_k", "p13", "p31", "p32", "p23", "p14", "duplicate", "duplicate_correlation",
         "corrupt", "corrupt_correlation", "reorder", "reorder_correlation")
_TIME = ("delay_s", "jitter_s", "flap_period_s", "flap_down_s", "flap_start_s")
_INT = ("reorder_gap", "packet_bytes", "packet_overhead", "cell_size", "cell_overhead", "limit")
_STR = ("distribution", "loss_model")
_MODEL_FIELDS = {"random": ("loss", "loss_correlation"),
                 "gemodel": ("gemodel_p", "gemodel_r", "gemodel_one_minus_h", "gemodel_one_minus_k"),
                 "state": ("p13", "p31", "p32", "p23", "p14")}


@dataclass(frozen=True)
class NetemProfile:
    """One link's impairment (netem's parameters, SI units; see the module docstring for each mechanism).

    The default profile is a perfect link (no delay, no loss). Validated on construction: a :class:`NetemError`
    (a ValueError) names the field, e.g. ``loss: must be in [0, 1] (got 1.5)``.
    """

    # delay DELAY [JITTER [CORRELATION]] distribution DIST
    delay_s: float = 0.0
    jitter_s: float = 0.0
    delay_correlation: float = 0.0
    distribution: str = "uniform"
    # loss random PERCENT [CORRELATION] | loss gemodel p [r [1-h [1-k]]] | loss state p13 [p31 [p32 [p23 [p14]]]]
    loss_model: str = "random"
    loss: float = 0.0
    loss_correlation: float = 0.0
    gemodel_p: float = 0.0  # P(Good -> Bad) per packet
    gemodel_r: float = 1.0  # P(Bad -> Good) per packet (netem fills 1 - p when omitted: parse_netem does)
    gemodel_one_minus_h: float = 1.0  # loss probability in Bad
    gemodel_one_minus_k: float = 0.0  # loss probability in Good
    p13: float = 0.0  # gap -> burst loss
    p31: float = 1.0  # burst loss -> gap (netem fills 1 - p13 when omitted: parse_netem does)
    p32: float = 0.0  # burst loss -> received in burst
    p23: float = 0.0  # received in burst -> burst loss
    p14: float = 0.0  # gap -> isolated loss
    # duplicate PERCENT [CORRELATION]; corrupt PERCENT [CORRELATION]; reorder PERCENT [CORRELATION] gap DISTANCE
    duplicate: float = 0.0
    duplicate_correlation: float = 0.0
    corrupt: float = 0.0
    corrupt_correlation: float = 0.0
    reorder: float = 0.0
    reorder_correlation: float = 0.0
    reorder_gap: int = 1  # tc sets gap 1 when reorder is given without one
    # rate RATE [PACKETOVERHEAD [CELLSIZE [CELLOVERHEAD]]]; limit PACKETS
    rate_bps: float = 0.0  # bits per second; 0 = unlimited
    packet_bytes: int = 120  # one sample's packet on the wire, bytes (for the rate)
    packet_overhead: int = 0  # bytes added to each packet (may be negative), as netem's packetoverhead
    cell_size: int = 0  # 0 = no cells
    cell_overhead: int = 0
    limit: int = 1000  # packets held in the link at most (netem's default)
    # not netem: the link down in windows t1 <= t < t2, and down for flap_down_s every flap_period_s from flap_start_s
    outages: tuple[tuple[float, float], ...] = ()
    flap_period_s: float = 0.0  # 0 = no flapping
    flap_down_s: float = 0.0
    flap_start_s: float = 0.0

    def __post_init__(self) -> None:
        for name in _PROB + _TIME + ("rate_bps",):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise NetemError(name, f"must be a number (got {v!r})")
            if not math.isfinite(v):
                raise NetemError(name, f"must be finite (got {v})")
            object.__setattr__(self, name, float(v))
        for name in _INT:
            v = getattr(self, name)
            if isinstance(v, float) and v.is_integer():
                v = int(v)
            if isinstance(v, bool) or not isinstance(v, int):
                raise NetemError(name, f"must be an integer (got {v!r})")
            object.__setattr__(self, name, v)
        for name in _STR:
            if not isinstance(getattr(self, name), str):
                raise NetemError(name, f"must be a string (got {getattr(self, name)!r})")
        object.__setattr__(self, "outages", _outages(self.outages))

        for name in _PROB:
            v = getattr(self, name)
            _need(0.0 <= v <= 1.0, name, f"must be in [0, 1] (got {v}; write 2.5% for a percentage)"
                  if v > 1 else f"must be in [0, 1] (got {v})")
        for name in _TIME + ("rate_bps",):
            v = getattr(self, name)
            _need(v >= 0.0, name, f"must be >= 0 (got {v})")
        _need(self.distribution in DISTRIBUTIONS, "distribution",
              f"unknown distribution {self.distribution!r} (known: {', '.join(DISTRIBUTIONS)})")
        _need(self.loss_model in LOSS_MODELS, "loss_model",
              f"unknown loss model {self.loss_model!r} (known: {', '.join(LOSS_MODELS)})")
        defaults = _DEFAULTS
        for model, names in _MODEL_FIELDS.items():
            if model != self.loss_model:
                for name in names:
                    _need(getattr(self, name) == defaults[name], name,
                          f"is a parameter of loss_model {model!r}, but loss_model is {self.loss_model!r} "
                          f"(leave it at {defaults[name]:g})")
        _need(self.p13 + self.p14 <= 1.0, "p14", f"p13 + p14 must be <= 1 (got {self.p13 + self.p14:g})")
        _need(self.p31 + self.p32 <= 1.0, "p32", f"p31 + p32 must be <= 1 (got {self.p31 + self.p32:g})")
        _need(not (self.p32 > 0 and self.p23 == 0), "p23",
              "must be > 0 when p32 > 0 (state 2, received in a burst, would never be left)")
        _need(self.reorder == 0 or self.delay_s > 0, "reorder",
              "needs delay_s > 0 (netem: reordering is not possible without some delay)")
        _need(self.reorder_gap >= 1, "reorder_gap", f"must be >= 1 (got {self.reorder_gap})")
        _need(self.packet_bytes >= 1, "packet_bytes", f"must be >= 1 (got {self.packet_bytes})")
        _need(self.packet_bytes + self.packet_overhead >= 1, "packet_overhead",
              f"packet_bytes + packet_overhead must be >= 1 (got {self.packet_bytes + self.packet_overhead})")
        _need(self.cell_size >= 0, "cell_size", f"must be >= 0 (got {self.cell_size})")
        _need(self.cell_size > 0 or self.cell_overhead == 0, "cell_overhead", "needs cell_size > 0")
        _need(self.cell_size == 0 or self.cell_size + self.cell_overhead >= 1, "cell_overhead",
              f"cell_size + cell_overhead must be >= 1 (got {self.cell_size + self.cell_overhead})")
        _need(self.limit >= 1, "limit", f"must be >= 1 (got {self.limit})")
        if self.flap_period_s == 0:
            _need(self.flap_down_s == 0, "flap_down_s", "needs flap_period_s > 0")
        else:
            _need(self.flap_down_s <= self.flap_period_s, "flap_down_s",
                  f"must be <= flap_period_s ({self.flap_period_s:g}) (got {self.flap_down_s:g})")

    # ---- conversions ---------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Plain data (TOML-ready): every field, ``outages`` as a list of [t1, t2] lists."""
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["outages"] = [list(w) for w in self.outages]
        return d

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> NetemProfile:
        """A profile from flat keys (the fields); an unknown key is refused naming it."""
        if not isinstance(data, Mapping):
            raise NetemError("", f"a profile must be a table of fields (got {type(data).__name__})")
        for key in data:
            if key not in _FIELDS:
                raise NetemError(str(key), f"unknown field (known: {', '.join(_FIELDS)})")
        return cls(**data)

    def replace(self, **changes: Any) -> NetemProfile:
        """A copy with fields replaced (``profile.replace(**parse_assignments([...]))``), validated."""
        for key in changes:
            if key not in _FIELDS:
                raise NetemError(key, f"unknown field (known: {', '.join(_FIELDS)})")
        return dataclasses.replace(self, **changes)

    def is_down(self, t: float) -> bool:
        """Whether the link is down (outage window or flap) at sample time ``t`` (s)."""
        te = t + _EPS_S
        for t1, t2 in self.outages:
            if t1 <= te < t2:
                return True
        if self.flap_period_s > 0 and self.flap_down_s > 0 and te >= self.flap_start_s:
            return (te - self.flap_start_s) % self.flap_period_s < self.flap_down_s
        return False

    @property
    def tx_time_s(self) -> float:
        """Serialisation time of one packet at ``rate_bps`` (0 if unlimited)."""
        if self.rate_bps == 0:
            return 0.0
        n = self.packet_bytes + self.packet_overhead
        if self.cell_size:
            n = math.ceil(n / self.cell_size) * (self.cell_size + self.cell_overhead)
        return n * 8 / self.rate_bps

    def to_netem(self) -> str:
        """The profile as ``tc qdisc ... netem`` arguments (outages and flapping as the extensions
        ``outage T1-T2`` and ``flap PERIOD DOWN START``, which :func:`parse_netem` reads back). Reading it back
        gives the same profile exactly for times and for probabilities with a short percentage (2.5 %, 0.77 %)."""
        out: list[str] = []
        if self.delay_s or self.jitter_s:
            out += ["delay", _fmt_time(self.delay_s)]
            if self.jitter_s or self.delay_correlation:
                out.append(_fmt_time(self.jitter_s))
                if self.delay_correlation:
                    out.append(_fmt_pct(self.delay_correlation))
            if self.distribution != "uniform":
                out += ["distribution", self.distribution]
        if self.loss_model == "random" and (self.loss or self.loss_correlation):
            out += ["loss", "random", _fmt_pct(self.loss)]
            if self.loss_correlation:
                out.append(_fmt_pct(self.loss_correlation))
        elif self.loss_model == "gemodel":
            out += ["loss", "gemodel"] + [_fmt_pct(v) for v in (self.gemodel_p, self.gemodel_r,
                                                                 self.gemodel_one_minus_h, self.gemodel_one_minus_k)]
        elif self.loss_model == "state":
            out += ["loss", "state"] + [_fmt_pct(v) for v in (self.p13, self.p31, self.p32, self.p23, self.p14)]
        for name in ("duplicate", "corrupt", "reorder"):
            v, c = getattr(self, name), getattr(self, f"{name}_correlation")
            if v or c:
                out += [name, _fmt_pct(v)] + ([_fmt_pct(c)] if c else [])
        if self.reorder and self.reorder_gap != 1:
            out += ["gap", str(self.reorder_gap)]
        if self.rate_bps:
            out += ["rate", _fmt_rate(self.rate_bps)]
            if self.packet_overhead or self.cell_size:
                out.append(str(self.packet_overhead))
                if self.cell_size:
                    out += [str(self.cell_size), str(self.cell_overhead)]
        if self.limit != 1000:
            out += ["limit", str(self.limit)]
        for t1, t2 in self.outages:
            out += ["outage", f"{_fmt_time(t1)}-{_fmt_time(t2)}"]
        if self.flap_period_s:
            out += ["flap", _fmt_time(self.flap_period_s), _fmt_time(self.flap_down_s), _fmt_time(self.flap_start_s)]
        return " ".join(out)


_FIELDS = tuple(f.name for f in fields(NetemProfile))
_DEFAULTS = {f.name: f.default for f in fields(NetemProfile)}


def _need(ok: bool, name: str, problem: str) -> None:
    if not ok:
        raise NetemError(name, problem)


def _outages(value: Any) -> tuple[tuple[float, float], ...]:
    if isinstance(value, str | bytes) or not isinstance(value, Iterable):
        raise NetemError("outages", f"must be a list of [t1, t2] pairs (got {value!r})")
    out = []
    for i, w in enumerate(value):
        if isinstance(w, str | bytes) or not isinstance(w, Iterable) or len(w := tuple(w)) != 2:
            raise NetemError("outages", f"window {i} must be a pair [t1, t2] (got {w!r})")
        for v in w:
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise NetemError("outages", f"window {i}: times must be finite numbers (got {w!r})")
        t1, t2 = float(w[0]), float(w[1])
        _need(0 <= t1 < t2, "outages", f"window {i} must have 0 <= t1 < t2 (got [{t1:g}, {t2:g}])")
        out.append((t1, t2))
    return tuple(out)


def _fmt_exact(value: float, scale: int, unit: str) -> str | None:
    """``value * scale`` written with ``unit`` so that reading it back (``/ scale``) gives ``value`` exactly."""
    for digits in (6, 12, 15, 17):
        text = format(value * scale, f".{digits}g")
        if float(text) / scale == value if scale != 1 else float(text) == value:
            return text + unit
    return None


def _fmt_time(s: float) -> str:
    return (_fmt_exact(s, 1000, "ms") if 0 < s < 1 else None) or _fmt_exact(s, 1, "s") or f"{s!r}s"


def _fmt_pct(p: float) -> str:
    return _fmt_exact(p, 100, "%") or f"{p * 100!r}%"


def _fmt_rate(bps: float) -> str:
    for unit, f in (("gbit", 10**9), ("mbit", 10**6), ("kbit", 10**3)):
        if bps >= f and (bps / f).is_integer():
            return f"{int(bps // f)}{unit}"
    return f"{bps:.17g}bit"


def field_text(name: str, value: float) -> str:
    """One profile field's value for people: times in ms (``40 ms``), probabilities in % (``10%``), rates with
    their unit (``1mbit``), anything else as a number."""
    if name in _TIME:
        return f"{value * 1000:g} ms"
    if name in _PROB:
        return f"{value * 100:g}%"
    if name == "rate_bps":
        return _fmt_rate(value)
    return f"{value:g}"


# ---- the link --------------------------------------------------------------------------------------------
class Delivery(NamedTuple):
    """One copy of a packet that arrives: after ``delay_s`` seconds (from its send time), possibly corrupted
    (``corrupt_bit``: which bit of the (u, y) payload to flip, see :func:`corrupt_values`; -1 if intact);
    ``duplicate`` marks the link's second copy of a packet."""

    delay_s: float
    corrupt: bool = False
    duplicate: bool = False
    corrupt_bit: int = -1


def sample_crc(k: int, t: float, u: float, y: float) -> int:
    """CRC-32 of a sample as the link carries it (k as int64 two's complement -- any int, taken modulo 2^64 --,
    t, u, y as float64, little-endian): the frame check the proxy computes before the link may damage the
    payload, and the twin recomputes to detect it."""
    return _crc32(_pack_sample(k & 0xFFFF_FFFF_FFFF_FFFF, t, u, y))


_pack_sample = struct.Struct("<Qddd").pack
_crc32 = zlib.crc32


def corrupt_values(u: float, y: float, bit: int) -> tuple[float, float]:
    """(u, y) with one bit flipped (netem's corrupt: a single-bit error): ``bit`` in [0, 128), u is bits 0-63,
    y bits 64-127 of their float64 little-endian encodings. The result stays finite, so it can travel as JSON:
    where the flip would make the value NaN or infinite (the top exponent bit of a value in [1, 2), say), the
    mantissa bit ``bit % 52`` of the same value is flipped instead."""
    if not 0 <= bit < PAYLOAD_BITS:
        raise ValueError(f"bit must be in [0, {PAYLOAD_BITS}) (got {bit})")
    raw = bytearray(struct.pack("<dd", u, y))
    raw[bit // 8] ^= 1 << (bit % 8)
    out = struct.unpack("<dd", bytes(raw))
    if not math.isfinite(out[bit // 64]):
        raw[bit // 8] ^= 1 << (bit % 8)  # undo, and flip a mantissa bit of the same value
        b = (bit // 64) * 64 + bit % 52
        raw[b // 8] ^= 1 << (b % 8)
        out = struct.unpack("<dd", bytes(raw))
    return out


class _Correlated:
    """netem's ``get_crandom``: next = (1 - c) * fresh + c * last (the first value is the fresh one)."""

    __slots__ = ("c", "last")

    def __init__(self, c: float) -> None:
        self.c = c
        self.last: float | None = None

    def __call__(self, u: float) -> float:
        v = u if self.last is None else (1.0 - self.c) * u + self.c * self.last
        self.last = v
        return v


_STD_NORMAL = NormalDist()
_new = tuple.__new__  # a named tuple with every field given, without its __new__'s Python call (hot path)


def jitter_quantile(distribution: str, u: float) -> float:
    """The jitter in units of ``jitter_s`` for uniform ``u`` in [0, 1) (see the module docstring)."""
    if distribution == "uniform":
        return 2.0 * u - 1.0
    if distribution == "normal":
        return _normal_x(u)
    if distribution == "pareto":
        return _pareto_x(u)
    if distribution == "paretonormal":
        return min(max(0.25 * _normal_x(u) + 0.75 * _pareto_x(u), _TABLE_MIN), _TABLE_MAX)
    raise NetemError("distribution", f"unknown distribution {distribution!r} (known: {', '.join(DISTRIBUTIONS)})")


def _normal_x(u: float) -> float:
    return _STD_NORMAL.inv_cdf(min(max(u, _NORMAL_Q), 1.0 - _NORMAL_Q))


def _pareto_x(u: float) -> float:
    return min(((1.0 - u) ** (-1.0 / 3.0) - 1.5) * (4.0 / 3.0), _TABLE_MAX)


_BLOCK = 1024  # uniforms of the child streams are drawn this many packets at a time (same sequence as one by one)


class NetemLink:
    """A :class:`NetemProfile` applied to packets in send order (see the module docstring): the reference
    :class:`~twinsync.link.forms.Link`.

    ``rng`` drives the loss model directly (bit-identical with ``FixedDelayBernoulli`` for a delay + random-loss
    profile); the other mechanisms use generators spawned from it. Pure and deterministic: the same profile and
    seed give the same fates.
    """

    def __init__(self, profile: NetemProfile, rng: np.random.Generator) -> None:
        if not isinstance(profile, NetemProfile):
            raise TypeError(f"profile must be a NetemProfile (got {type(profile).__name__})")
        self._rng = rng
        self._gens = dict(zip(_STREAMS, rng.spawn(len(_STREAMS)), strict=True))
        self._block: tuple[list[float], ...] = ()
        self._i = _BLOCK
        self._state = 1  # gemodel: 1 Good, 2 Bad; state: 1..4 (netem's initial states)
        self._gap_count = 0  # packets sent normally since the last reordered one (netem's counter)
        self._held: list[float] = []  # departure times of the copies in the link (a heap)
        self._last_departure = -math.inf  # rate queue: the last copy's departure time
        self._use(profile)
        self.last_loss: str | None = None  # why the last packet sent was lost: random, burst, outage, queue; or None
        self._n = dict.fromkeys(("sent", "delivered", "lost_random", "lost_burst", "lost_outage", "lost_queue",
                                 "duplicated", "corrupted", "reordered"), 0)

    def _use(self, p: NetemProfile) -> None:
        self.profile = p
        c = {name: _Correlated(v) if v else None for name, v in (
            ("loss", p.loss_correlation), ("delay", p.delay_correlation), ("duplicate", p.duplicate_correlation),
            ("corrupt", p.corrupt_correlation), ("reorder", p.reorder_correlation))}
        self._c_loss, self._c_delay, self._c_dup, self._c_corrupt, self._c_reorder = c.values()
        self._tx = p.tx_time_s
        self._down = bool(p.outages) or (p.flap_period_s > 0 and p.flap_down_s > 0)

    def reconfigure(self, profile: NetemProfile) -> None:
        """Go on with another profile from the next packet (a change at run time). The generators go on where
        they are (every packet draws the same uniforms whatever the profile, so the fates stay a function of
        the seed and of the packet at which each change came); the copies in flight keep their departure
        times; a correlation restarts from a fresh value; a different loss model starts in its first state."""
        if not isinstance(profile, NetemProfile):
            raise TypeError(f"profile must be a NetemProfile (got {type(profile).__name__})")
        if profile.loss_model != self.profile.loss_model:
            self._state = 1
        self._use(profile)

    def _refill(self) -> None:
        g = self._gens
        self._block = (g["delay"].random(_BLOCK).tolist(), g["duplicate"].random(_BLOCK).tolist(),
                       g["corrupt"].random(_BLOCK).tolist(), g["reorder"].random(_BLOCK).tolist(),
                       g["copy"].random(2 * _BLOCK).tolist(), g["corrupt_bit"].random(2 * _BLOCK).tolist())
        self._i = 0

    # ---- per packet ----------------------------------------------------------------------------------
    def send(self, k: int, t: float) -> list[Delivery]:
        """The fates of packet ``k`` (sample index; not used by the model) sent at sample time ``t`` (s): [] if
        lost (:attr:`last_loss` says why), one :class:`Delivery` normally, two for a duplicate. Packets must be sent
        in order of ``t``."""
        p = self.profile
        n = self._n
        n["sent"] += 1
        # every draw first, a fixed number per packet and stream
        if p.loss_model == "random" and self._c_loss is None:  # _loss_draw's common case, inline
            lost = "lost_random" if self._rng.random() < p.loss else None
        else:
            lost = self._loss_draw()
        if self._i >= _BLOCK:
            self._refill()
        i = self._i
        self._i = i + 1
        b_delay, b_dup, b_corrupt, b_reorder, b_copy, b_bit = self._block
        u_delay, u_dup, u_corrupt, u_reorder = b_delay[i], b_dup[i], b_corrupt[i], b_reorder[i]
        if self._c_delay is not None:
            u_delay = self._c_delay(u_delay)
        if self._c_dup is not None:
            u_dup = self._c_dup(u_dup)
        if self._c_corrupt is not None:
            u_corrupt = self._c_corrupt(u_corrupt)
        if self._c_reorder is not None:
            u_reorder = self._c_reorder(u_reorder)

        self.last_loss = None
        if self._down and p.is_down(t):
            n["lost_outage"] += 1
            self.last_loss = "outage"
            return []
        if lost is not None:
            n[lost] += 1
            self.last_loss = lost[5:]
            return []
        held = self._held
        while held and held[0] <= t:
            heapq.heappop(held)
        if len(held) >= p.limit:
            n["lost_queue"] += 1
            self.last_loss = "queue"
            return []
        corrupt = u_corrupt < p.corrupt
        if p.reorder > 0 and self._gap_count >= p.reorder_gap - 1 and u_reorder < p.reorder:
            self._gap_count = 0
            n["reordered"] += 1
            delay = 0.0  # sent at once, ahead of the queue (netem: time_to_send = now, head of the queue)
        else:
            self._gap_count += 1
            delay = p.delay_s if p.jitter_s == 0.0 else self._delay(u_delay)  # (_delay's first case, inline)
            if self._tx:
                delay = self._serialise(t, delay)
        heapq.heappush(held, t + delay)
        first = (_new(Delivery, (delay, True, False, int(b_bit[2 * i] * PAYLOAD_BITS))) if corrupt
                 else _new(Delivery, (delay, False, False, -1)))
        if corrupt:
            n["corrupted"] += 1
        if u_dup < p.duplicate and len(held) < p.limit:
            d2 = self._delay(b_copy[2 * i])
            if self._tx:
                d2 = self._serialise(t, d2)
            heapq.heappush(held, t + d2)
            copy = (_new(Delivery, (d2, True, True, int(b_bit[2 * i + 1] * PAYLOAD_BITS)))
                    if b_copy[2 * i + 1] < p.corrupt else _new(Delivery, (d2, False, True, -1)))
            n["duplicated"] += 1
            n["corrupted"] += copy.corrupt
            n["delivered"] += 2
            return [first, copy]
        n["delivered"] += 1
        return [first]

    def _loss_draw(self) -> str | None:
        """Advance the loss model one packet; the counter to charge if the packet is lost, else None."""
        p = self.profile
        rng = self._rng
        if p.loss_model == "random":
            # one draw per packet, always, lost if u < loss: FixedDelayBernoulli's stream
            u = rng.random()
            if self._c_loss is not None:
                u = self._c_loss(u)
            return "lost_random" if u < p.loss else None
        if p.loss_model == "gemodel":
            u_move, u_loss = rng.random(), rng.random()
            if self._state == 1:
                if u_move < p.gemodel_p:
                    self._state = 2
                return "lost_random" if u_loss < p.gemodel_one_minus_k else None
            if u_move < p.gemodel_r:
                self._state = 1
            return "lost_burst" if u_loss < p.gemodel_one_minus_h else None
        u1 = rng.random()  # state
        s = self._state
        if s == 1:
            if u1 < p.p14:
                s = 4
            elif u1 < p.p14 + p.p13:
                s = 3
        elif s == 2:
            if u1 < p.p23:
                s = 3
        elif s == 3:
            if u1 < p.p32:
                s = 2
            elif u1 < p.p32 + p.p31:
                s = 1
        else:
            s = 1
        self._state = s
        return "lost_burst" if s == 3 else "lost_random" if s == 4 else None

    def _delay(self, u: float) -> float:
        p = self.profile
        if p.jitter_s == 0.0:
            return p.delay_s
        return max(0.0, p.delay_s + p.jitter_s * jitter_quantile(p.distribution, u))

    def _serialise(self, t: float, delay: float) -> float:
        """With a rate: behind the previous copy, then its transmission time; the delay from t."""
        departure = max(t + delay, self._last_departure) + self._tx
        self._last_departure = departure
        return departure - t

    # ---- counters ------------------------------------------------------------------------------------
    def stats(self) -> dict[str, int]:
        """Counters so far: sent, delivered (copies, duplicates included), lost (all causes) and per cause
        lost_random, lost_burst, lost_outage, lost_queue; duplicated, corrupted (copies), reordered (sent at once
        by ``reorder``; jitter's reordering is not counted here)."""
        n = dict(self._n)
        n["lost"] = n["lost_random"] + n["lost_burst"] + n["lost_outage"] + n["lost_queue"]
        return n

    def __len__(self) -> int:
        """Copies in the link (sent, not yet departed) as of the last send."""
        return len(self._held)


# ---- expected values (for tests and the fidelity bench) ----------------------------------------------------
def loss_chain(profile: NetemProfile) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The loss model as a Markov chain: stationary distribution pi, transition matrix T and each state's loss
    probability e (the packet's loss drawn in the state it finds -- for ``state``, the state it moves to, which
    is the same chain read one step later). Ignores correlation of ``random`` loss."""
    import numpy as np

    p = profile
    if p.loss_model == "random":
        return np.array([1.0]), np.array([[1.0]]), np.array([p.loss])
    if p.loss_model == "gemodel":
        T = np.array([[1 - p.gemodel_p, p.gemodel_p], [p.gemodel_r, 1 - p.gemodel_r]])
        e = np.array([p.gemodel_one_minus_k, p.gemodel_one_minus_h])
    else:
        T = np.array([[1 - p.p13 - p.p14, 0.0, p.p13, p.p14],
                      [0.0, 1 - p.p23, p.p23, 0.0],
                      [p.p31, p.p32, 1 - p.p31 - p.p32, 0.0],
                      [1.0, 0.0, 0.0, 0.0]])
        e = np.array([0.0, 0.0, 1.0, 1.0])
    return _stationary(T), T, e


def _stationary(T: np.ndarray) -> np.ndarray:
    import numpy as np

    n = len(T)
    A = np.vstack([T.T - np.eye(n), np.ones(n)])
    b = np.zeros(n + 1)
    b[-1] = 1.0
    pi = np.linalg.lstsq(A, b, rcond=None)[0]
    return np.clip(pi, 0.0, None) / np.clip(pi, 0.0, None).sum()


def expected_loss_rate(profile: NetemProfile) -> float:
    """Stationary loss probability of the loss model (outages, queue drops and correlation not included)."""
    pi, _, e = loss_chain(profile)
    return float(pi @ e)


def independent_loss(profile: NetemProfile) -> bool:
    """Whether every packet is lost independently with the same probability ``loss`` (random loss without
    correlation, no outage, flapping, rate queue, queue limit below netem's default or corruption): the
    analytic bound (c) of :mod:`twinsync.scoring.bound` is then exact."""
    p = profile
    return (p.loss_model == "random" and p.loss_correlation == 0 and not p.outages and p.flap_down_s == 0
            and p.rate_bps == 0 and p.limit >= _DEFAULTS["limit"] and p.corrupt == 0)


def expected_mean_burst(profile: NetemProfile) -> float:
    """Mean length of a run of consecutive losses of the loss model: P(loss) / P(loss, then not)."""
    import numpy as np

    pi, T, e = loss_chain(profile)
    lost = float(pi @ e)
    ends = float(np.sum(pi * e * (T @ (1.0 - e))))
    return math.inf if ends == 0 else (lost / ends if lost else 0.0)


def expected_delay_quantile(profile: NetemProfile, q: float) -> float | None:
    """The q-quantile of the delay of a delivered original, where it follows from the profile alone (no rate,
    no delay correlation, reorder with gap 1); else None."""
    import numpy as np

    p = profile
    if p.rate_bps or p.delay_correlation or (p.reorder and p.reorder_gap != 1):
        return None
    f = p.reorder
    if q < f:
        return 0.0
    qq = (q - f) / (1.0 - f) if f < 1 else 0.0
    if p.jitter_s == 0:
        return p.delay_s
    return max(0.0, p.delay_s + p.jitter_s * jitter_quantile(p.distribution, min(qq, np.nextafter(1.0, 0.0))))


# ---- profiles on disk --------------------------------------------------------------------------------------
def profile_names() -> list[str]:
    """The built-in profiles (``configs/net/*.toml``)."""
    return sorted(f.stem for f in PROFILE_DIR.glob("*.toml"))


def load_profile(name_or_path: str | Path) -> NetemProfile:
    """A built-in profile by name (``"wifi-bursty"``) or a TOML file of flat profile fields by path."""
    s = str(name_or_path)
    path = Path(s)
    if not (path.suffix == ".toml" or "/" in s or "\\" in s):
        path = PROFILE_DIR / f"{s}.toml"
        if not path.is_file():
            raise NetemError("", f"unknown network profile {s!r} (built in: {', '.join(profile_names())}; "
                                 "or give a .toml file)")
    if not path.is_file():
        raise NetemError("", f"network profile file {path} not found")
    try:
        data = toml_input.read(path, "network profile")
    except ConfigError as exc:
        raise NetemError(exc.key, exc.problem) from None
    try:
        return NetemProfile.from_dict(data)
    except NetemError as exc:
        raise NetemError(exc.field, f"{exc.problem} (in {path})") from None


# ---- parsing ---------------------------------------------------------------------------------------------
#: Short names accepted by :func:`parse_assignments` (netem's words and the time fields without ``_s``).
ALIASES = {"delay": "delay_s", "jitter": "jitter_s", "rate": "rate_bps", "gap": "reorder_gap",
           "outage": "outages", "flap_period": "flap_period_s", "flap_down": "flap_down_s",
           "flap_start": "flap_start_s"}
_TIME_UNITS = {"s": 1, "sec": 1, "secs": 1, "ms": 1_000, "msec": 1_000, "msecs": 1_000,
               "us": 1_000_000, "usec": 1_000_000, "usecs": 1_000_000, "ns": 1_000_000_000}
_RATE_UNITS = {"bit": 1, "kbit": 10**3, "mbit": 10**6, "gbit": 10**9, "tbit": 10**12,
               "kibit": 2**10, "mibit": 2**20, "gibit": 2**30, "tibit": 2**40,
               "bps": 8, "kbps": 8 * 10**3, "mbps": 8 * 10**6, "gbps": 8 * 10**9, "tbps": 8 * 10**12,
               "kibps": 8 * 2**10, "mibps": 8 * 2**20, "gibps": 8 * 2**30, "tibps": 8 * 2**40}
_SIZE_UNITS = {"b": 1, "k": 1024, "kb": 1024, "m": 1024**2, "mb": 1024**2}
_NUM = re.compile(r"\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*([A-Za-z%]*)\s*")


def _split(text: str) -> tuple[str, str]:
    m = _NUM.fullmatch(text)
    if not m:
        raise ValueError
    return m.group(1), m.group(2).lower()


def _exact_div(num: str, unit_div: int) -> float:
    """``num / unit_div`` rounded once (so "40ms" is exactly the float 0.04)."""
    return float(num) if unit_div == 1 else float(num) / unit_div


def parse_time(text: str, *, bare_ok: bool = True) -> float:
    """``"40ms"`` -> 0.04 s (units s, ms, us, ns; a bare number is seconds if ``bare_ok``)."""
    num, unit = _split(text)
    if not unit:
        if not bare_ok:
            raise ValueError("a bare number is ambiguous here: give a unit, e.g. 40ms (tc reads a bare number "
                             "as microseconds, twinsync's *_s fields as seconds)")
        return float(num)
    if unit not in _TIME_UNITS:
        raise ValueError(f"unknown time unit {unit!r} (s, ms, us, ns)")
    return _exact_div(num, _TIME_UNITS[unit])


def parse_probability(text: str, *, bare_percent: bool = False) -> float:
    """``"2.5%"`` -> 0.025; a bare number is a probability (or a percentage if ``bare_percent``, as tc reads it)."""
    num, unit = _split(text)
    if unit == "%" or (not unit and bare_percent):
        return float(num) / 100
    if unit:
        raise ValueError(f"unknown unit {unit!r} (a probability like 0.025, or a percentage like 2.5%)")
    return float(num)


def parse_rate(text: str) -> float:
    """``"1mbit"`` -> 1e6 bit/s, tc's units: bit kbit mbit gbit (SI), kibit mibit (IEC), and bps kbps mbps (BYTES
    per second, as tc); a bare number is bit/s."""
    num, unit = _split(text)
    if not unit:
        return float(num)
    if unit not in _RATE_UNITS:
        raise ValueError(f"unknown rate unit {unit!r} (bit, kbit, mbit, gbit; kibit, mibit; bps, kbps, mbps = bytes/s)")
    return float(num) * _RATE_UNITS[unit]


def _parse_int(text: str, units: dict[str, int] | None = None) -> int:
    num, unit = _split(text)
    factor = 1
    if unit:
        if not units or unit not in units:
            raise ValueError(f"unknown unit {unit!r}")
        factor = units[unit]
    v = float(num) * factor
    if not v.is_integer():
        raise ValueError(f"{text!r} is not a whole number")
    return int(v)


def _parse_outages(text: str) -> tuple[tuple[float, float], ...]:
    out = []
    for part in filter(None, (s.strip() for s in text.split(","))):
        m = re.fullmatch(r"(.+?)\s*-\s*(.+)", part)
        if not m:
            raise ValueError(f"an outage is T1-T2, e.g. 20s-22s (got {part!r})")
        out.append((parse_time(m.group(1)), parse_time(m.group(2))))
    return tuple(out)


def _parse_value(name: str, text: str, alias: bool) -> Any:
    if name in _TIME:
        return parse_time(text, bare_ok=not (alias and name in ("delay_s", "jitter_s")))
    if name in _PROB:
        return parse_probability(text)
    if name == "rate_bps":
        return parse_rate(text)
    if name == "packet_bytes":
        return _parse_int(text, _SIZE_UNITS)
    if name in _INT:
        return _parse_int(text, _SIZE_UNITS if name in ("packet_overhead", "cell_size", "cell_overhead") else None)
    if name == "outages":
        return _parse_outages(text)
    return text.strip()


def parse_field(name: str, text: str) -> Any:
    """One field's value from text with units (``parse_field("delay_s", "40ms")`` -> 0.04); ValueError if not."""
    if name not in _FIELDS:
        raise ValueError(f"unknown field {name!r}")
    return _parse_value(name, text, alias=False)


def parse_assignments(items: Iterable[str]) -> dict[str, Any]:
    """``["loss=0.1", "jitter=10ms", "delay=40ms", "rate=1mbit"]`` -> ``{"loss": 0.1, "jitter_s": 0.01, ...}``:
    field values (not yet validated as a profile: use ``profile.replace(**d)`` or ``NetemProfile(**d)``).

    Keys: the fields, or the short names of :data:`ALIASES`. Values: times with s/ms/us/ns (a bare number is
    seconds for a ``*_s`` field; ``delay=``/``jitter=`` need a unit, since tc reads a bare number as µs);
    probabilities as 0.025 or 2.5%; rates in tc's units (bit, kbit, mbit...; ``bps`` is bytes/s as in tc);
    ``outages=20s-22s,30-31``; sizes in bytes (``k`` = 1024). A :class:`NetemError` names the field."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = str(item).partition("=")
        key = key.strip()
        if not sep or not key:
            raise NetemError("", f"expected FIELD=VALUE (got {item!r})")
        name = ALIASES.get(key, key)
        if name not in _FIELDS:
            raise NetemError(key, f"unknown field (known: {', '.join(_FIELDS)}; short names: {', '.join(ALIASES)})")
        try:
            out[name] = _parse_value(name, value, alias=name != key)
        except ValueError as exc:
            raise NetemError(name, f"cannot read {value.strip()!r}{': ' + str(exc) if str(exc) else ''}") from None
    return out


def requested_profile(current: NetemProfile, request: Mapping[str, Any]) -> NetemProfile:
    """The profile a run-time change asks for, validated whole (a :class:`NetemError` names what is wrong; the
    current profile is then to be kept). ``request`` is one of::

        {"set": {"loss": 0.1, "jitter_s": 0.01}}        fields in SI units, on top of the current profile
        {"assign": "loss=10% jitter=10ms"}              the same with units (parse_assignments)
        {"profile": "wifi-bursty"}                     a built-in profile (or a TOML file on the proxy's host)
        {"profile": {...every field...}}                a whole profile

    optionally with both a ``profile`` and ``set``/``assign`` (applied on top of it)."""
    if not isinstance(request, Mapping):
        raise NetemError("", f"a change must be a JSON object (got {type(request).__name__})")
    unknown = sorted(set(request) - {"set", "assign", "profile"})
    if unknown:
        raise NetemError("", f"unknown request key(s) {', '.join(map(repr, unknown))} (known: set, assign, profile)")
    if not request:
        raise NetemError("", "an empty change (give set, assign or profile)")
    base = current
    prof = request.get("profile")
    if prof is not None:
        if isinstance(prof, str):
            base = load_profile(prof)
        elif isinstance(prof, Mapping):
            base = NetemProfile.from_dict(prof)
        else:
            raise NetemError("profile", f"must be a profile name or a table of fields (got {prof!r})")
    changes: dict[str, Any] = {}
    if "set" in request:
        if not isinstance(request["set"], Mapping):
            raise NetemError("set", f"must be a table of fields (got {request['set']!r})")
        changes.update(request["set"])
    if "assign" in request:
        text = request["assign"]
        if not isinstance(text, str):
            raise NetemError("assign", f"must be a string such as 'loss=10% jitter=10ms' (got {text!r})")
        changes.update(parse_assignments(text.split()))
    if "outages" in changes and isinstance(changes["outages"], list):
        changes["outages"] = tuple(tuple(w) if isinstance(w, list) else w for w in changes["outages"])
    return base.replace(**changes)


def parse_netem(spec: str | Iterable[str]) -> dict[str, Any]:
    """The arguments of ``tc qdisc add dev X root netem ...`` as profile fields, e.g.
    ``"delay 50ms 20ms distribution paretonormal loss 1% reorder 0.5%"``. Percentages may be bare (tc reads
    ``loss 1`` as 1 %); times need a unit. netem's defaults for omitted trailing values are filled in: gemodel
    r = 1 - p, 1-h = 100 %, 1-k = 0; state p31 = 1 - p13, p32 = p23 = p14 = 0. Extensions (not tc):
    ``outage T1-T2`` (repeatable) and ``flap PERIOD DOWN [START]``. Unsupported options are refused."""
    tokens = spec.split() if isinstance(spec, str) else [str(t) for t in spec]
    out: dict[str, Any] = {}
    outages: list[tuple[float, float]] = []
    i = 0

    def more() -> bool:
        return i < len(tokens) and _NUM.fullmatch(tokens[i]) is not None

    def take(name: str, parse) -> Any:
        nonlocal i
        if i >= len(tokens):
            raise NetemError(name, "missing value")
        text = tokens[i]
        i += 1
        try:
            return parse(text)
        except ValueError as exc:
            raise NetemError(name, f"cannot read {text!r}{': ' + str(exc) if str(exc) else ''}") from None

    def pct(text: str) -> float:
        return parse_probability(text, bare_percent=True)

    def tm(text: str) -> float:
        return parse_time(text, bare_ok=False)

    while i < len(tokens):
        word = tokens[i].lower()
        i += 1
        if word in ("delay", "latency"):
            out["delay_s"] = take("delay_s", tm)
            if more():
                out["jitter_s"] = take("jitter_s", tm)
                if more():
                    out["delay_correlation"] = take("delay_correlation", pct)
        elif word == "distribution":
            out["distribution"] = take("distribution", str)
        elif word in ("loss", "drop"):
            kind = tokens[i].lower() if i < len(tokens) else ""
            if kind in ("random", "gemodel", "ge", "state", "gimodel", "gi"):
                i += 1
            else:
                kind = "random"
            if kind == "random":
                out["loss_model"] = "random"
                out["loss"] = take("loss", pct)
                if more():
                    out["loss_correlation"] = take("loss_correlation", pct)
            elif kind in ("gemodel", "ge"):
                out["loss_model"] = "gemodel"
                gp = out["gemodel_p"] = take("gemodel_p", pct)
                out["gemodel_r"], out["gemodel_one_minus_h"], out["gemodel_one_minus_k"] = 1 - gp, 1.0, 0.0
                for name in ("gemodel_r", "gemodel_one_minus_h", "gemodel_one_minus_k"):
                    if not more():
                        break
                    out[name] = take(name, pct)
            else:
                out["loss_model"] = "state"
                p13 = out["p13"] = take("p13", pct)
                out["p31"], out["p32"], out["p23"], out["p14"] = 1 - p13, 0.0, 0.0, 0.0
                for name in ("p31", "p32", "p23", "p14"):
                    if not more():
                        break
                    out[name] = take(name, pct)
        elif word in ("duplicate", "corrupt", "reorder"):
            out[word] = take(word, pct)
            if more():
                out[f"{word}_correlation"] = take(f"{word}_correlation", pct)
        elif word == "gap":
            out["reorder_gap"] = take("reorder_gap", _parse_int)
        elif word == "rate":
            out["rate_bps"] = take("rate_bps", parse_rate)
            for name in ("packet_overhead", "cell_size", "cell_overhead"):
                if not more():
                    break
                out[name] = take(name, _parse_int)
        elif word == "limit":
            out["limit"] = take("limit", _parse_int)
        elif word == "outage":
            outages += take("outages", _parse_outages)
        elif word == "flap":
            out["flap_period_s"] = take("flap_period_s", tm)
            out["flap_down_s"] = take("flap_down_s", tm)
            if more():
                out["flap_start_s"] = take("flap_start_s", tm)
        else:
            raise NetemError("", f"unsupported netem option {tokens[i - 1]!r} (supported: delay, distribution, loss "
                                 "[random|gemodel|state], duplicate, corrupt, reorder, gap, rate, limit, outage, flap)")
    if outages:
        out["outages"] = tuple(outages)
    return out



def uplink_link(cfg: RunConfig) -> NetemLink:
    """The run's uplink (``network.link()`` as a netem link), drawing from the run seed's ``link`` stream."""
    from twinsync.seeds import rng_for

    return NetemLink(cfg.network.link(), rng_for(cfg.seed, "link"))

__all__ = ["ALIASES", "DISTRIBUTIONS", "Delivery", "LOSS_MODELS", "NetemError", "NetemLink", "NetemProfile",
           "PAYLOAD_BITS", "PROFILE_DIR", "corrupt_values", "expected_delay_quantile", "expected_loss_rate",
           "expected_mean_burst", "field_text", "independent_loss", "jitter_quantile", "load_profile", "loss_chain",
           "parse_assignments", "parse_field", "parse_netem", "parse_probability", "parse_rate", "parse_time",
           "profile_names", "requested_profile", "sample_crc", "uplink_link"]
