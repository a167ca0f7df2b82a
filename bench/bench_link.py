"""CPU per sample of the link and the twins in process: ``run_twin`` (impairment + proxy node + twin node + the
twin, as the lockstep services run them) per architecture on the 50 s paper scenario, and its parts (the link's
``send``, the proxy node, the twin node with its monitor, the honest twins' noise fit). CPU seconds of this
process (``time.process_time``: steadier than wall time on a shared host), the minimum of ``--repeat`` rounds.
With ``--base DIR`` the same measurement also runs on another checkout's code (its ``.venv``), interleaved
round by round, so the two are side by side under the same load. A script, not a test: no assertions.

    .venv/bin/python bench/bench_link.py [--repeat 5] [--base /work/main] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

from benchlib import host, table

ARCHS = ("kalman", "kalman-nowcast", "controller-copy", "pid-tracking", "pid-feedforward", "ukf")


def measure(repeat: int) -> dict:
    """µs of CPU per sample of each part and each architecture's run_twin (min over ``repeat`` rounds)."""
    from twinsync.config import RunConfig
    from twinsync.limits import Limits
    from twinsync.link.impairment import Packet
    from twinsync.link.netem import uplink_link
    from twinsync.monitor.health import SyncMonitor
    from twinsync.nodes import LockstepClock, ProxyNode, TwinNode
    from twinsync.plant.loop import LocalLoop, simulate
    from twinsync.studies.experiment import run_twin
    from twinsync.studies.model_cache import cached_model
    from twinsync.twins import TwinContext, make_twin
    from twinsync.twins.noise_model import noise_from_model

    cfg = RunConfig(seed=0)
    model, _, _ = cached_model(cfg)
    trace = simulate(LocalLoop.of_run(cfg), cfg.n_samples)
    n, Ts = cfg.n_samples, cfg.plant.Ts
    packets = [Packet(k, t, u, y) for k, t, u, y in zip(range(n), trace.t.tolist(), trace.u.tolist(),
                                                          trace.y.tolist(), strict=True)]
    fit = noise_from_model(model)
    ctx = replace(TwinContext.of_run(cfg, model), noise_fits=lambda m: fit)
    frames: list = []

    def link() -> None:
        lk = uplink_link(cfg)
        for k in range(n):
            lk.send(k, k * Ts)

    def proxy() -> None:
        node = ProxyNode(uplink_link(cfg), LockstepClock(Ts), cfg.twin.window, Limits.of(cfg))
        frames.clear()
        for k in range(n):
            node.on_uplink(packets[k], k)
            frames.append(node.release(k))

    def twin_node() -> None:
        node = TwinNode(make_twin("kalman", ctx), LockstepClock(Ts), cfg.twin.window, SyncMonitor.of_context(ctx),
                        limits=Limits.of(cfg))
        node.start(n)
        for k in range(n):
            node.on_frame(k, frames[k])

    fns = {"link send": link, "proxy node (with the link)": proxy, "twin node + monitor (kalman)": twin_node,
           "noise fit (once a run)": lambda: noise_from_model(model)}
    fns |= {f"run_twin {a}": (lambda a=a: run_twin(cfg, model, trace, a)) for a in ARCHS}
    proxy()  # frames for the twin node; and a warm-up of everything
    for fn in fns.values():
        fn()
    best = dict.fromkeys(fns, float("inf"))
    for _ in range(repeat):
        for name, fn in fns.items():
            t0 = time.process_time()
            fn()
            best[name] = min(best[name], time.process_time() - t0)
    return {name: s / n * 1e6 for name, s in best.items()}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeat", type=int, default=5, help="rounds, the minimum is kept (default 5)")
    p.add_argument("--base", type=Path, help="another checkout (with a .venv) measured side by side")
    p.add_argument("--rounds", type=int, default=2, help="with --base: alternations of the two (default 2)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    p.add_argument("--_one", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.repeat < 1 or args.rounds < 1:
        p.error("--repeat and --rounds must be >= 1")
    if args._one:
        print(json.dumps(measure(args.repeat)))
        return 0
    if args.base is not None and not (args.base / ".venv" / "bin" / "python").is_file():
        p.error(f"--base {args.base}: no .venv/bin/python there")
    here = Path(__file__).resolve()
    trees = {"this": (Path(sys.executable), here.parent.parent)}
    if args.base is not None:
        trees = {"base": (args.base / ".venv" / "bin" / "python", args.base)} | trees
    results: dict[str, dict[str, float]] = {}
    loads = []
    for _ in range(args.rounds if args.base is not None else 1):
        for name, (python, cwd) in trees.items():
            loads.append(os.getloadavg()[0])
            r = subprocess.run([str(python), str(here), "--_one", "--repeat", str(args.repeat)], cwd=cwd,
                               capture_output=True, text=True, check=True)
            got = json.loads(r.stdout)
            results[name] = {k: min(v, results.get(name, {}).get(k, float("inf"))) for k, v in got.items()}
    out = {"benchmark": "link_twin_cpu_us_per_sample", "samples": 5000, "repeat": args.repeat,
           "us_per_sample": results, "load_avg_during": loads, "host": host()}
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    names = list(next(iter(results.values())))
    head = ("CPU us per sample", *results)
    rows = [head] + [(n, *(f"{results[t][n]:.1f}" for t in results)) for n in names]
    if "base" in results:
        rows = [(*head, "base / this")] + [(*r, f"{results['base'][r[0]] / results['this'][r[0]]:.2f}x")
                                           for r in rows[1:]]
    print(table(rows))
    print(f"load average during the runs: {', '.join(f'{x:.2f}' for x in loads)} (2 cores shared: figures are noisy)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
