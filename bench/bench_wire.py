"""The wire codec, old against new: encode and decode per message, in one run; and the message authentication's cost
(tag and check, per message and per lockstep batch).

"old" is the hand-written JSON codec over dataclasses the wire had before msgspec, kept verbatim as test data in
``tests/data/_old_wire.py``; "new" is ``twinsync.wire.messages`` (msgspec Structs). Per message type: microseconds
per call of ``encode(msg)`` and ``decode(payload, cls)`` (best of ``--repeat`` timing runs of about 0.2 s each), the
speed-up, and the payload size; the batch row (new only) is per batch and per sample. The load average is printed
before and after: the host is shared, compare figures of the same run only.

The same cases make the golden file of the wire tests (``tests/data/wire_golden.json``: the old codec's bytes for a
set of messages of every type, its JSON Schemas, and its verdicts on malformed payloads); ``--write-golden PATH``
regenerates it from the old codec.

    .venv/bin/python bench/bench_wire.py [--repeat 3] [--json]
    .venv/bin/python bench/bench_wire.py --write-golden tests/data/wire_golden.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import timeit
from pathlib import Path
from types import ModuleType
from typing import Any

import benchlib

from twinsync.wire import messages as new

TEST_DATA = Path(__file__).resolve().parent.parent / "tests" / "data"  # the old codec and the golden file
sys.path.insert(0, str(TEST_DATA))
import _old_wire as old  # noqa: E402  (from TEST_DATA)

# ------------------------------------------------------------------------------------------------- golden cases

# (id, class name, positional arguments; a CloudFrame's packets as lists of Delivered arguments)
GOLDEN_CASES: list[tuple[str, str, list[Any]]] = [
    ("uplink", "UplinkSample", ["p0", 1, 0.01, 0.5, 0.25, 123]),
    ("uplink-extremes", "UplinkSample", ["p0", 2**40, 5e-324, -0.0, 1.7976931348623157e308, 2**63 - 1]),
    ("uplink-exponents", "UplinkSample", ["p0", 12, 1e-05, 2.5e-05, 1e-07, 0]),
    ("uplink-large", "UplinkSample", ["p0", 0, 1e16, 1.2345678901234568e17, -1e22, 1]),
    ("uplink-ints-for-floats", "UplinkSample", ["p0", 3, 0, 1, -2, 9]),
    ("uplink-unicode", "UplinkSample", ["bällchen-π", 5, 0.05, -0.123456789012345, 0.30000000000000004,
                                        1715000000123456789]),
    ("truth", "TruthSample", ["p0", 1, 0.01, 0.24, -0.01, 0.5, 0.25, 0.3, False]),
    ("truth-off-beam", "TruthSample", ["p0", 4999, 49.99, 1.05, 2.2250738585072014e-308, -0.7853981633974483,
                                       1.0500000000000003, 0.0, True]),
    ("cloud", "CloudFrame", ["p0", 7, [[3, 0.03, -0.1, 0.2, 10, 20], [4, 0.04, 0.0, 0.21, 11, 21]]]),
    ("cloud-empty-realtime", "CloudFrame", ["p0", None, []]),
    ("cloud-one", "CloudFrame", ["p0", 0, [[0, 0.0, 1e-06, 0.1, 1715000000000000000, 1715000000040000000]]]),
    ("link-lost", "LinkEvent", ["p0", 4, 0.04, True, 0.02, 5, None]),
    ("link-delivered", "LinkEvent", ["p0", 4, 0.04, False, 0.0421, 5, 9]),
    ("twin-none", "TwinSample", ["p0", "kf", 5, 0.05, 0.21, None, 77]),
    ("twin", "TwinSample", ["p0", "kalman", 5, 0.05, 0.21, 4, 77]),
    ("twin-unicode-arch", "TwinSample", ["p0", "kalman+ñ \"q\"", 6, 0.06, -3.5e-05, 5, 78]),
    ("error", "ErrorSample", ["p0", 5, 0.05, 1.23e-05, -4.5e-06, 0.004]),
    ("error-zero", "ErrorSample", ["p0", 0, 0.0, 0.0, -0.0, 0.0]),
    ("control-end", "Control", ["p0", "end", {"reason": "done", "n": [1, 2.5, None]}]),
    ("control-start", "Control", ["p0", "start", {
        "t0_ns": 1715000000000000000, "n": 5000, "Ts": 0.01, "clock": "lockstep",
        "config": {"plant": {"m": 0.111, "R": 0.015, "g": -9.8, "L": 1.0}, "network": {"delay_s": 0.04, "loss": 0.0},
                   "seed": 0, "twins": ["kalman", "pid"]},
        "flags": [True, False, None], "tiny": 1e-05, "big": 1e300, "huge_int": 10**30,
        "text": "quote\" back\\ nl\n tab\t ctl\x01 é 😀 \u2028 /"}]),
    ("control-empty", "Control", ["p0", "done", {}]),
]


def build(w: ModuleType, cls_name: str, args: list[Any]) -> Any:
    """The message of a golden case, with the classes of module ``w`` (the old or the new wire)."""
    args = list(args)
    if cls_name == "CloudFrame":
        args[2] = tuple(w.Delivered(*p) for p in args[2])
    return getattr(w, cls_name)(*args)


def _payload_cases() -> list[tuple[str, str | None, bytes]]:
    """Malformed payloads and accepted odd ones: (id, expected class name or None, payload)."""
    up = json.loads(old.encode(old.UplinkSample("p0", 1, 0.01, 0.5, 0.25, 123)))
    cloud = json.loads(old.encode(old.CloudFrame("p0", 1, (old.Delivered(1, 0.0, 0.0, 0.0, 1, 2),))))
    link = json.loads(old.encode(old.LinkEvent("p0", 4, 0.04, False, 0.02, 5, 9)))
    twin = json.loads(old.encode(old.TwinSample("p0", "kf", 5, 0.05, 0.21, 4, 77)))
    truth = json.loads(old.encode(old.TruthSample("p0", 1, 0.01, 0.24, -0.01, 0.5, 0.25, 0.3, False)))
    ctl = json.loads(old.encode(old.Control("p0", "end", {"n": 1})))
    out: list[tuple[str, str | None, bytes]] = []

    def add(cid: str, obj: Any, expected: str | None = None) -> None:
        out.append((cid, expected, obj if isinstance(obj, bytes) else json.dumps(obj).encode()))

    def with_(base: dict, **kv: Any) -> dict:
        return {**base, **kv}

    def without(base: dict, key: str) -> dict:
        return {k: v for k, v in base.items() if k != key}

    for cid, raw in [("not-utf8", b"\xff\xfe{}"), ("not-utf8-in-string", b'{"type":"uplink","plant":"p\xff0"}'),
                     ("not-json", b"{not json"), ("empty", b""), ("nan-token", b"NaN"), ("truncated", b'{"type":'),
                     ("trailing", json.dumps(up).encode() + b" x"), ("array", b"[1, 2]"), ("string", b'"uplink"'),
                     ("number", b"3"), ("null", b"null"), ("no-type", b'{"v": 1}'),
                     ("unknown-type", b'{"type": "bogus", "v": 1}'), ("type-int", b'{"type": 3, "v": 1}'),
                     ("type-null", b'{"type": null, "v": 1}'), ("type-case", b'{"type": "Uplink", "v": 1}'),
                     ("y-nan-token", json.dumps(up).replace("0.25", "NaN").encode()),
                     ("y-infinity-token", json.dumps(up).replace("0.25", "-Infinity").encode()),
                     ("y-1e999", json.dumps(up).replace("0.25", "1e999").encode()),
                     ("k-1e999", json.dumps(up).replace('"k": 1', '"k": 1e999').encode()),
                     ("deep-body", b'{"type":"control","plant":"p0","kind":"end","body":{"a":' + b"[" * 5000
                      + b"]" * 5000 + b'},"v":1}')]:
        add(cid, raw)
    for v in (7, 0, "1", 1.0, True, None):
        add(f"v-{json.dumps(v)}", with_(up, v=v))
    add("v-missing", without(up, "v"))
    add("v-7-and-bad-field", with_(up, v=7, k="x"))
    for f in ("plant", "k", "t", "u", "y", "sent_ns"):
        add(f"missing-{f}", without(up, f))
    for f, vals in {"plant": [0, None, ["p0"]], "k": [True, 1.0, None, "1", 1.5], "t": ["0.1", False, None, [0.1]],
                    "y": [{}, True], "sent_ns": [1e18, -1.5, "123"]}.items():
        for val in vals:
            add(f"{f}-{json.dumps(val)}", with_(up, **{f: val}))
    add("extra", with_(up, extra=1))
    add("extras", with_(up, zz=1, aa=2))
    add("expected-other", up, "TruthSample")
    add("expected-other-v7", with_(up, v=7), "TruthSample")
    add("truth-off-beam-int", with_(truth, off_beam=0))
    add("truth-missing-rdot", without(truth, "rdot"))
    add("link-lost-int", with_(link, lost=1))
    add("link-arrival-str", with_(link, arrival_ns="9"))
    add("twin-latest-float", with_(twin, latest_k=1.5))
    add("twin-arch-null", with_(twin, arch=None))
    add("cloud-tick-float", with_(cloud, tick=1.0))
    add("cloud-tick-bool", with_(cloud, tick=True))
    add("cloud-packets-object", with_(cloud, packets={}))
    add("cloud-packets-null", with_(cloud, packets=None))
    add("cloud-packet-int", with_(cloud, packets=[1]))
    add("cloud-packet-k-str", with_(cloud, packets=[with_(cloud["packets"][0], k="1")]))
    add("cloud-packet-missing-t", with_(cloud, packets=[without(cloud["packets"][0], "t")]))
    add("cloud-packet-extra", with_(cloud, packets=[with_(cloud["packets"][0], x=1)]))
    add("cloud-packet-typed", with_(cloud, packets=[with_(cloud["packets"][0], type="delivered")]))
    add("control-body-list", with_(ctl, body=[]))
    add("control-body-null", with_(ctl, body=None))
    add("control-kind-int", with_(ctl, kind=1))
    # accepted by the old decoder in an unusual shape
    add("ok-int-for-float", with_(up, y=1, t=0))
    add("ok-type-last", {**without(up, "type"), "type": "uplink"})
    add("ok-whitespace", b" \n" + json.dumps(up, indent=2).encode() + b"\n\t ")
    add("ok-escapes", json.dumps(up).replace('"p0"', '"\\u0070\\u0030"').encode())
    add("ok-exponent-floats", json.dumps(up).replace("0.25", "2.5E-1").replace("0.5", "5e-1").encode())
    add("ok-big-int-for-float", with_(up, y=10**30))
    add("ok-negative-zero-int", json.dumps(up).replace('"y": 0.25', '"y": -0').encode())
    add("ok-duplicate-key", json.dumps(up).replace('"y": 0.25', '"y": 9.5, "y": 0.25').encode())
    add("ok-duplicate-key-bad-first", json.dumps(up).replace('"y": 0.25', '"y": "bad", "y": 0.25').encode())
    add("ok-body-nested", with_(ctl, body={"a": {"b": [1, {"c": None}]}, "v": 2, "type": "x"}))
    add("ok-body-1e999", json.dumps(ctl).replace('"n": 1', '"n": 1e999').encode())
    return out


def write_golden(path: Path) -> None:
    """tests/data/wire_golden.json from the old codec."""
    messages = []
    for cid, cls_name, args in GOLDEN_CASES:
        msg = build(old, cls_name, args)
        messages.append({"id": cid, "cls": cls_name, "args": args, "wire": old.encode(msg).decode("utf-8"),
                         "obj": old.to_obj(msg)})
    payloads = []
    for cid, expected, payload in _payload_cases():
        try:
            got = old.decode(payload, getattr(old, expected) if expected else None)
            verdict = {"accepted": old.to_obj(got)}
        except old.WireError as e:
            verdict = {"refused": str(e)}
        try:
            text = {"payload": payload.decode("utf-8")}
        except UnicodeDecodeError:
            text = {"payload_hex": payload.hex()}
        payloads.append({"id": cid, "expected": expected, **text, **verdict})
    golden = {
        "about": "the old hand-written wire codec's output (tests/data/_old_wire.py); made by "
                 "`.venv/bin/python bench/bench_wire.py --write-golden tests/data/wire_golden.json`",
        "messages": messages,
        "schemas": {c.__name__: old.json_schema(c) for c in old.MESSAGE_TYPES},
        "fields": {c.__name__: [f.name for f in old.dataclasses.fields(c)]
                   for c in (*old.MESSAGE_TYPES, old.Delivered)},
        "payloads": payloads,
    }
    path.write_text(json.dumps(golden, indent=1, ensure_ascii=False) + "\n", encoding="utf-8")
    print(f"wrote {path}: {len(messages)} messages, {len(payloads)} payloads", file=sys.stderr)


# ---------------------------------------------------------------------------------------------------- benchmark

BENCH_CASES = ["uplink", "truth", "cloud-one", "cloud", "link-delivered", "twin", "error", "control-end"]


def _start_case() -> tuple[str, str, list[Any]]:
    """A run's control/start as the plant sends it: the whole default configuration in the body."""
    from twinsync.config import RunConfig

    cfg = RunConfig()
    body = {"t0_ns": 1715000000000000000, "n": cfg.n_samples, "Ts": cfg.plant.Ts, "clock": cfg.clock,
            "seed": cfg.seed, "scenario": cfg.scenario.name, "config": cfg.to_dict()}
    return "control-start (RunConfig)", "Control", [cfg.plant_id, "start", body]


