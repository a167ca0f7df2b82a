"""Speed of a Monte Carlo of in-process runs: the same runs serially (the scalar core, one ``run_experiment`` per
point, as ``twinsync sweep`` ran a point) and vectorised (``twinsync.batch.run_experiments``, all at once), in
one process, side by side: runs/s each and the ratio.

A run is one (seed, grid point, architecture) of the 50 s paper scenario: the paper architectures (I, II, III)
at grid points of the paper link (delay 0..150 ms x loss 0..20 %) over ``--seeds`` seeds, ``--runs`` runs in all.
Identification is not included: the model of each seed comes from the model cache (as in the sweep); one
identification is timed separately for information. The serial loop runs a stride of ``--serial-runs`` of the
same runs (its runs/s is per run, the loop does not speed up with more) and its results are checked equal (==)
to the vectorised ones. A script, not a test: the equality is asserted in tests/test_batch.py.

    .venv/bin/python bench/bench_montecarlo.py [--runs 1000] [--serial-runs 60] [--seeds 10] [--json]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from itertools import product

from benchlib import host, progress_for, table

from twinsync.config import RunConfig
from twinsync.studies.experiment import run_experiment
from twinsync.studies.identification import identify
from twinsync.studies.model_cache import cached_model
from twinsync.studies.montecarlo import BatchStats, run_experiments
from twinsync.twins import PAPER_ARCHS, resolve

progress = progress_for("bench_montecarlo")
DELAYS = tuple(round(0.01 * i, 3) for i in range(16))  # s
LOSSES = (0.0, 0.025, 0.05, 0.1, 0.2)
TARGET_S = 30.0  # issue 10: 1,000 runs in < 30 s
TARGET_RATIO = 13.0


def points(n_points: int, seeds: list[int]) -> list[RunConfig]:
    """``n_points`` configurations: seeds cycling fastest, then the grid's (delay, loss) combinations."""
    combos = list(product(DELAYS, LOSSES))
    out = []
    for i in range(n_points):
        d, loss = combos[(i // len(seeds)) % len(combos)]
        out.append(RunConfig(seed=seeds[i % len(seeds)]).with_overrides({"network.delay_s": d, "network.loss": loss}))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=1000, help="runs (points x architectures; default 1000)")
    p.add_argument("--serial-runs", type=int, default=60, help="runs of the serial loop (a stride; default 60)")
    p.add_argument("--seeds", type=int, default=10, help="seeds (models from the model cache; default 10)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    args = p.parse_args(argv)
    if args.runs < 1 or args.seeds < 1 or args.serial_runs < 1:
        p.error("--runs, --seeds and --serial-runs must be >= 1")
    archs = PAPER_ARCHS
    n_points = math.ceil(args.runs / len(archs))
    seeds = list(range(args.seeds))
    cfgs = points(n_points, seeds)
    progress(f"models of {len(seeds)} seeds from the model cache (identifying any that is missing) ...")
    models_by_seed = {s: cached_model(RunConfig(seed=s))[0] for s in seeds}
    models = [models_by_seed[c.seed] for c in cfgs]
    t0 = time.perf_counter()
    identify(RunConfig(seed=0))
    identify_s = time.perf_counter() - t0
    progress(f"one identification: {identify_s:.2f} s (not in the runs)")

    n_serial_points = max(1, min(n_points, math.ceil(args.serial_runs / len(archs))))
    stride = max(1, n_points // n_serial_points)
    serial_idx = list(range(0, n_points, stride))[:n_serial_points]
    run_experiment(cfgs[0], models[0], archs)  # warm-up (imports, first-call caches); not counted
    progress(f"serial: {len(serial_idx) * len(archs)} runs ...")
    t0 = time.perf_counter()
    serial = [run_experiment(cfgs[i], models[i], archs) for i in serial_idx]
    serial_s = time.perf_counter() - t0
    serial_runs = len(serial_idx) * len(archs)
    progress(f"serial: {serial_s:.1f} s; vectorised: {n_points * len(archs)} runs ...")
    stats = BatchStats()
    t0 = time.perf_counter()
    batch = run_experiments(cfgs, models, archs, stats)
    vector_s = time.perf_counter() - t0
    runs = n_points * len(archs)
    identical = all(batch[i].metrics == s.metrics for i, s in zip(serial_idx, serial, strict=True))
    serial_rate, vector_rate = serial_runs / serial_s, runs / vector_s
    result = {
        "benchmark": "monte_carlo",
        "scenario": "paper",
        "samples": cfgs[0].n_samples,
        "architectures": [resolve(a) for a in archs],
        "seeds": len(seeds),
        "grid": {"delay_s": list(DELAYS), "loss": list(LOSSES)},
        "runs": runs,
        "serial": {"runs": serial_runs, "seconds": serial_s, "runs_per_s": serial_rate},
        "vectorised": {"runs": runs, "seconds": vector_s, "runs_per_s": vector_rate,
                       "batched_runs": stats.vectorised, "scalar_runs": stats.scalar},
        "ratio": vector_rate / serial_rate,
        "serial_equals_vectorised": identical,
        "seconds_per_1000_runs_vectorised": 1000 / vector_rate,
        "target": {"seconds_per_1000": TARGET_S, "ratio": TARGET_RATIO},
        "identification_s": identify_s,
        "identification_included": False,
        "host": host(),
    }
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"Monte Carlo of the 50 s paper scenario: {runs} runs ({len(seeds)} seeds x {n_points // len(seeds)}+ "
          f"grid points x {len(archs)} architectures), identification excluded")
    rows = [("core", "runs", "seconds", "runs/s", "s per 1000 runs")]
    rows.append(("serial (run_experiment per point)", str(serial_runs), f"{serial_s:.1f}", f"{serial_rate:.2f}",
                 f"{1000 / serial_rate:.0f}"))
    rows.append(("vectorised (batch.run_experiments)", str(runs), f"{vector_s:.1f}", f"{vector_rate:.1f}",
                 f"{1000 / vector_rate:.1f}"))
    print(table(rows))
    print(f"ratio {result['ratio']:.1f}x (target >= {TARGET_RATIO:g}x); 1000 runs in "
          f"{1000 / vector_rate:.1f} s (target < {TARGET_S:g} s); serial results == vectorised: {identical}")
    print(f"batched {stats.vectorised} runs, scalar {stats.scalar}; one identification {identify_s:.2f} s "
          "(per seed, once: the sweep takes it from the model cache)")
    h = result["host"]
    print(f"host: {h['cpus']} CPUs, load {h['loadavg_1m']:.2f}, Python {h['python']} (shared host: figures are noisy)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
