"""Speed of a Monte Carlo of in-process runs: the same runs serially (the scalar core, one ``run_experiment`` per
point, as ``twinsync sweep`` ran a point) and vectorised (``twinsync.batch.run_experiments``, all at once), in
one process, side by side: runs/s each and the ratio.

A run is one (seed, grid point, architecture) of the 50 s paper scenario: the paper architectures (I, II, III)
at grid points of the paper link (delay 0..150 ms x loss 0..20 %) over ``--seeds`` seeds, ``--runs`` runs in all.
Identification is not included: the model of each seed comes from the model cache (as in the sweep); one
identification is timed separately for information. The serial loop runs a stride of ``--serial-runs`` of the
same runs (its runs/s is per run, the loop does not speed up with more) and its results are checked equal (==)
to the vectorised ones. A script, not a test: the equality is asserted in tests/test_batch.py.

On all cores: ``--pool-runs`` runs (a prefix of the same sequence of runs) as the sweep's rows through
:func:`twinsync.studies.sweep.run_points_pool` (``--workers`` processes, default every CPU; the time includes the
configurations' TOML and the pool's start; the metrics, as the vectorised path: the bound is left out, it costs more
than a run), the rows of the runs the vectorised path also ran checked ``==``; and
``--dask-runs`` runs on a Dask LocalCluster of 1, 2, 4 worker processes (``--dask-workers``; one thread each, tasks
of :func:`~twinsync.studies.sweep.task_size` points, the workers' imports done before the clock starts): runs/s
against workers.

    .venv/bin/python bench/bench_montecarlo.py [--runs 1000] [--serial-runs 60] [--seeds 10] [--pool-runs 10000]
        [--workers N] [--dask-runs 3000] [--dask-workers 1,2,4] [--json]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from itertools import product

from benchlib import host, progress_for, table

from twinsync.config import RunConfig
from twinsync.studies.experiment import run_experiment
from twinsync.studies.identification import identify
from twinsync.studies.model_cache import cached_model
from twinsync.studies.montecarlo import BatchStats, run_experiments
from twinsync.studies.sweep import _rows, run_points, run_points_pool, task_size
from twinsync.twins import PAPER_ARCHS, resolve

progress = progress_for("bench_montecarlo")
DELAYS = tuple(round(0.01 * i, 3) for i in range(16))  # s
LOSSES = (0.0, 0.025, 0.05, 0.1, 0.2)
TARGET_S = 30.0  # issue 10: 1,000 runs in < 30 s
TARGET_RATIO = 13.0
TARGET_POOL_S = 30.0  # issue 23: 10,000 runs in < 30 s on all cores


def tasks_of(cfgs: list[RunConfig]) -> list[tuple[str, tuple]]:
    """The sweep's task input per point: the configuration as TOML and its axes' values."""
    return [(c.to_toml(), (("delay", c.network.delay_s), ("loss", c.network.loss))) for c in cfgs]


def _warm() -> None:
    import twinsync.studies.montecarlo  # noqa: F401  (a worker's imports, before the clock starts)


def dask_rates(cfgs: list[RunConfig], models_json: dict[int, str], archs: tuple[str, ...], workers: list[int]
               ) -> dict:
    """Runs/s of the runs of ``cfgs`` on a LocalCluster of each number of worker processes, and the start."""
    import logging

    from dask.distributed import Client, LocalCluster

    out = {}
    for w in workers:
        t0 = time.perf_counter()
        with LocalCluster(n_workers=w, threads_per_worker=1, processes=True, dashboard_address=None,
                          silence_logs=logging.ERROR) as cluster, Client(cluster) as client:
            client.run(_warm)
            start_s = time.perf_counter() - t0
            progress(f"dask, {w} worker(s): {len(cfgs) * len(archs)} runs ...")
            t0 = time.perf_counter()
            tasks = tasks_of(cfgs)
            shipped = client.scatter(models_json, broadcast=True)
            size = task_size(len(tasks), w)
            futures = client.map(run_points, [tasks[i: i + size] for i in range(0, len(tasks), size)],
                                 models_json=shipped, archs=archs, bounds=False, pure=False)
            n = sum(len(r) for r in client.gather(futures))
            seconds = time.perf_counter() - t0
        out[str(w)] = {"runs": n * len(archs), "seconds": seconds, "runs_per_s": n * len(archs) / seconds,
                       "start_s": start_s}
    one = out[str(workers[0])]["runs_per_s"]
    for v in out.values():
        v["speedup"] = v["runs_per_s"] / one
    return out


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
    p.add_argument("--pool-runs", type=int, default=10000, help="runs on all cores (a process pool; 0: skip)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="processes of the pool (default: CPUs)")
    p.add_argument("--dask-runs", type=int, default=3000, help="runs on each Dask LocalCluster (0: skip)")
    p.add_argument("--dask-workers", default="1,2,4", help="worker processes of each LocalCluster (default 1,2,4)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    args = p.parse_args(argv)
    if args.runs < 1 or args.seeds < 1 or args.serial_runs < 1 or args.workers < 1:
        p.error("--runs, --seeds, --serial-runs and --workers must be >= 1")
    try:
        dask_workers = [int(w) for w in args.dask_workers.split(",")]
    except ValueError:
        p.error(f"--dask-workers: cannot read {args.dask_workers!r} (e.g. 1,2,4)")
    if args.pool_runs < 0 or args.dask_runs < 0 or min(dask_workers) < 1:
        p.error("--pool-runs and --dask-runs must be >= 0, --dask-workers >= 1")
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
    models_json = {s: m.to_json() for s, m in models_by_seed.items()}
    pool = dask = None
    if args.pool_runs:
        pool_cfgs = points(math.ceil(args.pool_runs / len(archs)), seeds)
        progress(f"pool of {args.workers} processes: {len(pool_cfgs) * len(archs)} runs ...")
        t0 = time.perf_counter()
        pool_rows = run_points_pool(tasks_of(pool_cfgs), models_json, archs, args.workers, bounds=False)
        pool_s = time.perf_counter() - t0
        same = all(pool_rows[i] == _rows(b, task[1], bounds=False)
                   for i, (b, task) in enumerate(zip(batch, tasks_of(cfgs[: len(pool_rows)]), strict=False)))
        pool = {"runs": len(pool_rows) * len(archs), "workers": args.workers, "seconds": pool_s,
                "runs_per_s": len(pool_rows) * len(archs) / pool_s, "equals_vectorised": same,
                "target_s_10000": TARGET_POOL_S}
    if args.dask_runs:
        dask = dask_rates(points(math.ceil(args.dask_runs / len(archs)), seeds), models_json, archs, dask_workers)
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
        "pool": pool,
        "dask": dask,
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
    if pool:
        rows.append((f"all cores (run_points_pool, {pool['workers']} processes)", str(pool["runs"]),
                     f"{pool['seconds']:.1f}", f"{pool['runs_per_s']:.1f}", f"{1000 / pool['runs_per_s']:.1f}"))
    for w, d in (dask or {}).items():
        rows.append((f"dask LocalCluster, {w} worker(s) (x{d['speedup']:.2f})", str(d["runs"]), f"{d['seconds']:.1f}",
                     f"{d['runs_per_s']:.1f}", f"{1000 / d['runs_per_s']:.1f}"))
    print(table(rows))
    if pool:
        print(f"all cores: 10000 runs in {10000 / pool['runs_per_s']:.1f} s (target < {TARGET_POOL_S:g} s); "
              f"rows == vectorised: {pool['equals_vectorised']}")
    print(f"ratio {result['ratio']:.1f}x (target >= {TARGET_RATIO:g}x); 1000 runs in "
          f"{1000 / vector_rate:.1f} s (target < {TARGET_S:g} s); serial results == vectorised: {identical}")
    print(f"batched {stats.vectorised} runs, scalar {stats.scalar}; one identification {identify_s:.2f} s "
          "(per seed, once: the sweep takes it from the model cache)")
    h = result["host"]
    print(f"host: {h['cpus']} CPUs, load {h['loadavg_1m']:.2f}, Python {h['python']} (shared host: figures are noisy)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
