"""Run the paper's experiment in one process: identify (or load) a model, run the scenario, score the twins.

Prints a paper-style table (architecture x metric) with the paper's figures and the Kalman bound beside ours,
and writes PNGs like the paper's Fig. 5 (outputs, one panel per architecture) and Fig. 6 (errors with the
2 % band); figure names carry the run's configuration (a rerun of it replaces its own), never another run's.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

from twinsync.config import ConfigError
from twinsync.services.cli import args as ca
from twinsync.services.cli.run_args import add_config_arguments, config_from_args, writable_dir


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p, named=("seed", "duration", "delay", "loss"))
    p.add_argument("--arch", type=ca.architectures, default="all", help=ca.arch_help("all"))
    p.add_argument("--seeds", type=ca.positive_int, default=1, help="run N seeds from the seed on and average")
    p.add_argument("--model", type=ca.model_file, default=None,
                   help="identified model JSON (default: identify for each seed, cached)")
    p.add_argument("--plot-dir", type=Path, default=Path("out"), help="where the PNGs go (default ./out)")
    p.add_argument("--no-plots", action="store_true", help="do not write PNGs")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")


def _figures(plot_dir: Path, last, result: dict, name: str) -> list[str]:
    """Fig. 5 and Fig. 6 of the run ``last``, named and titled by its configuration (``name``: its file's stem)
    and a hash of it and the architectures: a rerun of the same configuration replaces its own figures."""
    from twinsync.report.plots import RunLabel, figure_paths, figure_stem, plot_errors, plot_outputs

    stem = figure_stem(name, last.config.digest(), list(last.runs))
    label = RunLabel.from_result(result, extra=f"config {stem}")
    paths = figure_paths(plot_dir, stem)
    t, tr = last.trace.t, last.trace
    twins = {a: r.y_twin for a, r in last.runs.items()}
    settle = {a: m["settling_time_s"] for a, m in last.metrics.items()}
    robust = {a: m["settling_time_robust_s"] for a, m in last.metrics.items()}
    f5 = plot_outputs(paths.outputs, t, tr.r, twins, label, setpoint=tr.setpoint, y_measured=tr.y, settling=settle,
                      beam_length=last.config.plant.L)
    f6 = plot_errors(paths.errors, t, tr.r, twins, label, settling=settle, settling_robust=robust)
    return [str(f5), str(f6)]


def _seed_line(r: dict) -> str:
    """One seed's run in a line: its packets lost and its best architecture's mean |e| (true, m)."""
    best = (r.get("bound_ratio") or {}).get("best") or min(
        r["architectures"], key=lambda a: r["architectures"][a]["mean_abs_error_true"])
    return (f"  seed {r['seed']}: {r['packets_lost']} packets lost; best {best}, "
            f"mean|e| {r['architectures'][best]['mean_abs_error_true']:.4f} m")


def run(args: argparse.Namespace) -> int:
    try:
        base = config_from_args(args)
        if not args.no_plots:
            writable_dir(args.plot_dir, "plot folder")
    except (ConfigError, ValueError) as exc:
        raise ca.UsageError(str(exc)) from None
    from twinsync.report.table import format_table, network_phrase
    from twinsync.services.cli.progress import Progress
    from twinsync.studies.experiment import run_experiment, seeds_result

    archs = args.arch
    results = []
    last = None
    seeds = range(base.seed, base.seed + args.seeds)
    with Progress("seeds" if args.seeds > 1 else "experiment", total=len(seeds)) as progress:
        for i, seed in enumerate(seeds):
            cfg = replace(base, seed=seed)
            model, source = args.model, ""
            if model is None:
                identified: list[bool] = []

                def identifying(seed: int = seed, i: int = i, identified: list[bool] = identified) -> None:
                    identified.append(True)
                    progress.update(i, status=f"seed {seed}: identifying (cached for next time)")

                model, _ = ca.cached_model_or_refuse(cfg, identifying)
                source = "" if identified else "model from the cache; "
            n = f"{len(archs)} architecture{'s' if len(archs) != 1 else ''}"
            progress.update(i, status=f"seed {seed}: {source}running {n}")
            last = run_experiment(cfg, model, archs)
            results.append(last.result())
            progress.update(i + 1, status=f"seed {seed} done")
    out = results[0] if len(results) == 1 else seeds_result(results)
    if not args.no_plots and last is not None:
        out.plots = _figures(args.plot_dir, last, results[-1], Path(args.config).stem if args.config else "default")
    if args.json:
        ca.print_json(out)
        return 0
    if len(results) == 1:
        r = results[0]
        print(format_table(r, title=f"seed {r['seed']}: scenario {r['scenario']}, {network_phrase(r)}, "
                                    f"{r['packets_lost']} packets lost"))
        print()
    else:
        print(f"scenario {results[0]['scenario']}, {network_phrase(results[0])}; each seed's best architecture:")
        print("\n".join(_seed_line(r) for r in results))
        print()
        print(format_table(out.mean, seeds=len(results), headline=out.get("headline"),
                           title=f"mean over {len(results)} seeds ({results[0]['seed']}..{results[-1]['seed']}); "
                                 "settling: mean over the seeds that settled (how many)"))
    if "plots" in out:
        print("plots: " + ", ".join(out.plots))
    return 0
