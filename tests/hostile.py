"""Hypothesis strategies of well-formed hostile messages: each one is refused by the consumer it targets whatever
the state of the run (an index outside the run or far outside every window, a value beyond the run's physical
limits, t not k Ts, junk in a free-form field, a control body of the wrong types), so a run fed them must give
exactly the numbers of a clean run. Used by tests/test_hostile.py (pure cores, many examples) and its one real
lockstep run (messages drawn up front)."""

from __future__ import annotations

import dataclasses
import json

from hypothesis import strategies as st

from twinsync.limits import Limits
from twinsync.link.impairment import Packet
from twinsync.link.netem import NetemProfile
from twinsync.wire.messages import (
    CloudFrame,
    Control,
    Delivered,
    Keys,
    LinkEvent,
    NetChange,
    Rejection,
    TruthSample,
    TwinSample,
    UplinkSample,
    encode,
)

LIM = Limits()  # the default configuration's
TS = LIM.Ts
I64 = 2**63 - 1

_NETEM_FIELDS = {f.name for f in dataclasses.fields(NetemProfile)}
junk_text = st.text(max_size=300)
#: finite floats beyond the limits of a position and an input (NaN-free, some huge)
huge_y = st.floats(LIM.y_max * 1.01, 1e300).flatmap(lambda v: st.sampled_from([v, -v]))
huge_u = st.floats(LIM.u_max * 1.01, 1e300).flatmap(lambda v: st.sampled_from([v, -v]))
ok_y = st.floats(-1.0, 2.0)
ok_u = st.floats(-LIM.u_max / 2, LIM.u_max / 2)
ns = st.integers(0, 2**62)


def bad_index(n: int) -> st.SearchStrategy[int]:
    """An index no stream of an n-sample run (window W) ever accepts: negative, or at n + W and beyond (far
    future, up to the largest int64)."""
    return st.one_of(st.integers(-I64, -1), st.integers(n + LIM.window + 1, I64))


def bad_time(k: int) -> st.SearchStrategy[float]:
    """A sample time that is not k Ts (by more than a millisecond, or absurd)."""
    off = st.floats(1e-3, 1e300).flatmap(lambda v: st.sampled_from([v, -v]))
    return off.map(lambda o: k * TS + o)


@st.composite
def bad_sample(draw, n: int, kinds=("index", "time", "y", "u")) -> tuple[int, float, float, float]:
    """(k, t, u, y) of a sample with at least one thing no run produces."""
    kind = draw(st.sampled_from(kinds))
    k = draw(bad_index(n)) if kind == "index" else draw(st.integers(0, n - 1))
    t = draw(bad_time(k)) if kind == "time" else (k * TS if abs(k) < 2**52 else draw(st.floats(-1e300, 1e300)))
    u = draw(huge_u) if kind == "u" else draw(ok_u)
    y = draw(huge_y) if kind == "y" else draw(ok_y)
    return k, t, u, y


def bad_packets(n: int) -> st.SearchStrategy[Packet]:
    """Delivered packets a twin must refuse (index, time, or values)."""
    return bad_sample(n).map(lambda s: Packet(*s))


@st.composite
def bad_truth(draw, n: int, plant: str = "p0") -> TruthSample:
    if draw(st.booleans()):
        k, t, u, y = draw(bad_sample(n))
        return TruthSample(plant, k, t, draw(ok_y), 0.0, u, y, draw(ok_y), draw(st.booleans()))
    k = draw(st.integers(0, n - 1))  # a valid index with an absurd true position, velocity or setpoint
    r, rdot, sp = draw(ok_y), draw(st.floats(-1.0, 1.0)), draw(ok_y)
    which = draw(st.sampled_from(["r", "rdot", "setpoint"]))
    if which == "r":
        r = draw(huge_y)
    elif which == "rdot":
        rdot = draw(st.floats(LIM.rdot_max * 1.01, 1e300).flatmap(lambda v: st.sampled_from([v, -v])))
    else:
        sp = draw(huge_y)
    return TruthSample(plant, k, k * TS, r, rdot, 0.0, 0.1, sp, False)


