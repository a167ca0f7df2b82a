"""fleet plant service: N ball-and-beam plants under their local controllers in one process, stepped together
(:class:`twinsync.plant.batch_loop.FleetLoop`, numpy across the plants); per tick one :class:`~twinsync.wire.fleet.
FleetUplink` and one :class:`~twinsync.wire.fleet.FleetTruth` for the whole fleet.

As the single plant: waits for proxy, twin and evaluator, publishes the fleet's ``control/start``, runs n ticks on
the wall clock (realtime) or as fast as backpressure allows (lockstep), publishes ``control/end`` and waits for the
evaluator's ``control/done``.
"""

from __future__ import annotations

import os
import sys
import time

from twinsync.nodes import Lateness
from twinsync.plant.batch_loop import FleetLoop
from twinsync.services.fleet.shell import FleetShell, fleet_parser
from twinsync.services.runtime.shell import Shell, run_service
from twinsync.services.single.plant import START_LEAD_S
from twinsync.wire.fleet import FleetTruth, FleetUplink
from twinsync.wire.messages import Control

PUT_TRACE_ENV = "TWINSYNC_PUT_TRACE"  # set (any value): print the ticks whose puts took over 2 ms (diagnosis)


def _runqueue_wait_ns() -> int:
    """ns this thread has waited on a run queue (runnable, not running) so far (``/proc/thread-self/schedstat``)."""
    with open("/proc/thread-self/schedstat") as f:
        return int(f.read().split()[1])


def parser():
    p = fleet_parser("python -m twinsync.services.fleet.plant", __doc__.split("\n\n")[0])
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
    sh.realtime_settled()
    realtime = cfg.clock == "realtime"
    t0_ns = time.time_ns() + (int(START_LEAD_S * 1e9) if realtime else 0)
    sh.publish(sh.keys.control("start"), Control(sh.keys.plant, "start", fs.start_body(t0_ns)))
    print(f"plant: fleet of {fs.n} plants, {n} samples, Ts {Ts * 1000:g} ms, clock {cfg.clock}", flush=True)
    lateness = Lateness(round(Ts * 1e9)) if realtime else None
    put_trace: list[tuple[int, int, int, int, int]] | None = [] if os.environ.get(PUT_TRACE_ENV) else None
    for k in range(n):
        if realtime:
            due = t0_ns + round(k * Ts * 1e9)
            wait = due - time.time_ns()
            if wait > 0:
                time.sleep(wait / 1e9)
            late_ns = time.time_ns() - due
            lateness.record(late_ns)
            if put_trace is not None and late_ns > lateness.tolerance_ns:
                print(f"plant: late tick {k} at {(due - t0_ns) / 1e6:.0f} ms by {late_ns / 1e6:.2f} ms", flush=True)
        s = loop.step()
        now = time.time_ns()
        rq0 = _runqueue_wait_ns() if put_trace is not None else 0
        u, y = s.u.tolist(), s.y.tolist()
        fs.publish("uplink", FleetUplink(k, s.t, now, u, y))
        t1 = time.time_ns()
        fs.publish("truth", FleetTruth(k, s.t, s.r.tolist(), s.rdot.tolist(), u, y, s.setpoint.tolist(),
                                       s.off_beam.tolist()))
        if put_trace is not None:
            t2 = time.time_ns()
            if t2 - now > 2_000_000:
                put_trace.append((k, (now - t0_ns) // 1000, (t1 - now) // 1000, (t2 - t1) // 1000,
                                  (_runqueue_wait_ns() - rq0) // 1000))
    off = sum(loop.beam(i)["samples_off_beam"] for i in range(fs.n))
    sh.report_final()  # before the end: the evaluator's summary holds the exact counts
    sh.publish(sh.keys.control("end"), Control(sh.keys.plant, "end", {"n": n, "samples_off_beam": off}))
    print(f"plant: sent {n} ticks of {fs.n} plants ({n * fs.n} samples)", flush=True)
    if lateness is not None:
        s = lateness.summary()
        print(f"plant: lateness ticks {s['ticks']} late {s['late_ticks']} median {s['median_ms']:.2f} ms "
              f"p99 {s['p99_ms']:.2f} ms max {s['max_ms']:.2f} ms", flush=True)
    for k, at_us, up_us, tr_us, rq_us in put_trace or ():
        print(f"plant: put trace tick {k} at {at_us / 1000:.1f} ms uplink {up_us / 1000:.2f} ms "
              f"truth {tr_us / 1000:.2f} ms (of which waiting for a CPU {rq_us / 1000:.2f} ms)", flush=True)
    return 0 if sh.wait_done(ctl, sh.args.done_timeout) else 1


def main(argv: list[str] | None = None) -> int:
    return run_service("plant", parser(), body, argv)


if __name__ == "__main__":
    sys.exit(main())
