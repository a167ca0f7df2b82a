"""Per-sample cost of every registered twin: receive + step, over one 50 s paper run (5000 samples); and of the
health test (twinsync.monitor.health) that the twin node runs beside each of them.

The plant trace is simulated once (seed 0, the paper's scenario and link: 40 ms delay, 2.5 % loss); each twin
(``twinsync.twins.ARCHITECTURES``) is fed the same delivered packets tick by tick, exactly as the in-process
experiment does (the link's fates from a fresh seeded link), and the time of one tick -- the ``receive`` of
every packet delivered at it plus ``step(k)`` -- is measured with ``time.perf_counter_ns``. Prints the median,
p99 and max per tick in microseconds and whether the twin keeps up at 1 kHz (p99 < 1000 us), beside the load
average (timings on a loaded host are pessimistic). A script, not a test: no assertions.

    .venv/bin/python bench/bench_twins.py [--repeat 3] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np
from benchlib import host, progress_for, table

from twinsync.config import RunConfig
from twinsync.link.impairment import Packet
from twinsync.link.netem import uplink_link
from twinsync.monitor.health import SyncMonitor
from twinsync.nodes import LockstepClock, ProxyNode
from twinsync.plant.loop import LocalLoop, simulate
from twinsync.studies.model_cache import cached_model
from twinsync.twins import ARCHITECTURES, TwinContext, make_twin

BUDGET_US = 1000.0  # 1 kHz


def delivered(cfg: RunConfig, trace) -> list[list[Packet]]:
    """The packets the paper's link delivers at each tick (the in-process experiment's order)."""
    proxy = ProxyNode(uplink_link(cfg), LockstepClock(cfg.plant.Ts), cfg.twin.window)
    out = []
    for k in range(len(trace.t)):
        proxy.on_uplink(Packet(k, float(trace.t[k]), float(trace.u[k]), float(trace.y[k])), k)
        out.append([Packet(p.k, p.t, p.u, p.y) for p in proxy.release(k)])
    return out


def time_twin(arch: str, ctx: TwinContext, ticks: list[list[Packet]]) -> np.ndarray:
    """Nanoseconds per tick (receive of the tick's packets + step) for a fresh twin."""
    twin = make_twin(arch, ctx)
    ns = np.empty(len(ticks), dtype=np.int64)
    clock = time.perf_counter_ns
    for k, pkts in enumerate(ticks):
        t0 = clock()
        for p in pkts:
            twin.receive(p)
        twin.step(k)
        ns[k] = clock() - t0
    return ns


def time_monitor(ctx: TwinContext, ticks: list[list[Packet]]) -> np.ndarray:
    """Nanoseconds per tick of the health test every twin node runs beside its twin (observe + output)."""
    mon = SyncMonitor.of_context(ctx)
    ns = np.empty(len(ticks), dtype=np.int64)
    clock = time.perf_counter_ns
    for k, pkts in enumerate(ticks):
        t0 = clock()
        for p in pkts:
            mon.observe(p.k, p.y)
        mon.output(k, 0.5)
        ns[k] = clock() - t0
    return ns


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3, help="runs per twin; the run with the lowest median is kept")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    progress = progress_for("bench_twins")
    cfg = RunConfig()
    model = cached_model(cfg)[0]
    trace = simulate(LocalLoop.of_run(cfg), cfg.n_samples)
    ticks = delivered(cfg, trace)
    ctx = TwinContext.of_run(cfg, model)
    results = {}
    for arch in (*ARCHITECTURES, "health test"):
        progress(f"{arch} x {args.repeat}")
        runs = [(time_monitor(ctx, ticks) if arch == "health test" else time_twin(arch, ctx, ticks)) / 1000.0
                for _ in range(max(args.repeat, 1))]
        us = min(runs, key=lambda r: float(np.median(r)))
        results[arch] = {"median_us": float(np.median(us)), "p99_us": float(np.percentile(us, 99)),
                         "max_us": float(us.max()), "keeps_up_1khz": bool(np.percentile(us, 99) < BUDGET_US)}
    h = host()
    if args.json:
        print(json.dumps({"host": h, "samples": len(ticks), "twins": results}, indent=2))
        return 0
    rows = [("twin", "median us", "p99 us", "max us", "1 kHz (p99 < 1000 us)")]
    for arch, r in results.items():
        rows.append((arch, f"{r['median_us']:.1f}", f"{r['p99_us']:.1f}", f"{r['max_us']:.0f}",
                     "yes" if r["keeps_up_1khz"] else "NO"))
    print(f"per tick (receive + step), {len(ticks)} samples of the paper's run, best of {args.repeat}; "
          f"python {h['python']}, {h['cpus']} cpus, load average {h['loadavg_1m']:.2f}")
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
