"""proxy service: the network impairment between plant and cloud. Takes the plant's uplink, applies the link
(the paper's fixed delay + Bernoulli loss, or a netem profile: jitter, bursty loss, reordering, duplicates,
corruption, a rate, outages; seeded) and republishes what survives on the cloud key; reports every packet's
fate (loss marks and cause, delay, arrival, copies, corruption) on the link key.

The hold-and-deliver logic is :class:`twinsync.nodes.ProxyNode` on a clock: lockstep, the delay counts in
samples and one cloud frame per tick carries the packets due at that tick; realtime, each packet is held for
its delay in wall time, then published alone (tick = null).
"""

from __future__ import annotations

import sys
import time

from twinsync.experiment import uplink_link
from twinsync.nodes import LockstepClock, ProxyNode, RealtimeClock, Rejected, link_event
from twinsync.services.run_args import add_config_arguments
from twinsync.services.runtime import ServiceParser, Shell, add_common_arguments, get, run_service
from twinsync.wire import CloudFrame, Control, Delivered, UplinkSample


def parser() -> ServiceParser:
    p = ServiceParser(prog="python -m twinsync.services.proxy", description=__doc__.split("\n\n")[0])
    add_config_arguments(p)
    add_common_arguments(p)
    return p


def body(sh: Shell) -> int:
    cfg = sh.cfg
    Ts = cfg.plant.Ts
    realtime = cfg.clock == "realtime"
    clock = RealtimeClock(0, Ts) if realtime else LockstepClock(Ts)
    node = ProxyNode(uplink_link(cfg), clock, cfg.twin.window)
    uplink = sh.subscribe(sh.keys.uplink)
    ctl = sh.subscribe(sh.keys.control_all)
    sh.announce()
    sh.wait_for({"twin", "evaluator"})
    plant = sh.keys.plant
    net = cfg.network
    print(f"proxy: {net.label()}, clock {cfg.clock}", flush=True)
    started = False
    while True:
        while (c := get(ctl, 0)) is not None:  # control first: start (a faster replay scales delays) and done
            msg = sh.decode(c[0], c[1], Control)
            if msg is None:
                continue
            if msg.kind == "start" and started:
                sh.count_bad(c[0], "a second start message (ignored)")
            elif msg.kind == "start" and sh.check_start(c[0], msg.body):
                started = True
                if realtime:
                    clock.apply_start(msg.body, Ts)
            elif msg.kind == "done":
                return 0
        timeout = 0.1
        if realtime and (due := node.next_due()) is not None:
            timeout = max(0.0, min(timeout, (due - time.time_ns()) / 1e9))
        item = get(uplink, timeout)
        if item is not None and (s := sh.decode(item[0], item[1], UplinkSample)) is not None:
            sent = node.on_uplink(s, item[2] if realtime else s.k)
            if isinstance(sent, Rejected):
                sh.count_bad(item[0], sent.reason)
            else:
                now = time.time_ns()
                arrival = None if sent.held is None else sent.held.arrival_ns
                sh.publish(sh.keys.link, link_event(plant, s.k, s.t, sent, s.sent_ns, arrival))
                if not realtime:  # exactly one frame per tick, possibly empty
                    sh.publish(sh.keys.cloud, CloudFrame(plant, s.k, tuple(
                        Delivered(h.k, h.t, h.u, h.y, h.sent_ns, now, h.crc) for h in node.release(s.k))))
        if realtime:
            for h in node.release(time.time_ns()):
                sh.publish(sh.keys.cloud, CloudFrame(plant, None, (Delivered(h.k, h.t, h.u, h.y, h.sent_ns, h.due,
                                                                             h.crc),)))


def main(argv: list[str] | None = None) -> int:
    return run_service("proxy", parser(), body, argv)


if __name__ == "__main__":
    sys.exit(main())