@st.composite
def bad_twin(draw, n: int, arch: str, plant: str = "p0") -> TwinSample:
    kind = draw(st.sampled_from(["sample", "arch", "latest"]))
    if kind == "sample":
        k, t, _, y = draw(bad_sample(n, kinds=("index", "time", "y")))
        return TwinSample(plant, arch, k, t, y, None, draw(ns))
    k = draw(st.integers(0, n - 1))
    if kind == "arch":
        other = draw(junk_text.filter(lambda s: s != arch))
        return TwinSample(plant, other, k, k * TS, draw(ok_y), None, draw(ns))
    latest = draw(st.one_of(st.integers(-I64, -1), st.integers(k + LIM.window + 2, I64)))
    return TwinSample(plant, arch, k, k * TS, draw(ok_y), latest, draw(ns))


@st.composite
def bad_uplink(draw, n: int, plant: str = "p0") -> UplinkSample:
    k, t, u, y = draw(bad_sample(n))
    return UplinkSample(plant, k, t, u, y, draw(ns))


@st.composite
def bad_link(draw, n: int, plant: str = "p0") -> LinkEvent:
    kind = draw(st.sampled_from(["sample", "delay", "copies", "cause"]))
    if kind == "sample":
        k, t, _, _ = draw(bad_sample(n, kinds=("index", "time")))
        return LinkEvent(plant, k, t, False, 0.04, draw(ns), draw(ns))
    k = draw(st.integers(0, n - 1))
    if kind == "delay":
        d = draw(st.one_of(st.floats(-1e300, -1e-9), st.floats(LIM.delay_max * 1.01, 1e300)))
        return LinkEvent(plant, k, k * TS, False, d, draw(ns), draw(ns))
    if kind == "copies":
        copies = draw(st.one_of(st.integers(-I64, 0), st.integers(3, I64)))
        return LinkEvent(plant, k, k * TS, False, 0.04, draw(ns), draw(ns), None, copies)
    cause = draw(junk_text.filter(lambda s: not s.isascii() or not s.islower() or len(s) > 16 or not s))
    return LinkEvent(plant, k, k * TS, True, 0.0, draw(ns), None, cause, 0)


@st.composite
def bad_frame(draw, n: int, plant: str = "p0") -> CloudFrame:
    """A cloud frame no twin or evaluator takes: its tick is outside the run (its packets are anything)."""
    tick = draw(st.one_of(st.integers(-I64, -1), st.integers(n, I64)))
    pkts = draw(st.lists(bad_sample(n), max_size=3))
    return CloudFrame(plant, tick, tuple(Delivered(k, t, u, y, 0, 0) for k, t, u, y in pkts))


_BODY_VALUES = st.one_of(st.none(), st.booleans(), st.integers(-I64, I64), st.floats(allow_nan=False,
                         allow_infinity=False), junk_text, st.lists(st.integers(), max_size=3),
                         st.dictionaries(junk_text, st.integers(), max_size=2))


@st.composite
def bad_control(draw, plant: str = "p0") -> Control:
    """A start, end or done whose body is not its kind's (a field of the wrong type or out of range, an unknown
    field), or a control of an unknown kind."""
    kind = draw(st.sampled_from(["start", "end", "done", "other"]))
    if kind == "other":
        return Control(plant, draw(junk_text.filter(lambda s: s not in ("start", "end", "done"))), {})
    body: dict = {"start": {"n": 600, "t0_ns": 0, "Ts": TS}, "end": {"n": 600}, "done": {"log": "x"}}[kind]
    field = draw(st.sampled_from([*body, "unknown"]))
    if field == "unknown":
        name = draw(junk_text.filter(lambda s: s not in {"n", "t0_ns", "Ts", "clock", "seed", "scenario", "config",
                                                         "replay_of", "stream", "speed", "samples_off_beam",
                                                         "first_off_beam_s", "log"}))
        return Control(plant, kind, {**body, name: draw(_BODY_VALUES)})
    bad = {"n": st.one_of(st.integers(-I64, -1 if kind == "end" else 0), st.integers(10**8 + 1, I64), junk_text,
                          st.booleans(), st.floats(0.5, 1e9)),
           "t0_ns": st.one_of(st.integers(-I64, -1), junk_text, st.booleans()),
           "Ts": st.one_of(st.floats(-1e300, 0.0), st.floats(3600.0, 1e300), junk_text, st.booleans()),
           "log": st.one_of(st.integers(), st.booleans(), st.lists(st.integers(), max_size=2),
                            st.text(min_size=4097, max_size=4200))}[field]
    return Control(plant, kind, {**body, field: draw(bad)})


