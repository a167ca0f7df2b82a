"""replay service: republishes a recorded run in place of the plant, so the twin and evaluator run against
it unchanged.

--stream uplink (default): the recorded plant uplink and ground truth; a proxy impairs it afresh (any
  impairment and seed). Announces itself as "plant".
--stream cloud: the recorded proxied stream (cloud frames and link events), the uplink (for the new log
  only) and the ground truth, so the impairment is identical; no proxy runs. Announces itself as "plant"
  and "proxy".
Pace: lockstep (as fast as backpressure allows) or realtime at the recorded pace times --speed.
"""

from __future__ import annotations

import sys
import time

from twinsync.mcap_log import LogError, read_log
from twinsync.run_log import REPLAY_STREAMS, TOPICS
from twinsync.services.plant import START_LEAD_S, start_body
from twinsync.services.run_args import add_config_arguments
from twinsync.services.runtime import BadInput, ServiceParser, Shell, add_common_arguments, run_service
from twinsync.wire import CloudFrame, Control, LinkEvent, TruthSample, UplinkSample, from_obj


def parser() -> ServiceParser:
    p = ServiceParser(prog="python -m twinsync.services.replay", description=__doc__.split("\n\n")[0])
    p.add_argument("file", help="recorded run log (MCAP)")
    p.add_argument("--stream", choices=REPLAY_STREAMS, default="uplink", help="what to republish (default uplink)")
    p.add_argument("--speed", type=float, default=1.0, help="realtime: replay this many times faster (default 1)")
    add_config_arguments(p)
    p.add_argument("--done-timeout", type=float, default=30.0, help="s to wait for the evaluator at the end")
    add_common_arguments(p)
    return p


def recorded(path: str, stream: str) -> tuple[list, dict]:
    """The recorded messages to replay, in sample order, per sample index; and the run metadata."""
    try:
        log = read_log(path, required_topics=[TOPICS[TruthSample], TOPICS[UplinkSample]])
    except LogError as exc:
        raise BadInput(str(exc)) from None
    plant_cls = (UplinkSample,) if stream == "uplink" else (UplinkSample, CloudFrame, LinkEvent)
    per_k: dict[int, list] = {}
    for cls in (TruthSample, *plant_cls):
        if TOPICS[cls] not in log.topics:
            raise BadInput(f"{path} has no {TOPICS[cls]} channel to replay")
        for _, _, obj in log.messages(TOPICS[cls]):
            msg = from_obj(obj, cls)
            k = msg.tick if isinstance(msg, CloudFrame) else msg.k
            if k is None:
                raise BadInput(f"{path} holds a real-time cloud stream; replay --stream uplink instead")
            per_k.setdefault(k, []).append(msg)
    ks = sorted(per_k)
    if not ks or ks != list(range(ks[0], ks[0] + len(ks))):
        raise BadInput(f"{path} has gaps in its sample sequence; run `twinsync recover` or replay uplink")
    return [per_k[k] for k in ks], log.metadata.get("run", {})


def body(sh: Shell) -> int:
    args = sh.args
    if not args.speed > 0:
        raise BadInput("--speed must be > 0")
    samples, _ = recorded(args.file, args.stream)
    Ts = sh.cfg.plant.Ts
    plant = sh.keys.plant
    ctl = sh.subscribe(sh.keys.control("done"))
    sh.announce()  # as "plant"
    if args.stream == "cloud":
        sh.announce("proxy")  # it replaces the proxy too
    sh.wait_for({"twin", "evaluator"} | ({"proxy"} if args.stream == "uplink" else set()))
    realtime = sh.cfg.clock == "realtime"
    t0_ns = time.time_ns() + (int(START_LEAD_S * 1e9) if realtime else 0)
    n = len(samples)
    sh.publish(sh.keys.control("start"), Control(plant, "start", start_body(
        sh, t0_ns, n, Ts=Ts / args.speed if realtime else Ts, replay_of=args.file, stream=args.stream,
        speed=args.speed)))
    print(f"replay: {n} samples of {args.file} ({args.stream} stream), clock {sh.cfg.clock}"
          + (f", speed x{args.speed:g}" if realtime else ""), flush=True)
    key_of = {UplinkSample: sh.keys.uplink, TruthSample: sh.keys.truth, CloudFrame: sh.keys.cloud,
              LinkEvent: sh.keys.link}
    for i, msgs in enumerate(samples):
        if realtime:
            wait = t0_ns + round(i * Ts / args.speed * 1e9) - time.time_ns()
            if wait > 0:
                time.sleep(wait / 1e9)
        for msg in msgs:
            sh.publish(key_of[type(msg)], msg)
    sh.publish(sh.keys.control("end"), Control(plant, "end", {"n": n}))
    return 0 if sh.wait_done(ctl, args.done_timeout) else 1


def main(argv: list[str] | None = None) -> int:
    return run_service("plant", parser(), body, argv)


if __name__ == "__main__":
    sys.exit(main())
