"""fleet plant service: N ball-and-beam plants under their local controllers in one process, stepped together
(:class:`twinsync.batch.loop.FleetLoop`, numpy across the plants); per tick one :class:`~twinsync.fleet_wire.
FleetUplink` and one :class:`~twinsync.fleet_wire.FleetTruth` for the whole fleet.

As the single plant: waits for proxy, twin and evaluator, publishes the fleet's ``control/start``, runs n ticks on
the wall clock (realtime) or as fast as backpressure allows (lockstep), publishes ``control/end`` and waits for the
evaluator's ``control/done``.
"""

from __future__ import annotations

import sys
import time

from twinsync.batch.loop import FleetLoop
from twinsync.fleet_wire import FleetTruth, FleetUplink
from twinsync.nodes import Lateness
from twinsync.services.fleet_shell import FleetShell, fleet_parser
from twinsync.services.plant import START_LEAD_S
from twinsync.services.runtime import Shell, run_service
from twinsync.wire import Control


def parser():
    p = fleet_parser("python -m twinsync.services.fleet_plant", __doc__.split("\n\n")[0])
    p.add_argument("--done-timeout", type=float, default=30.0, help="s to wait for the evaluator at the end")
    return p


def body(sh: Shell) -> int:
    fs = FleetShell(sh)
    cfg = sh.cfg
    loop = FleetLoop(fs.fleet.configs())
    n, Ts = cfg.n_samples, cfg.plant.Ts
    ctl = sh.subscribe(sh.keys.control("done"))
    fs.declare("uplink", "truth")
    sh.announce("plant")
    sh.wait_for({"proxy", "evaluator"} | fs.twin_services())
    realtime = cfg.clock == "realtime"
    t0_ns = time.time_ns() + (int(START_LEAD_S * 1e9) if realtime else 0)
    sh.publish(sh.keys.control("start"), Control(sh.keys.plant, "start", fs.start_body(t0_ns)))
    print(f"plant: fleet of {fs.n} plants, {n} samples, Ts {Ts * 1000:g} ms, clock {cfg.clock}", flush=True)
    lateness = Lateness(round(Ts * 1e9)) if realtime else None
    for k in range(n):
        if realtime:
            due = t0_ns + round(k * Ts * 1e9)
            wait = due - time.time_ns()
            if wait > 0:
                time.sleep(wait / 1e9)
            lateness.record(time.time_ns() - due)
        s = loop.step()
        now = time.time_ns()
        u, y = s.u.tolist(), s.y.tolist()
        fs.publish("uplink", FleetUplink(k, s.t, now, u, y))
        fs.publish("truth", FleetTruth(k, s.t, s.r.tolist(), s.rdot.tolist(), u, y, s.setpoint.tolist(),
                                       s.off_beam.tolist()))
    off = sum(loop.beam(i)["samples_off_beam"] for i in range(fs.n))
    sh.publish(sh.keys.control("end"), Control(sh.keys.plant, "end", {"n": n, "samples_off_beam": off}))
    print(f"plant: sent {n} ticks of {fs.n} plants ({n * fs.n} samples)", flush=True)
    if lateness is not None:
        s = lateness.summary()
        print(f"plant: lateness ticks {s['ticks']} late {s['late_ticks']} median {s['median_ms']:.2f} ms "
              f"p99 {s['p99_ms']:.2f} ms max {s['max_ms']:.2f} ms", flush=True)
    return 0 if sh.wait_done(ctl, sh.args.done_timeout) else 1


def main(argv: list[str] | None = None) -> int:
    return run_service("plant", parser(), body, argv)


if __name__ == "__main__":
    sys.exit(main())
