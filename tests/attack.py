"""An attacker without the run secret, as its own process (its puts may block under backpressure): it follows the
run on the mesh and forges well-formed messages (each checked by the wire's strict decoder, every packet with a
valid CRC) that would change the run if they were taken, sent without the run's MAC -- no attachment, the run's own
run id (read off a genuine message) with a random tag, or a cut attachment, in turn:

* front-running: on each genuine uplink sample (or batch) newest k, uplink, truth and twin samples k+1..k+AHEAD not
  yet forged (single messages; in lockstep also as batches), before the genuine ones;
* filled-in losses: for each lost packet (a genuine link event with lost=true), a cloud frame delivering it;
* spoofed control: a start with the run's configuration, an end with n = 10000 and a done, and (lockstep) a credit
  far ahead, once the run has started, then every 50 ms;
* cross-run replay: the (key, payload, attachment) messages of a file, captured from an earlier run of the same
  namespace and plant, put again (their genuine MACs are the other run's) every 50 ms.

It counts what it sent per kind and per key and prints, at SIGTERM (it stops putting after ``stop_after`` puts), one
JSON line. Usage:
``python -m tests.attack SPEC.json`` (the spec: :func:`main`).
"""

from __future__ import annotations

import base64
import json
import os
import signal
import sys
import threading
import time
from collections import Counter


