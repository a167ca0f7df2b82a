"""Speed of one 50 s paper run in process (all three architectures), identification excluded.

Identifies once (``identify()``, timed for information), then times ``run_experiment(RunConfig(seed=0),
model)`` -- one plant simulation plus the controller-copy, kalman and pid-tracking twins and their scoring --
``--repeat`` times, and the parts separately: the plant simulation (``simulate``), each twin (``run_twin``)
on the same trace and the scoring. Prints min/median, the 2 s budget and budget/median.
A script, not a test: no assertions.

    .venv/bin/python bench/bench_experiment.py [--repeat 5] [--json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections.abc import Callable

from benchlib import host, progress_for, table

from twinsync.config import RunConfig
from twinsync.plant.loop import LocalLoop, simulate
from twinsync.scoring.metrics import score
from twinsync.studies.experiment import run_experiment, run_twin
from twinsync.studies.identification import identify
from twinsync.twins import PAPER_ARCHS, resolve

BUDGET_S = 2.0


progress = progress_for("bench_experiment")


def interleaved(fns: dict[str, Callable[[], object]], repeat: int) -> dict[str, list[float]]:
    """Wall times (s, perf_counter) of ``repeat`` rounds, each calling every function once in turn, so that
    slow phases of a noisy host hit all measurements alike."""
    out: dict[str, list[float]] = {name: [] for name in fns}
    for i in range(repeat):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            out[name].append(time.perf_counter() - t0)
        progress(f"round {i + 1}/{repeat}: run_experiment {out[next(iter(fns))][-1] * 1000:.0f} ms")
    return out


def stats(xs: list[float]) -> dict:
    return {"min_s": min(xs), "median_s": statistics.median(xs), "max_s": max(xs), "n": len(xs)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeat", type=int, default=5, help="timed repetitions of each measurement (default 5)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    args = p.parse_args(argv)
    if args.repeat < 1:
        p.error("--repeat must be >= 1")

    progress("identifying the model (seed 0, 300 s closed-loop experiment) ...")
    t0 = time.perf_counter()
    model, _ = identify()
    identify_s = time.perf_counter() - t0
    progress(f"identification took {identify_s:.2f} s")

    cfg = RunConfig(seed=0)
    run_experiment(cfg, model)  # warm-up (imports, first-call caches); not counted
    trace = simulate(LocalLoop.of_run(cfg), cfg.n_samples)
    y_twins = [run_twin(cfg, model, trace, a).y_twin for a in PAPER_ARCHS]
    fns: dict[str, Callable[[], object]] = {
        "run_experiment": lambda: run_experiment(cfg, model),
        "plant simulation": lambda: simulate(LocalLoop.of_run(cfg), cfg.n_samples),
    }
    for arch in PAPER_ARCHS:
        fns[f"twin {resolve(arch)}"] = lambda a=arch: run_twin(cfg, model, trace, a)
    fns["scoring (all twins)"] = lambda: [score(trace.t, trace.r, trace.y, y) for y in y_twins]
    times = interleaved(fns, args.repeat)
    total = times.pop("run_experiment")
    parts = times

    tot = stats(total)
    part_stats = {k: stats(v) for k, v in parts.items()}
    parts_median = sum(s["median_s"] for s in part_stats.values())
    result = {
        "benchmark": "experiment_in_process",
        "samples": cfg.n_samples,
        "duration_s": cfg.n_samples * cfg.plant.Ts,
        "architectures": [resolve(a) for a in PAPER_ARCHS],
        "repeat": args.repeat,
        "run_experiment": tot,
        "parts": part_stats,
        "parts_median_sum_s": parts_median,
        "unaccounted_s": tot["median_s"] - parts_median,
        "budget_s": BUDGET_S,
        "budget_over_median": BUDGET_S / tot["median_s"],
        "identification_s": identify_s,
        "host": host(),
    }
    if args.json:
        print(json.dumps(result, indent=2))
        return 0

    med = tot["median_s"]
    print(f"in-process paper run: {cfg.n_samples} samples ({result['duration_s']:g} s), "
          f"{len(PAPER_ARCHS)} architectures, {args.repeat} repetitions, identification excluded")
    rows = [("part", "min ms", "median ms", "share", "samples/s")]
    rows.append(("run_experiment (all)", f"{tot['min_s'] * 1e3:.1f}", f"{med * 1e3:.1f}", "100%",
                 f"{cfg.n_samples / med:,.0f}"))
    for name, s in part_stats.items():
        rows.append((f"  {name}", f"{s['min_s'] * 1e3:.1f}", f"{s['median_s'] * 1e3:.1f}",
                     f"{s['median_s'] / med:.0%}",
                     "" if name.startswith("scoring") else f"{cfg.n_samples / s['median_s']:,.0f}"))
    rows.append(("  unaccounted (total - parts; noise)", "", f"{result['unaccounted_s'] * 1e3:.1f}",
                 f"{result['unaccounted_s'] / med:.0%}", ""))
    print(table(rows))
    print(f"budget {BUDGET_S:g} s -> budget/median = {result['budget_over_median']:.1f}x")
    print(f"identification (for information, not in the run): {identify_s:.2f} s")
    h = result["host"]
    print(f"host: {h['cpus']} CPUs, load {h['loadavg_1m']:.2f}, Python {h['python']} (shared host: figures are noisy)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
