"""The evaluator's lockstep batches taken as a whole (EvaluatorNode.take_batch and the bulk parts under it) against
the same messages checked and recorded one by one: the same verdicts, log times, derived messages, state and
scores, bit for bit; and the bulk helpers (scoring, outage windows, MCAP columns) against their one-at-a-time
forms. Pure cores, no Zenoh."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from twinsync.logs.mcap_log import RunLogWriter
from twinsync.nodes import EvaluatorNode
from twinsync.nodes.outage import KWindows, OutageTracker
from twinsync.scoring.recovery import RecoveryStream
from twinsync.scoring.streaming import RunScore
from twinsync.wire.messages import (
    CloudFrame,
    Control,
    Delivered,
    ErrorSample,
    LinkEvent,
    TruthSample,
    TwinSample,
    UplinkSample,
    WireError,
    decode,
    decode_all,
    encode,
    logged_errors,
    logged_json,
    to_obj,
)

Ts = 0.01
T0 = 1_700_000_000 * 10**9


def streams(n: int, seed: int, alarm_ks: set[int], lost: set[int]) -> dict[str, list]:
    """A lockstep run's five streams (in-range values, alarms raised and cleared at ``alarm_ks``)."""
    rng = np.random.default_rng(seed)
    r = 0.1 + 0.05 * np.sin(np.arange(n) / 40.0)
    y_twin = r + rng.normal(0, 0.003, n)
    out: dict[str, list] = {s: [] for s in ("uplink", "truth", "link", "cloud", "twin")}
    alarm = False
    for k in range(n):
        t, u, y, sent = k * Ts, float(rng.uniform(-0.4, 0.4)), float(r[k] + rng.normal(0, 1e-3)), T0 + k * 10**7
        out["uplink"].append(UplinkSample("p0", k, t, u, y, sent))
        out["truth"].append(TruthSample("p0", k, t, float(r[k]), float(rng.normal(0, 0.1)), u, y, 0.15,
                                        bool(k % 97 == 5)))
        gone = k in lost
        out["link"].append(LinkEvent("p0", k, t, gone, 0.02, sent, None if gone else sent + 2 * 10**7,
                                     "random" if gone else None, 0 if gone else 1, 0))
        out["cloud"].append(CloudFrame("p0", k, () if k < 2 or k - 2 in lost else (
            Delivered(k - 2, (k - 2) * Ts, 0.1, 0.1, T0, T0 + k * 10**7),)))
        if k in alarm_ks:
            alarm = not alarm
        out["twin"].append(TwinSample("p0", "kalman", k, t, float(y_twin[k]), max(0, k - 2), sent, 0.5, 0.001,
                                      alarm, k % 50 == 7))
    return out


def node_of(n: int, fault_t: float | None) -> EvaluatorNode:
    node = EvaluatorNode(Ts, now=0.0, clock="lockstep", fault_t=fault_t, arch="kalman")
    node.recovery = RecoveryStream(Ts, 300, KWindows())
    start = Control("p0", "start", {"n": n, "Ts": Ts, "t0_ns": T0, "clock": "lockstep"})
    node.record(start, 0.0)
    return node


def one_by_one(node: EvaluatorNode, msgs: list, now: float, arrival: int) -> list:
    """What the service's take() does with each item: check, log time, record (and the derived log times)."""
    out = []
    for m in msgs:
        why = node.check(m, now)
        if why is not None:
            out.append(("refused", why.code, why.k))
            continue
        out.append(("item", node.log_time_ns(m, arrival)))
        for d in node.record(m, now, arrival):
            out.append((to_obj(d), node.log_time_ns(d, arrival)))
    return out


def bulk(node: EvaluatorNode, msgs: list, now: float, arrival: int) -> tuple[list, bool]:
    got = node.take_batch(msgs, now, arrival)
    if got is None:
        return one_by_one(node, msgs, now, arrival), False
    out, j = [], 0
    e = got.errors
    for i, t in enumerate(got.times):
        out.append(("item", t))
        if e is not None:
            d = ErrorSample("p0", e.k[i], e.t[i], e.e_true[i], e.e_measured[i], e.band[i])
            out.append((to_obj(d), e.times[i]))
        while j < len(got.alarms) and got.alarms[j][0] == i:
            out.append((to_obj(got.alarms[j][1]), got.alarms[j][2]))
            j += 1
    return out, True


def state(node: EvaluatorNode) -> dict:
    scored = node.finish()
    return {"counts": node.counts(), "scored": scored, "abs": node.abs_err_sum, "n_scored": node.scored,
            "lag": list(node.lag), "alarm": (node.alarm_up, node.alarms_raised), "low": node._low,
            "newest": dict(node._newest), "windows": {c.__name__: w.newest for c, w in node._windows.items()},
            "last_log": node._last_log_ns, "recovery": node.recovery.result([]), "live": node.live()._replace(
                twin_lag_ms=0.0)}


