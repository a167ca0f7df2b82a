"""fleet proxy service: the network impairment of every plant of a fleet in one process: one
:class:`twinsync.nodes.ProxyNode` per plant, on that plant's own seeded link (its configuration's network), as the
single proxy. Per uplink tick it publishes one :class:`~twinsync.fleet_wire.FleetLink` (every plant's fate) and, in
lockstep, one :class:`~twinsync.fleet_wire.FleetCloud` frame (the packets due at that tick, possibly none); in real
time a frame of whatever is due whenever something is (``tick`` null).
"""

from __future__ import annotations

import sys
import time
from typing import NamedTuple

from twinsync.experiment import uplink_link
from twinsync.fleet_wire import FleetCloud, FleetLink, FleetUplink
from twinsync.nodes import LockstepClock, ProxyNode, RealtimeClock, Rejected
from twinsync.services.fleet_shell import FleetShell, fleet_parser
from twinsync.services.runtime import PEER_GRACE_S, Shell, get, peer_gone, run_service
from twinsync.wire import Control, Delivered


class Packet(NamedTuple):
    """One plant's uplink sample as the proxy core takes it."""

    k: int
    t: float
    u: float
    y: float
    sent_ns: int


def parser():
    return fleet_parser("python -m twinsync.services.fleet_proxy", __doc__.split("\n\n")[0])


def body(sh: Shell) -> int:
    fs = FleetShell(sh)
    cfg = sh.cfg
    Ts, N = cfg.plant.Ts, fs.n
    realtime = cfg.clock == "realtime"
    clock = RealtimeClock(0, Ts) if realtime else LockstepClock(Ts)
    nodes = [ProxyNode(uplink_link(c), clock, c.twin.window) for c in fs.fleet.configs()]
    uplink = fs.subscribe("uplink")
    ctl = sh.subscribe(sh.keys.control_all)
    evaluator = sh.watch("evaluator")
    sh.announce("proxy")
    sh.wait_for({"twin", "evaluator"})
    print(f"proxy: fleet of {N} links, {cfg.network.label()} (each plant its own seed), clock {cfg.clock}", flush=True)
    started = False
    next_due: int | None = None
    while True:
        if (gone := evaluator.gone_for()) is not None and gone > PEER_GRACE_S:
            return peer_gone("proxy", "evaluator", gone)
        while (c := get(ctl, 0)) is not None:
            msg = sh.decode(c[0], c[1], Control)
            if msg is None:
                continue
            if msg.kind == "start" and not started and fs.check_start(c[0], msg.body):
                started = True
                if realtime:
                    clock.apply_start(msg.body, Ts)
            elif msg.kind == "done":
                return 0
        timeout = 0.1
        if realtime and next_due is not None:
            timeout = max(0.0, min(timeout, (next_due - time.time_ns()) / 1e9))
        item = get(uplink, timeout)
        if item is not None and (s := fs.decode(item, FleetUplink)) is not None:
            now = item[2] if realtime else s.k
            lost, delay, arrival, cause, copies, corrupted = [], [], [], [], [], []
            bad = None
            for i, node in enumerate(nodes):
                sent = node.on_uplink(Packet(s.k, s.t, s.u[i], s.y[i], s.sent_ns), now)
                if isinstance(sent, Rejected):  # a duplicate or out-of-window tick: the same for every plant
                    bad = sent.reason
                    break
                lost.append(sent.fate.lost)
                delay.append(sent.fate.delay_s)
                arrival.append(None if sent.held is None else sent.held.arrival_ns)
                cause.append(sent.cause)
                copies.append(len(sent.copies))
                corrupted.append(sent.corrupted)
            if bad is not None:
                sh.count_bad(item[0], bad)
            else:
                fs.publish("link", FleetLink(s.k, s.t, s.sent_ns, lost, delay, arrival, cause, copies, corrupted))
                if not realtime:  # exactly one frame per tick, possibly empty
                    stamp = time.time_ns()
                    plant, packets = [], []
                    for i, node in enumerate(nodes):
                        for h in node.release(s.k):
                            plant.append(i)
                            packets.append(Delivered(h.k, h.t, h.u, h.y, h.sent_ns, stamp, h.crc))
                    fs.publish("cloud", FleetCloud(s.k, tuple(plant), tuple(packets)))
                else:
                    next_due = _min_due(nodes)
        if realtime and next_due is not None and next_due <= time.time_ns():
            now = time.time_ns()
            plant, packets = [], []
            for i, node in enumerate(nodes):
                for h in node.release(now):
                    plant.append(i)
                    packets.append(Delivered(h.k, h.t, h.u, h.y, h.sent_ns, h.due, h.crc))
            if packets:
                fs.publish("cloud", FleetCloud(None, tuple(plant), tuple(packets)))
            next_due = _min_due(nodes)


def _min_due(nodes: list[ProxyNode]) -> int | None:
    dues = [d for node in nodes if (d := node.next_due()) is not None]
    return min(dues) if dues else None


def main(argv: list[str] | None = None) -> int:
    return run_service("proxy", parser(), body, argv)


if __name__ == "__main__":
    sys.exit(main())