def _per_call_us(fn: Any, repeat: int) -> float:
    timer = timeit.Timer(fn)
    n, _ = timer.autorange()  # calls that take >= 0.2 s
    return min(timer.repeat(repeat=repeat, number=n)) / n * 1e6


def _as_old(payload: bytes, old_cls: type) -> bytes:
    """A new payload with only the fields the old codec's class has (the new wire added some since, with
    defaults; the old codec refuses unknown fields)."""
    known = {"type", *(f.name for f in dataclasses.fields(old_cls))}
    obj = json.loads(payload)
    return payload if set(obj) <= known else json.dumps({k: v for k, v in obj.items() if k in known}).encode()


def bench(repeat: int) -> dict[str, Any]:
    load_before = os.getloadavg()
    cases = {cid: (cls_name, args) for cid, cls_name, args in (*GOLDEN_CASES, _start_case())}
    rows = []
    for cid in (*BENCH_CASES, _start_case()[0]):
        cls_name, args = cases[cid]
        mo, mn = build(old, cls_name, args), build(new, cls_name, args)
        po, pn = old.encode(mo), new.encode(mn)
        co, cn = getattr(old, cls_name), getattr(new, cls_name)
        assert json.loads(po) == json.loads(_as_old(pn, co))
        assert new.decode(po, cn) == mn and old.decode(_as_old(pn, co), co) == mo
        rows.append({"case": cid, "bytes": len(pn),
                     "encode_old_us": _per_call_us(lambda mo=mo: old.encode(mo), repeat),
                     "encode_new_us": _per_call_us(lambda mn=mn: new.encode(mn), repeat),
                     "decode_old_us": _per_call_us(lambda po=po, co=co: old.decode(po, co), repeat),
                     "decode_new_us": _per_call_us(lambda pn=pn, cn=cn: new.decode(pn, cn), repeat),
                     "decode_any_new_us": _per_call_us(lambda pn=pn: new.decode(pn), repeat)})
    n = 100
    batch = new.UplinkBatch.of(new.UplinkSample(f"p{i}", 1000, 10.0, 0.001 * i, 0.25 + 1e-3 * i, 1715 * 10**15 + i)
                               for i in range(n))
    pb = new.encode(batch)
    batch_row = {"case": f"uplink_batch x{n}", "bytes": len(pb), "samples": n,
                 "encode_new_us": _per_call_us(lambda: new.encode(batch), repeat),
                 "decode_new_us": _per_call_us(lambda: new.decode(pb, new.UplinkBatch), repeat)}
    return {"host": benchlib.host(), "msgspec": new.msgspec.__version__, "loadavg_before": load_before,
            "loadavg_after": os.getloadavg(), "rows": rows, "batch": batch_row, "auth": auth_bench(repeat)}