def main(argv: list[str]) -> int:
    """SPEC: {"listen", "connect": [...], "namespace", "plant", "arch", "n", "Ts", "clock", "ahead": 60,
    "kinds": ["front", "fill", "control", "credit", "replay"], "replay_file": path | null, "config": {...},
    "stop_after": int | null}."""
    import zenoh

    from twinsync.link.netem import sample_crc
    from twinsync.transport.zenoh_session import SessionSettings, open_session
    from twinsync.wire.messages import (
        CloudFrame,
        Control,
        Delivered,
        Keys,
        LinkEvent,
        TruthSample,
        TwinSample,
        UplinkSample,
        decode,
        decode_batch,
        encode,
        encode_batch,
        encode_credit,
    )

    spec = json.loads(open(argv[0]).read())
    keys = Keys(spec["namespace"], spec["plant"])
    plant, arch, n, Ts, ahead = spec["plant"], spec["arch"], spec["n"], spec["Ts"], spec.get("ahead", 60)
    kinds = set(spec.get("kinds", ["front", "fill", "control", "credit", "replay"]))
    lockstep = spec.get("clock", "lockstep") == "lockstep"
    replayed = [(k, base64.b64decode(p), None if a is None else base64.b64decode(a))
                for k, p, a in json.loads(open(spec["replay_file"]).read())] if spec.get("replay_file") else []
    stop_after = spec.get("stop_after")
    lock = threading.Lock()
    sent: Counter = Counter()  # puts per kind
    by_key: Counter = Counter()  # ... per key
    stop = threading.Event()
    run_id: list[bytes] = []  # the run's id, read off a genuine message's attachment
    forged_up_to = [-1]
    started = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    s = open_session(SessionSettings(listen=[spec["listen"]], connect=list(spec["connect"])))
    turn = [0]

    def put(kind: str, key: str, payload: bytes, attachment: bytes | None = None, genuine_mac: bool = False) -> None:
        decode(payload) if not key.startswith((keys.prefix + "/batch/", keys.credit)) else None  # well-formed
        if not genuine_mac:  # without the run's MAC: none, a random tag with the run's id, a cut one
            turn[0] += 1
            variant = turn[0] % 3
            attachment = (None if variant == 0 else
                          (run_id[0] if run_id else os.urandom(8)) + os.urandom(16) if variant == 1 else os.urandom(7))
        with lock:
            if stop.is_set() or (stop_after is not None and sum(sent.values()) >= stop_after):
                stop.set()
                return
            sent[kind] += 1
            by_key[key] += 1
        s.put(key, payload, attachment=attachment, congestion_control=zenoh.CongestionControl.BLOCK)

    def front_run(newest: int) -> None:
        """Forge k+1..k+ahead of what is not forged yet."""
        if "front" not in kinds:
            return
        lo, hi = max(forged_up_to[0], newest) + 1, min(newest + ahead, n - 1)
        if lo > hi:
            return
        forged_up_to[0] = hi
        ups, truths, twins = [], [], []
        for k in range(lo, hi + 1):
            t = k * Ts
            ups.append(encode(UplinkSample(plant, k, t, 0.01, 0.3, time.time_ns())))
            truths.append(encode(TruthSample(plant, k, t, 0.3, 0.0, 0.01, 0.3, 0.3, False)))
            twins.append(encode(TwinSample(plant, arch, k, t, 0.0, k, time.time_ns())))
        for key, items in ((keys.uplink, ups), (keys.truth, truths), (keys.twin, twins)):
            stream = key.rsplit("/", 1)[1]
            if lockstep:
                put("front", keys.batch(stream), encode_batch(plant, stream, items))
            for p in items:
                put("front", key, p)

    def fill(events) -> None:
        """A forged cloud frame for each lost packet among ``events``."""
        if "fill" not in kinds:
            return
        for e in events:
            if e.lost:
                t, u, y = e.t, 0.01, 0.31
                pkt = Delivered(e.k, t, u, y, e.sent_ns, time.time_ns(), sample_crc(e.k, t, u, y))
                frame = encode(CloudFrame(plant, e.k if lockstep else None, (pkt,)))
                put("fill", keys.cloud, frame)
                if lockstep:
                    put("fill", keys.batch("cloud"), encode_batch(plant, "cloud", [frame]))

    def on_sample(sample: zenoh.Sample) -> None:
        if stop.is_set():
            return
        key, payload = str(sample.key_expr), sample.payload.to_bytes()
        att = sample.attachment
        if att is not None and not run_id and len(att.to_bytes()) == 24:
            run_id.append(att.to_bytes()[:8])
        try:
            if key in (keys.uplink, keys.batch("uplink")):
                items = ([decode(payload, UplinkSample)] if key == keys.uplink else
                         [decode(bytes(i), UplinkSample) for i in decode_batch(payload).items])
                started.set()
                front_run(max(m.k for m in items))
            elif key in (keys.link, keys.batch("link")):
                fill([decode(payload, LinkEvent)] if key == keys.link else
                     [decode(bytes(i), LinkEvent) for i in decode_batch(payload).items])
            elif key == keys.control("start"):
                started.set()
                front_run(-1)  # the first samples, before any genuine one
        except Exception as exc:  # noqa: BLE001 - an attacker never stops for one message
            print(f"attack: {exc}", file=sys.stderr, flush=True)

    subs = [s.declare_subscriber(k, on_sample, allowed_origin=zenoh.Locality.REMOTE)  # (not its own forgeries)
            for k in (keys.uplink, keys.batch("uplink"), keys.link, keys.batch("link"), keys.control("start"))]
    print("attack: ready", flush=True)
    try:
        while not stop.is_set():
            if started.is_set() or "replay" in kinds:
                if "control" in kinds and started.is_set():
                    body = {"t0_ns": time.time_ns(), "n": n, "Ts": Ts, "clock": spec.get("clock", "lockstep"),
                            "config": spec.get("config", {})}
                    put("control", keys.control("start"), encode(Control(plant, "start", body)))
                    put("control", keys.control("end"), encode(Control(plant, "end", {"n": 10000})))
                    put("control", keys.control("done"), encode(Control(plant, "done", {"log": "forged"})))
                if "credit" in kinds and lockstep and started.is_set():
                    put("credit", keys.credit, encode_credit(plant, 10**6))
                for key, payload, att in replayed:
                    put("replay", key, payload, att, genuine_mac=True)
            stop.wait(0.05)
    finally:
        for sub in subs:
            sub.undeclare()
        s.close()
        with lock:
            print(json.dumps({"sent": dict(sent), "by_key": dict(by_key)}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
