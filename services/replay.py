"""replay service: republishes a recorded run in place of the plant, so the twin and evaluator run against
it unchanged.

--stream uplink (default): the recorded plant uplink and ground truth; a proxy impairs it afresh (any
  impairment and seed). Announces itself as "plant".
--stream cloud: the recorded proxied stream (cloud frames and link events), the uplink (for the new log
  only) and the ground truth, so the impairment is identical; no proxy runs. Announces itself as "plant"
  and "proxy".
Pace: lockstep (as fast as backpressure allows) or realtime at the recorded pace times --speed.
The payloads are republished as logged (each checked by the wire's strict decoder first), not re-encoded.
"""

from __future__ import annotations

import itertools
import sys
import time

import zenoh

from twinsync.mcap_log import LogError, LogScan
from twinsync.run_log import REPLAY_STREAMS, TOPICS
from twinsync.services.plant import START_LEAD_S, start_body
from twinsync.services.run_args import add_config_arguments
from twinsync.services.runtime import BadInput, ServiceParser, Shell, add_common_arguments, run_service
from twinsync.wire import CloudFrame, Control, LinkEvent, TruthSample, UplinkSample, WireError, decode


def parser() -> ServiceParser:
    p = ServiceParser(prog="python -m twinsync.services.replay", description=__doc__.split("\n\n")[0])
    p.add_argument("file", help="recorded run log (MCAP)")
    p.add_argument("--stream", choices=REPLAY_STREAMS, default="uplink", help="what to republish (default uplink)")
    p.add_argument("--speed", type=float, default=1.0, help="realtime: replay this many times faster (default 1)")
    add_config_arguments(p)
    p.add_argument("--done-timeout", type=float, default=30.0, help="s to wait for the evaluator at the end")
    add_common_arguments(p)
    return p


def _tick(msg) -> int | None:
    return msg.tick if type(msg) is CloudFrame else msg.k


def recorded(path: str, stream: str) -> tuple[list[list[tuple[type, bytes]]], dict]:
    """The recorded messages to replay, per sample index in sample order, as (message class, payload bytes as
    logged); and the run metadata. The log is streamed chunk by chunk; every payload is checked by the wire's strict
    decoder of its topic's type (what is republished is what a subscriber accepts), then republished as it is."""
    plant_cls = (UplinkSample,) if stream == "uplink" else (UplinkSample, CloudFrame, LinkEvent)
    classes = (TruthSample, *plant_cls)  # the order of one sample's messages
    try:
        scan = LogScan(path, required_topics=[TOPICS[TruthSample], TOPICS[UplinkSample]])
        for cls in classes:
            if TOPICS[cls] not in scan.schemas:
                raise BadInput(f"{path} has no {TOPICS[cls]} channel to replay")
        cls_of = {TOPICS[cls]: cls for cls in classes}
        per_topic: dict[type, tuple[list[int], list[bytes]]] = {cls: ([], []) for cls in classes}
        for chunk in scan.chunks(cls_of):
            for topic, payloads in chunk.items():
                cls = cls_of[topic]
                ks, data = per_topic[cls]
                try:
                    ks.extend([_tick(decode(p, cls)) for p in payloads])
                except WireError as exc:
                    raise BadInput(f"{path}: a {topic} message is not valid ({exc})") from None
                data.extend(payloads)
    except LogError as exc:
        raise BadInput(str(exc)) from None
    per_k: dict[int, list[tuple[type, bytes]]] = {}
    for cls in classes:  # per sample: its truth, uplink (, cloud frame, link events), each in file order
        for k, payload in zip(*per_topic[cls], strict=True):
            if k is None:
                raise BadInput(f"{path} holds a real-time cloud stream; replay --stream uplink instead")
            per_k.setdefault(k, []).append((cls, payload))
    ks = sorted(per_k)
    if not ks or ks != list(range(ks[0], ks[0] + len(ks))):
        raise BadInput(f"{path} has gaps in its sample sequence; run `twinsync recover` or replay uplink")
    return [per_k[k] for k in ks], scan.metadata.get("run", {})


def body(sh: Shell) -> int:
    args = sh.args
    if not args.speed > 0:
        raise BadInput("--speed must be > 0")
    samples, _ = recorded(args.file, args.stream)
    Ts = sh.cfg.plant.Ts
    plant = sh.keys.plant
    # one publisher per key, the payloads as Zenoh bytes ahead of time: the loop below only puts
    key_of = {UplinkSample: sh.keys.uplink, TruthSample: sh.keys.truth, CloudFrame: sh.keys.cloud,
              LinkEvent: sh.keys.link}
    put_of = {cls: sh.publisher(key).put for cls, key in key_of.items()}
    frames = [[(put_of[cls], zenoh.ZBytes(payload)) for cls, payload in msgs] for msgs in samples]
    del samples
    ctl = sh.subscribe(sh.keys.control("done"))
    sh.announce()  # as "plant"
    if args.stream == "cloud":
        sh.announce("proxy")  # it replaces the proxy too
    sh.wait_for({"twin", "evaluator"} | ({"proxy"} if args.stream == "uplink" else set()))
    realtime = sh.cfg.clock == "realtime"
    t0_ns = time.time_ns() + (int(START_LEAD_S * 1e9) if realtime else 0)
    n = len(frames)
    sh.publish(sh.keys.control("start"), Control(plant, "start", start_body(
        sh, t0_ns, n, Ts=Ts / args.speed if realtime else Ts, replay_of=args.file, stream=args.stream,
        speed=args.speed)))
    print(f"replay: {n} samples of {args.file} ({args.stream} stream), clock {sh.cfg.clock}"
          + (f", speed x{args.speed:g}" if realtime else ""), flush=True)
    published = sum(map(len, frames))
    t0 = time.perf_counter()
    if realtime:
        for i, msgs in enumerate(frames):
            wait = t0_ns + round(i * Ts / args.speed * 1e9) - time.time_ns()
            if wait > 0:
                time.sleep(wait / 1e9)
            for put, payload in msgs:
                put(payload)
    else:  # as fast as the subscribers take them (reliable, blocking publishers: backpressure)
        for put, payload in itertools.chain.from_iterable(frames):
            put(payload)
    took = time.perf_counter() - t0
    sh.publish(sh.keys.control("end"), Control(plant, "end", {"n": n}))
    print(f"replay: republished {published} messages in {took:.3f} s ({published / max(took, 1e-9):,.0f} msg/s)",
          flush=True)
    return 0 if sh.wait_done(ctl, args.done_timeout) else 1


def main(argv: list[str] | None = None) -> int:
    return run_service("plant", parser(), body, argv)


if __name__ == "__main__":
    sys.exit(main())