def auth_bench(repeat: int) -> list[dict[str, Any]]:
    """The message authentication's cost (twinsync.wire.auth): us per call to tag a payload (the publisher's
    prepared key) and to check it (the subscriber's), beside the strict decode of it, for one uplink message and one
    lockstep batch of B uplink samples (one MAC a batch: per sample, the batch's cost / B)."""
    from twinsync.config import RunConfig
    from twinsync.wire.auth import RunAuth, new_secret

    auth = RunAuth(new_secret())
    B = RunConfig().lockstep.batch
    ups = [new.UplinkSample("p0", 1000 + i, (1000 + i) * 0.01, 0.001 * i, 0.25 + 1e-3 * i, 1715 * 10**15 + i)
           for i in range(B)]
    out = []
    for case, key, payload, samples, dec in [
            ("uplink", "twinsync/p0/uplink", new.encode(ups[0]), 1, lambda p: new.decode(p, new.UplinkSample)),
            (f"uplink batch x{B}", "twinsync/p0/batch/uplink", new.encode_messages_batch("p0", "uplink", ups), B,
             new.decode_batch)]:
        sign, tag = auth.signer(key), auth.tag(key, payload)
        assert auth.check(key, payload, tag) is None
        out.append({"case": case, "bytes": len(payload), "samples": samples,
                    "tag_us": _per_call_us(lambda sign=sign, payload=payload: sign(payload), repeat),
                    "check_us": _per_call_us(lambda k=key, p=payload, t=tag: auth.check(k, p, t), repeat),
                    "decode_us": _per_call_us(lambda dec=dec, p=payload: dec(p), repeat)})
    return out