@settings(max_examples=25, deadline=None)
@given(n=st.integers(40, 400), B=st.integers(1, 80), seed=st.integers(0, 2**16), lag=st.integers(0, 3),
       alarm_ks=st.sets(st.integers(0, 399), max_size=6), lost=st.sets(st.integers(0, 399), max_size=8),
       fault=st.booleans(), hostile=st.one_of(st.none(), st.tuples(st.sampled_from(
           ["uplink", "truth", "link", "cloud", "twin"]), st.integers(0, 399), st.sampled_from(
           ["dup", "far", "range", "time", "swap"]))))
def test_a_batch_taken_whole_equals_its_items_one_by_one(n, B, seed, lag, alarm_ks, lost, fault, hostile):
    s = streams(n, seed, alarm_ks, lost)
    if hostile is not None:  # one bad item somewhere: that batch goes item by item, with the same verdicts
        name, k, how = hostile
        k %= n
        m = s[name][k]
        if how == "dup":
            s[name].insert(k, m)
        elif how == "far":
            s[name][k] = m.__class__(**{**{f: getattr(m, f) for f in m.__struct_fields__},
                                        **({"tick": k + 500} if name == "cloud" else {"k": k + 500})})
        elif how == "range" and name in ("uplink", "truth", "twin"):
            s[name][k] = m.__class__(**{**{f: getattr(m, f) for f in m.__struct_fields__}, "y": 99.0})
        elif how == "time" and name != "cloud":
            s[name][k] = m.__class__(**{**{f: getattr(m, f) for f in m.__struct_fields__}, "t": m.t + 0.5})
        elif how == "swap" and k + 1 < n:
            s[name][k], s[name][k + 1] = s[name][k + 1], s[name][k]
    fault_t = 0.4 if fault else None
    a, b = node_of(n, fault_t), node_of(n, fault_t)
    out_a, out_b, whole = [], [], 0
    order = []  # the services' order: a batch of each stream per B samples, the twin ``lag`` batches behind
    starts = list(range(0, n, B))
    for j, i in enumerate(starts):
        for name in ("uplink", "truth", "link", "cloud"):
            order.append((name, i))
        if j >= lag:
            order.append(("twin", starts[j - lag]))
    order += [("twin", i) for i in starts[max(0, len(starts) - lag):]]
    for step, (name, i) in enumerate(order):
        end = i + B if i + B < n else len(s[name])  # (the last batch takes any inserted duplicate)
        msgs = s[name][i:end]
        now, arrival = step * 0.001, T0 + step * 1000
        got, taken = bulk(a, msgs, now, arrival)
        whole += taken
        out_a += got
        out_b += one_by_one(b, msgs, now, arrival)
    assert out_a == out_b
    assert state(a) == state(b)
    if hostile is None and n >= 2 * B:
        assert whole > 0  # the common case is taken whole


def test_a_twin_batch_ahead_of_its_truth_is_taken_item_by_item():
    s = streams(64, 1, set(), set())
    node = node_of(64, None)
    assert node.take_batch(s["twin"][:32], 0.0, T0) is None  # no truth yet: nothing taken
    assert node.counts()["logged"]["twin"] == 0
    assert node.take_batch(s["truth"][:32], 0.0, T0) is not None
    got = node.take_batch(s["twin"][:32], 0.0, T0)
    assert got is not None and got.errors.k == list(range(32)) and node.score.samples == 32


@settings(max_examples=60, deadline=None)
@given(n=st.integers(3, 600), cuts=st.lists(st.integers(1, 600), max_size=6), seed=st.integers(0, 2**16),
       fault_t=st.one_of(st.none(), st.floats(0.0, 6.0)))
def test_score_add_many_equals_add_one_by_one(n, cuts, seed, fault_t):
    rng = np.random.default_rng(seed)
    t = (np.arange(n) * Ts).tolist()
    r = rng.normal(0.1, 0.05, n).tolist()
    y = rng.normal(0.1, 0.05, n).tolist()
    u = rng.uniform(-0.6, 0.6, n).tolist()
    off = (rng.random(n) < 0.02).tolist()
    scale = np.where(np.sin(np.arange(n) / (20 + seed % 50)) > -0.3, 0.0002, 0.01)  # in and out of sync
    yt = (np.array(r) + rng.normal(0, 1, n) * scale).tolist()
    alarm = (np.sin(np.arange(n) / (7 + seed % 13)) > 0.6).tolist()
    fault = (np.sin(np.arange(n) / (11 + seed % 17)) > 0.8).tolist()  # the fault detector's flag
    one, many = RunScore(Ts, 0.5, fault_t, detector=True), RunScore(Ts, 0.5, fault_t, detector=True)
    one.links.delay = many.links.delay = 50  # (some counted before the end)
    many.links.change(0, "a")
    one.links.change(0, "a")
    for args in zip(t, r, y, u, off, yt, alarm, fault, strict=True):
        one.add(*args)
    edges = sorted({0, n, *(c % n for c in cuts)})
    for a, b in zip(edges, edges[1:], strict=False):
        many.add_many(t[a:b], r[a:b], y[a:b], u[a:b], off[a:b], yt[a:b], alarm[a:b], fault[a:b])
    assert many.scored() == one.scored()
    for x, y in ((many.twin.true, one.twin.true), (many.twin.meas, one.twin.meas)):
        assert (x.n, x.sum_abs, x.sum_sq, x.max_after) == (y.n, y.sum_abs, y.sum_sq, y.max_after)
        for sx, sy in ((x.settling, y.settling), (x.robust, y.robust), (x.rms, y.rms)):
            assert [getattr(sx, f) for f in sx.__slots__] == [getattr(sy, f) for f in sy.__slots__]
    assert [getattr(many.twin.resync, f) for f in many.twin.resync.__slots__] == [
        getattr(one.twin.resync, f) for f in one.twin.resync.__slots__]
    assert vars(many.twin.alarm) == vars(one.twin.alarm)
    assert list(many.links._pending) == list(one.links._pending)


