"""proxy service: the network impairment between plant and cloud. Takes the plant's uplink, applies the
impairment model (fixed delay + Bernoulli loss, seeded) and republishes what survives on the cloud key;
reports every packet's fate (loss marks, delay, arrival) on the link key.

lockstep: the delay counts in samples; one cloud frame per tick with the packets due at that tick.
realtime: each packet is held for its delay in wall time, then published alone (tick = null).
"""

from __future__ import annotations

import heapq
import sys
import time

from common.impairment import IMPAIRMENTS, LockstepLink, make_impairment
from common.impairment import Packet as LinkPacket
from common.plant import PlantConfig
from common.seeds import rng_for
from common.wire import CloudFrame, Control, Delivered, LinkEvent, UplinkSample
from services import cli_args as ca
from services.run_args import add_run_arguments
from services.runtime import BadInput, ServiceParser, Shell, add_common_arguments, get, run_service


def parser() -> ServiceParser:
    p = ServiceParser(prog="python -m services.proxy", description=__doc__.splitlines()[0])
    add_run_arguments(p)
    g = p.add_argument_group("impairment")
    g.add_argument("--impairment", choices=sorted(IMPAIRMENTS), default="bernoulli", help="impairment model")
    g.add_argument("--delay", type=ca.non_negative_float, default=0.040, help="one-way delay, s (default 0.040)")
    g.add_argument("--loss", type=ca.probability, default=0.025, help="loss probability (default 0.025)")
    add_common_arguments(p)
    return p


def body(sh: Shell) -> int:
    args = sh.args
    Ts = PlantConfig().Ts
    try:
        imp = make_impairment(args.impairment, rng_for(args.seed, "link"), delay_s=args.delay, loss=args.loss)
    except ValueError as exc:
        raise BadInput(str(exc)) from None
    uplink = sh.subscribe(sh.keys.uplink)
    ctl = sh.subscribe(sh.keys.control_all)
    sh.announce()
    sh.wait_for({"twin", "evaluator"})
    plant = sh.keys.plant
    realtime = args.clock == "realtime"
    link = LockstepLink(imp, Ts)
    held: list[tuple[int, int, UplinkSample]] = []  # realtime: (due ns, k, sample)
    sent_ns: dict[int, int] = {}  # lockstep: send time of packets in flight, by k
    time_scale = 1.0  # realtime: wall seconds per recorded second
    print(f"proxy: {args.impairment} delay {args.delay * 1000:g} ms, loss {args.loss:.1%}, clock {args.clock}",
          flush=True)
    while True:
        # control first: start (n) and done
        while (c := get(ctl, 0)) is not None:
            msg = sh.decode(c[0], c[1], Control)
            if msg is None:
                continue
            if msg.kind == "start":  # a faster replay scales wall-clock delays
                time_scale = float(msg.body.get("Ts", Ts)) / Ts
            elif msg.kind == "done":
                return 0
        timeout = 0.1
        if realtime and held:
            timeout = max(0.0, min(timeout, (held[0][0] - time.time_ns()) / 1e9))
        item = get(uplink, timeout)
        if item is not None:
            s = sh.decode(item[0], item[1], UplinkSample)
            if s is not None:
                if realtime:
                    fate = imp.fate(s.k)
                    arrival = None if fate.lost else item[2] + round(fate.delay_s * time_scale * 1e9)
                    sh.publish(sh.keys.link, LinkEvent(plant, s.k, s.t, fate.lost, fate.delay_s, s.sent_ns, arrival))
                    if arrival is not None:
                        heapq.heappush(held, (arrival, s.k, s))
                else:
                    fate, tick = link.send(LinkPacket(s.k, s.t, s.u, s.y))
                    now = time.time_ns()
                    arrival = None if tick is None else s.sent_ns + round((tick - s.k) * Ts * 1e9)
                    sh.publish(sh.keys.link, LinkEvent(plant, s.k, s.t, fate.lost, fate.delay_s, s.sent_ns, arrival))
                    if tick is not None:
                        sent_ns[s.k] = s.sent_ns
                    due = link.deliver(s.k)
                    sh.publish(sh.keys.cloud, CloudFrame(plant, s.k, tuple(
                        Delivered(p.k, p.t, p.u, p.y, sent_ns.pop(p.k), now) for p in due)))
        if realtime:
            now = time.time_ns()
            while held and held[0][0] <= now:
                due_ns, _, s = heapq.heappop(held)
                sh.publish(sh.keys.cloud, CloudFrame(plant, None, (Delivered(s.k, s.t, s.u, s.y, s.sent_ns, due_ns),)))


def main(argv: list[str] | None = None) -> int:
    return run_service("proxy", parser(), body, argv)


if __name__ == "__main__":
    sys.exit(main())
