"""Run the paper's experiment in one process: identify (or load) a model, run the scenario, score twins I-III.

Prints a paper-style table (architecture x metric) with the paper's figures and the Kalman bound beside
ours, and writes PNGs like the paper's Fig. 5 (outputs) and Fig. 6 (errors with the 2 % band).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from common.experiment import ExperimentConfig, identify, mean_over_seeds, run_experiment
from common.plots import plot_errors, plot_outputs
from common.scenario import load_scenario
from common.table import format_table
from services import cli_args as ca


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--arch", type=ca.architectures, default="all",
                   help="architecture: controller-copy|kalman|pid-tracking|kalman-nowcast, I|II|III, a comma list "
                        "or 'all' (the paper's three; default)")
    p.add_argument("--seed", type=ca.non_negative_int, default=0, help="run seed (default 0)")
    p.add_argument("--seeds", type=ca.positive_int, default=1, help="run N seeds from --seed on and average")
    p.add_argument("--delay", type=ca.non_negative_float, default=0.040, help="uplink delay, s (default 0.040)")
    p.add_argument("--loss", type=ca.probability, default=0.025, help="uplink loss probability (default 0.025)")
    p.add_argument("--model", type=ca.model_file, default=None,
                   help="identified model JSON (default: identify afresh for each seed)")
    p.add_argument("--scenario", default="paper", help="built-in scenario name or a TOML file (default paper)")
    p.add_argument("--plot-dir", type=Path, default=Path("out"), help="where the PNGs go (default ./out)")
    p.add_argument("--no-plots", action="store_true", help="do not write PNGs")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")


def run(args: argparse.Namespace) -> int:
    try:
        scenario = load_scenario(args.scenario)
    except ValueError as exc:
        raise ca.UsageError(str(exc)) from None
    archs = args.arch  # argparse applies the type to the default "all" too
    results = []
    last = None
    for seed in range(args.seed, args.seed + args.seeds):
        t0 = time.perf_counter()
        model = args.model
        if model is None:
            if args.seeds > 1 or not args.json:
                ca.progress(f"[seed {seed}] identifying the model (300 s closed-loop experiment)...")
            model, _ = identify(seed)
        cfg = ExperimentConfig(seed=seed, scenario=scenario, delay_s=args.delay, loss=args.loss)
        last = run_experiment(cfg, model, archs)
        results.append(last.to_json())
        if args.seeds > 1:
            ca.progress(f"[seed {seed}] done in {time.perf_counter() - t0:.1f} s ({len(results)}/{args.seeds})")
    out: dict = results[0] if len(results) == 1 else {
        "seeds": [r["seed"] for r in results],
        "mean": {"architectures": mean_over_seeds(results),
                 "acceleration_gain": sum(r["acceleration_gain"] for r in results) / len(results),
                 "true_acceleration_gain": results[0]["true_acceleration_gain"],
                 "bound": {k: sum(r["bound"][k] for r in results) / len(results) for k in results[0]["bound"]}},
        "runs": results,
    }
    if not args.no_plots and last is not None:
        args.plot_dir.mkdir(parents=True, exist_ok=True)
        twins = {a: r.y_twin for a, r in last.runs.items()}
        tag = f"seed{last.config.seed}"
        f5 = plot_outputs(args.plot_dir / f"fig5_outputs_{tag}.png", last.trace.t, last.trace.r, twins)
        f6 = plot_errors(args.plot_dir / f"fig6_errors_{tag}.png", last.trace.t, last.trace.r, twins)
        out["plots"] = [str(f5), str(f6)]
    if args.json:
        ca.print_json(out)
        return 0
    for r in results:
        print(format_table(r, title=f"seed {r['seed']}: scenario {r['scenario']}, delay {r['delay_s'] * 1000:g} ms, "
                                    f"loss {r['loss']:.1%}, {r['packets_lost']} packets lost"))
        print()
    if len(results) > 1:
        print(format_table(out["mean"], title=f"mean over {len(results)} seeds ({results[0]['seed']}.."
                                              f"{results[-1]['seed']})"))
    if "plots" in out:
        print("plots: " + ", ".join(out["plots"]))
    return 0