def _print(res: dict[str, Any]) -> None:
    h = res["host"]
    print(f"wire codec, old (hand-written, tests/data/_old_wire.py) vs new (msgspec {res['msgspec']}), "
          f"python {h['python']}, {h['cpus']} cpus; us per call, best of timing runs")
    print("load average before: " + " ".join(f"{x:.2f}" for x in res["loadavg_before"]))
    rows = [("message", "bytes", "enc old", "enc new", "x", "dec old", "dec new", "x", "dec new (any type)")]
    for r in res["rows"]:
        rows.append((r["case"], str(r["bytes"]), f"{r['encode_old_us']:.2f}", f"{r['encode_new_us']:.2f}",
                     f"{r['encode_old_us'] / r['encode_new_us']:.1f}", f"{r['decode_old_us']:.2f}",
                     f"{r['decode_new_us']:.2f}", f"{r['decode_old_us'] / r['decode_new_us']:.1f}",
                     f"{r['decode_any_new_us']:.2f}"))
    b = res["batch"]
    rows.append((b["case"], str(b["bytes"]), "-", f"{b['encode_new_us']:.2f}", "-", "-", f"{b['decode_new_us']:.2f}",
                 "-", ""))
    rows.append(("  per sample", "", "-", f"{b['encode_new_us'] / b['samples']:.3f}", "-", "-",
                 f"{b['decode_new_us'] / b['samples']:.3f}", "-", ""))
    print(benchlib.table(rows))
    print("message authentication (keyed BLAKE2b-128 in the Zenoh attachment, twinsync.wire.auth): us per call")
    rows = [("payload", "bytes", "tag", "check", "decode (strict)", "tag+check per sample")]
    for r in res["auth"]:
        rows.append((r["case"], str(r["bytes"]), f"{r['tag_us']:.2f}", f"{r['check_us']:.2f}",
                     f"{r['decode_us']:.2f}", f"{(r['tag_us'] + r['check_us']) / r['samples']:.3f}"))
    print(benchlib.table(rows))
    print("load average after:  " + " ".join(f"{x:.2f}" for x in res["loadavg_after"]))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--repeat", type=int, default=3, help="timing runs per figure, the best is shown (default 3)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--write-golden", type=Path, metavar="PATH", help="write the wire tests' golden file and exit")
    args = p.parse_args(argv)
    if args.write_golden:
        write_golden(args.write_golden)
        return 0
    res = bench(args.repeat)
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        _print(res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
