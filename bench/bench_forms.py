"""Each fast form of a concept against its scalar form on the same input, side by side in one run: what justifies
keeping the fast form (twinsync.plant.forms, link.forms, twins.forms, monitor.forms, scoring.forms list them; the
equality of their numbers is tests/test_forms.py's).

Rows, CPU time of this process (``time.process_time``), the best of ``--repeat``:

* Monte Carlo parts, per run of ``--duration`` s (B = ``--runs`` seeds of the paper scenario; the scalar form on a
  stride of ``--scalar-runs`` of them): the plant (``simulate_batch`` against ``simulate`` per run), the link's
  schedule (the uniforms drawn at once against a NetemLink packet by packet), the sync monitor (``monitor_batch``
  against a ``SyncMonitor`` per run fed as a twin node feeds it) and each batch architecture's twin with its monitor
  (``montecarlo._run_group`` on the schedules against ``run_twin``: link, proxy node, twin node, twin, monitor; the
  model's noise fit, once per model in both, not timed).
* Fleet parts, per tick of N = ``--fleet`` plants: the plant (``FleetLoop`` against a ``LocalLoop`` per plant), the
  link (``FleetLinkNode`` against a ``ProxyNode`` per plant) and the Kalman twin with its monitor
  (``OnlineKalmanFleet`` taking each frame at once against a ``TwinNode`` per plant).
* Scoring, per sample of one run: ``RunScore.add_many`` in lockstep batches of 256 against ``add`` one by one.

    .venv/bin/python bench/bench_forms.py [--runs 64] [--scalar-runs 8] [--duration 10] [--fleet 200]
                                          [--ticks 300] [--repeat 3] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np
from benchlib import host, progress_for, table

from twinsync.config import RunConfig
from twinsync.fleet.spec import fleet_of_size
from twinsync.limits import Limits
from twinsync.link.netem import uplink_link
from twinsync.link.schedule import schedule
from twinsync.monitor.batch import monitor_batch
from twinsync.monitor.health import SyncMonitor
from twinsync.nodes import LockstepClock, ProxyNode, TwinNode
from twinsync.nodes.fleet_proxy_node import FleetLinkNode
from twinsync.plant.batch import simulate_batch
from twinsync.plant.batch_loop import FleetLoop
from twinsync.plant.loop import LocalLoop, simulate
from twinsync.scoring.streaming import RunScore
from twinsync.studies import experiment, montecarlo
from twinsync.studies.experiment import run_twin
from twinsync.studies.model_cache import cached_model
from twinsync.twins import TwinContext, make_twin
from twinsync.twins.batch import batch_outputs
from twinsync.twins.names import ARCHITECTURES
from twinsync.twins.noise_model import noise_from_model
from twinsync.twins.online import OnlineKalmanFleet
from twinsync.wire.messages import Delivered

progress = progress_for("bench_forms")
BATCH = 256  # samples per lockstep batch (lockstep.batch's default)


def best(f: Callable[..., object], repeat: int, setup: Callable[[], tuple] = tuple) -> float:
    """The least CPU seconds of ``repeat`` calls of ``f(*setup())`` (the setup, e.g. building the cores, untimed)."""
    out = []
    for _ in range(repeat):
        args = setup()
        t0 = time.process_time()
        f(*args)
        out.append(time.process_time() - t0)
    return min(out)


def montecarlo_rows(runs: int, scalar_runs: int, duration: float, repeat: int) -> dict:
    """ms per run of each Monte Carlo part, fast and scalar."""
    base = RunConfig().with_overrides({"scenario.duration_s": duration})
    cfgs = [RunConfig(seed=s, scenario=base.scenario) for s in range(runs)]
    stride = list(range(0, runs, max(1, runs // scalar_runs)))[:scalar_runs]
    model = cached_model(RunConfig(seed=0))[0]
    models = [model] * runs
    traces = simulate_batch(cfgs)
    scheds = [schedule(c, tr.t) for c, tr in zip(cfgs, traces, strict=True)]
    fits = montecarlo._fits(models)
    out = {"plant": (best(lambda: simulate_batch(cfgs), repeat) / runs,
                     best(lambda: [simulate(LocalLoop.of_run(cfgs[i]), cfgs[i].n_samples) for i in stride],
                                         repeat) / len(stride)),
           "link schedule": (best(lambda: [schedule(c, tr.t) for c, tr in zip(cfgs, traces, strict=True)], repeat)
                             / runs, best(lambda: [schedule(cfgs[i], traces[i].t, fast=False) for i in stride], repeat)
                             / len(stride))}
    fit = fits[id(model)]
    ctxs = [montecarlo._context(c, model, fit) for c in cfgs]
    y, n = np.stack([tr.y for tr in traces]), len(traces[0].t)
    arrival = np.stack([sch.arrival(n) for sch in scheds])
    y_twin = batch_outputs([make_twin("kalman", c) for c in ctxs], y, np.stack([tr.u for tr in traces]),
                                      arrival)
    due = [[[] for _ in range(n)] for _ in stride]  # per scalar run and tick: the samples released then, in order
    for j, i in enumerate(stride):
        for k, d in zip(scheds[i].k.tolist(), scheds[i].due.tolist(), strict=True):
            due[j][d].append(k)

    def monitors(mons) -> None:
        for j, i in enumerate(stride):
            mon, yi, yt = mons[j], y[i].tolist(), y_twin[i].tolist()
            for k in range(n):
                for s in due[j][k]:
                    mon.observe(s, yi[s])
                mon.output(k, yt[k])

    out["monitor"] = (best(lambda mons: monitor_batch(mons, y, y_twin, arrival), repeat,
                           lambda: ([SyncMonitor.of_context(c) for c in ctxs],)) / runs,
                      best(monitors, repeat, lambda: ([SyncMonitor.of_context(ctxs[i]) for i in stride],))
                      / len(stride))
    scalar_fit, experiment.noise_from_model = experiment.noise_from_model, lambda m: fit  # (fitted once, as above)
    try:
        for arch in (a.name for a in ARCHITECTURES.values() if a.batch):
            progress(f"monte carlo: {arch} ...")
            every = list(range(runs))  # (a fresh fault store each time: the twin's group computes its flags)
            fast = best(lambda a=arch, every=every: montecarlo._run_group(a, every, cfgs, models, traces, scheds,
                                                                          fits, {}), repeat) / runs
            slow = best(lambda a=arch: [run_twin(cfgs[i], model, traces[i], a) for i in stride], repeat) / len(stride)
            out[f"twin + monitor: {arch}"] = (fast, slow)
    finally:
        experiment.noise_from_model = scalar_fit
    return {name: {"fast_ms": f * 1e3, "scalar_ms": s * 1e3, "ratio": s / f} for name, (f, s) in out.items()}


def fleet_rows(n: int, ticks: int, repeat: int) -> dict:
    """ms per tick of each fleet part, vectorised and one scalar core per plant."""
    base = RunConfig(seed=0).with_overrides({"scenario.duration_s": ticks * 0.01, "network.loss": 0.05})
    cfgs = fleet_of_size(base, n).configs()
    Ts = base.plant.Ts
    model = cached_model(RunConfig(seed=0))[0]
    steps = []
    loop = FleetLoop(cfgs)
    for _ in range(ticks):
        steps.append(loop.step())

    def plant_loop(loop) -> None:
        for _ in range(ticks):
            loop.step()

    def plant_loops(loops) -> None:
        for _ in range(ticks):
            for lp in loops:
                lp.step()

    def link_fleet(node) -> list:
        held = []
        for s in steps:
            node.on_uplink(s.k, s.t, s.u, s.y, 0, s.k)
            held.append(node.release(s.k))
        return held

    def link_nodes(nodes) -> None:
        from twinsync.services.fleet.proxy import Packet

        for s in steps:
            t, u, y = s.t, s.u.tolist(), s.y.tolist()
            for i, node in enumerate(nodes):
                node.on_uplink(Packet(s.k, t, u[i], y[i], 0), s.k)
                node.release(s.k)

    frames = [[(h.plants, np.full(len(h.plants), h.k), h.u, h.y) for h in tick]
              for tick in link_fleet(FleetLinkNode(cfgs, LockstepClock(Ts)))]
    per_plant: list[list[list]] = [[[] for _ in range(n)] for _ in frames]  # tick -> plant -> its packets
    for j, tick in enumerate(frames):
        for pl, kk, u, y in tick:
            for i, k, a, b in zip(pl.tolist(), kk.tolist(), u.tolist(), y.tolist(), strict=True):
                per_plant[j][i].append(Delivered(k, k * Ts, a, b, 0, 0))
    fit = noise_from_model(model)
    ctxs = [replace(TwinContext.of_run(c, model), noise_fits=lambda m: fit) for c in cfgs]

    def twin_fleet(core) -> None:
        for k, tick in enumerate(frames):
            if tick:
                core.receive_frame(*(np.concatenate(col) for col in zip(*tick, strict=True)))
            core.tick(k)

    def twin_nodes(nodes) -> None:
        for k, per in enumerate(per_plant):
            for i, node in enumerate(nodes):
                node.on_frame(k, per[i])

    parts = {
        "plant": (plant_loop, lambda: (FleetLoop(cfgs),), plant_loops,
                  lambda: ([LocalLoop.of_run(c) for c in cfgs],)),
        "link": (link_fleet, lambda: (FleetLinkNode(cfgs, LockstepClock(Ts)),), link_nodes,
                 lambda: ([ProxyNode(uplink_link(c), LockstepClock(Ts), c.twin.window, Limits.of(c)) for c in cfgs],)),
        "kalman twin + monitor": (
            twin_fleet, lambda: (OnlineKalmanFleet([make_twin("kalman", c) for c in ctxs],
                                                   [SyncMonitor.of_context(c) for c in ctxs]),),
            twin_nodes, lambda: ([TwinNode(make_twin("kalman", c), LockstepClock(Ts), c.settings.window,
                                           SyncMonitor.of_context(c)) for c in ctxs],))}
    out = {}
    for name, (fast, fast_setup, slow, slow_setup) in parts.items():
        progress(f"fleet of {n}: {name} ...")
        f, s = best(fast, repeat, fast_setup) / ticks, best(slow, repeat, slow_setup) / ticks
        out[name] = {"fast_ms": f * 1e3, "scalar_ms": s * 1e3, "ratio": s / f}
    return out


def scoring_rows(duration: float, repeat: int) -> dict:
    """µs per sample of the streaming scorer: lockstep batches (add_many) against one sample at a time."""
    cfg = RunConfig(seed=0).with_overrides({"scenario.duration_s": duration})
    tr = simulate(LocalLoop.of_run(cfg), cfg.n_samples)
    rng = np.random.default_rng(0)
    cols = [c.tolist() for c in (tr.t, tr.r, tr.y, tr.u)] + [tr.off_beam.tolist(),
                                                              (tr.r + 0.003 * rng.standard_normal(len(tr.t))).tolist(),
                                                              (rng.random(len(tr.t)) < 0.01).tolist()]
    n = len(tr.t)

    def one() -> None:
        s = RunScore(cfg.plant.Ts, cfg.plant.theta_max)
        for row in zip(*cols, strict=True):
            s.add(*row)
        s.scored()

    def many() -> None:
        s = RunScore(cfg.plant.Ts, cfg.plant.theta_max)
        for a in range(0, n, BATCH):
            s.add_many(*(c[a: a + BATCH] for c in cols))
        s.scored()

    f, s = best(many, repeat) / n, best(one, repeat) / n
    return {"RunScore": {"fast_us": f * 1e6, "scalar_us": s * 1e6, "ratio": s / f}}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=64, help="Monte Carlo runs (seeds) of the fast forms (default 64)")
    p.add_argument("--scalar-runs", type=int, default=8, help="runs of the scalar forms, a stride (default 8)")
    p.add_argument("--duration", type=float, default=10.0, help="s per Monte Carlo run and scored run (default 10)")
    p.add_argument("--fleet", type=int, default=200, help="plants of the fleet rows (default 200)")
    p.add_argument("--ticks", type=int, default=300, help="ticks of the fleet rows (default 300)")
    p.add_argument("--repeat", type=int, default=3, help="repeats, the best kept (default 3)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    args = p.parse_args(argv)
    if min(args.runs, args.scalar_runs, args.fleet, args.ticks, args.repeat) < 1 or args.duration <= 0:
        p.error("every count must be >= 1 and --duration > 0")
    result = {"benchmark": "forms", "montecarlo": montecarlo_rows(args.runs, args.scalar_runs, args.duration,
                                                                   args.repeat),
              "fleet": fleet_rows(args.fleet, args.ticks, args.repeat),
              "scoring": scoring_rows(args.duration, args.repeat),
              "sizes": {"runs": args.runs, "scalar_runs": args.scalar_runs, "duration_s": args.duration,
                        "fleet": args.fleet, "ticks": args.ticks}, "host": host()}
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    rows = [("form", "fast", "scalar", "ratio")]
    for name, r in result["montecarlo"].items():
        rows.append((f"monte carlo, per run: {name}", f"{r['fast_ms']:.2f} ms", f"{r['scalar_ms']:.2f} ms",
                     f"{r['ratio']:.1f}x"))
    for name, r in result["fleet"].items():
        rows.append((f"fleet of {args.fleet}, per tick: {name}", f"{r['fast_ms']:.3f} ms", f"{r['scalar_ms']:.3f} ms",
                     f"{r['ratio']:.1f}x"))
    for name, r in result["scoring"].items():
        rows.append((f"scoring, per sample: {name} add_many / add", f"{r['fast_us']:.2f} us",
                     f"{r['scalar_us']:.2f} us", f"{r['ratio']:.1f}x"))
    print(f"fast forms against their scalar forms ({args.runs} runs of {args.duration:g} s, a fleet of {args.fleet})")
    print(table(rows))
    h = result["host"]
    print(f"host: {h['cpus']} CPUs, load {h['loadavg_1m']:.2f}, Python {h['python']} (shared host: figures are noisy)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