@given(ops=st.lists(st.tuples(st.booleans(), st.integers(0, 60), st.integers(0, 12)), max_size=30))
def test_kwindows_ranges_equal_each_k(ops):
    one, ranged = KWindows(), KWindows()
    for add, a, length in ops:
        b = a + length
        for k in range(a, b + 1):
            (one.add if add else one.discard)(k)
        (ranged.add_range if add else ranged.discard_range)(a, b)
        assert ranged.windows() == one.windows() and len(ranged) == len(one)
        assert ranged.overlaps(a, b) == any(k in one for k in range(a, b + 1))


@given(ks=st.lists(st.tuples(st.booleans(), st.integers(0, 200), st.integers(0, 20)), max_size=20))
def test_outage_tracker_ranges_equal_each_k(ks):
    one, ranged = OutageTracker(16), OutageTracker(16)
    for uplink, a, length in ks:
        b = a + length
        if uplink:
            for k in range(a, b + 1):
                one.uplink(k)
            ranged.uplinks(a, b)
        else:
            for k in range(a, b + 1):
                one.link(k)
            ranged.links(a, b)
        assert ranged.unfated.windows() == one.unfated.windows()
        assert ranged._waiting.windows() == one._waiting.windows() and ranged.newest == one.newest


def test_logged_errors_are_logged_json_of_each():
    rng = np.random.default_rng(3)
    k = list(range(200))
    cols = [(rng.normal(0, 1, 200) * 10.0 ** rng.integers(-20, 20, 200)).tolist() for _ in range(4)]
    cols[0][7] = 1e16  # (Python's repr: 1e+16)
    cols[1][9] = -0.0
    assert logged_errors("p\u00e9", k, *cols) == [logged_json(ErrorSample("p\u00e9", *row))
                                                    for row in zip(k, *cols, strict=True)]
    cols[2][3] = math.inf  # not a plain value: each through logged_json (which refuses it)
    try:
        logged_errors("p0", k, *cols)
    except ValueError:
        pass
    else:
        raise AssertionError("an infinite error sample was formatted")


def test_write_columns_writes_the_file_write_many_writes(tmp_path):
    rng = np.random.default_rng(5)
    chans = [(f"/c{i}", f"s{i}", {"type": "object"}) for i in range(3)]
    batches = []
    for j in range(40):
        m = int(rng.integers(1, 60))
        which = None if j % 3 == 0 else rng.integers(0, 2 if j < 20 else 3, m).tolist()
        datas = [b'{"a":"%s"}' % bytes(rng.integers(97, 122, int(rng.integers(5, 400))).astype(np.uint8))
                 for _ in range(m)]
        times = [T0 + int(x) for x in rng.integers(0, 10**9, m)]
        batches.append((which, datas, times, T0 + j))
    paths = []
    for columns in (False, True):
        path = tmp_path / f"{columns}.mcap"
        with RunLogWriter(str(path), chunk_size=20_000, metadata={"run": {"x": "1"}}) as log:
            for which, datas, times, pub in batches:
                if columns:
                    log.write_columns(chans, which, datas, times, pub)
                else:
                    per = [chans[0]] * len(datas) if which is None else [chans[w] for w in which]
                    log.write_many([(*c, d, t, pub) for c, d, t in zip(per, datas, times, strict=True)])
            count = log.message_count
        paths.append((path, count))
    assert paths[0][1] == paths[1][1]
    assert paths[0][0].read_bytes() == paths[1][0].read_bytes()
    with open(paths[1][0], "rb") as f:
        assert sum(1 for _ in make_reader(f).iter_messages()) == paths[1][1]


def test_decode_all_takes_what_decode_takes_and_nothing_else():
    good = encode(UplinkSample("p0", 1, 0.01, 0.0, 0.0, 5))
    bad = [good.replace(b',"v":1', b""), good.replace(b'"v":1', b'"v":2'), good.replace(b'"k":1', b'"k":1.5'),
           good.replace(b'"type":"uplink"', b'"type":"truth"'), good[:-1], good.replace(b'"v":1', b'"v":true')]
    assert decode_all([good, good], UplinkSample) == [decode(good, UplinkSample)] * 2
    for b in bad:
        try:
            decode(b, UplinkSample)
        except WireError:
            pass
        else:
            raise AssertionError(f"decode took {b!r}")
        assert decode_all([good, b], UplinkSample) is None