@st.composite
def bad_net(draw, n: int, plant: str = "p0") -> NetChange:
    kind = draw(st.sampled_from(["index", "profile", "label", "source"]))
    k = draw(bad_index(n)) if kind == "index" else draw(st.integers(0, n - 1))
    profile = {"delay_s": 0.04}
    if kind == "profile":
        profile = draw(st.dictionaries(junk_text.filter(lambda s: s not in _NETEM_FIELDS), _BODY_VALUES,
                                       min_size=1, max_size=3))
    label = draw(st.text(min_size=1001, max_size=1100)) if kind == "label" else "hostile"
    source = draw(junk_text.filter(lambda s: s not in ("start", "set"))) if kind == "source" else "set"
    return NetChange(plant, k, k * TS if abs(k) < 2**52 else 0.0, label, profile, source, draw(ns))


@st.composite
def bad_rejection(draw, plant: str = "p0", kinds=("mismatch", "service", "count")) -> tuple[str, Rejection]:
    """(the service on whose key it comes, a rejection the evaluator refuses): a service that is not the key's
    (the evaluator service checks that), not one of the run's, or a count below 1."""
    kind = draw(st.sampled_from(kinds))
    svc = draw(st.sampled_from(["plant", "proxy", "twin"]))
    reason, key = draw(st.text("abcdefgh-", min_size=1, max_size=20)), draw(st.text(max_size=50))
    if kind == "mismatch":
        other = draw(st.sampled_from(["plant", "proxy", "twin"]).filter(lambda s: s != svc))
        return svc, Rejection(plant, other, key, reason, "x", None, draw(st.integers(1, I64)))
    if kind == "service":
        other = draw(st.text(max_size=32).filter(lambda s: s not in ("plant", "proxy", "twin")))
        return svc, Rejection(plant, other, key, reason, "x", None, draw(st.integers(1, I64)))
    return svc, Rejection(plant, svc, key, reason, "x", None, draw(st.integers(-I64, 0)))


def raw_payloads() -> st.SearchStrategy[bytes]:
    """Payloads that are not a valid message: junk bytes, JSON of the wrong shape, a body that is not an object."""
    msg = json.loads(encode(Control("p0", "start", {"n": 600})))
    return st.one_of(
        st.binary(max_size=200),
        st.builds(lambda v: json.dumps(v).encode(), _BODY_VALUES),
        _BODY_VALUES.filter(lambda v: not isinstance(v, dict)).map(lambda v: json.dumps({**msg, "body": v}).encode()),
    )


@st.composite
def hostile_puts(draw, keys: Keys, n: int, arch: str) -> tuple[str, bytes]:
    """One (key, payload) a hostile injector puts during a run of ``n`` samples: on every key of the run."""
    target = draw(st.sampled_from(["truth", "twin", "uplink", "link", "cloud", "start", "end", "done", "net",
                                   "rejected", "raw", "unknown-key", "other-plant"]))
    if target == "truth":
        return keys.truth, encode(draw(bad_truth(n)))
    if target == "twin":
        return keys.twin, encode(draw(bad_twin(n, arch)))
    if target == "uplink":
        return keys.uplink, encode(draw(bad_uplink(n)))
    if target == "link":
        return keys.link, encode(draw(bad_link(n)))
    if target == "cloud":
        return keys.cloud, encode(draw(bad_frame(n)))
    if target in ("start", "end", "done"):
        msg = draw(bad_control())
        return keys.control(draw(st.sampled_from(["start", "end", "done"]))), encode(msg)
    if target == "net":
        return keys.net, encode(draw(bad_net(n)))
    if target == "rejected":
        svc, msg = draw(bad_rejection())
        return keys.rejected(svc), encode(msg)
    if target == "raw":
        key = draw(st.sampled_from([keys.truth, keys.twin, keys.uplink, keys.link, keys.cloud, keys.net,
                                    keys.control("start"), keys.control("done"), keys.rejected("proxy")]))
        return key, draw(raw_payloads())
    if target == "unknown-key":
        return f"{keys.prefix}/{draw(st.sampled_from(['x', 'alive2', 'control2/a', 'rejected', 'twin/x']))}", b"{}"
    k = draw(st.integers(0, n - 1))
    return keys.truth, encode(TruthSample("other", k, k * TS, 0.5, 0.0, 0.0, 0.5, 0.5, False))
