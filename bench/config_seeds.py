"""Every example configuration over seeds: each architecture (honest, and oracle with --knowledge both) beside
the bounds, with settling, re-sync and the sync alarm.

``python bench/config_seeds.py [--seeds 10] [--archs all] [--knowledge honest|oracle|both] [CONFIG ...]``
(default: every file in configs/). Prints a markdown table per configuration: over the seeds, each architecture's
mean |e| (vs the true position), settling (the paper's rule and the robust one, mean of the seeds that settled),
with faults the re-sync time, when the twin lost sync (by the truth) and its alarm latency after the fault, and
its false alarms per hour in sync (pooled); then bounds (a), (b) and (c) and the best honest twin's ratio to (c).
Not a test: numbers for the README and the closing notes. Deterministic (seeded)."""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from twinsync.config import load_config  # noqa: E402
from twinsync.studies.experiment import run_experiment  # noqa: E402
from twinsync.studies.model_cache import cached_model  # noqa: E402


def _fmt(v) -> str:
    return "never" if v is None else f"{v:.4f}" if abs(v) < 1 else f"{v:.3g}"


def _counted(m: dict, key: str, count: str, n: int) -> str:
    return f"{_fmt(m[key]) if m[key] is not None else 'never'} ({m[count]}/{n})"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("configs", nargs="*", type=Path)
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--archs", default="all", help="comma-separated architectures, or all")
    p.add_argument("--knowledge", choices=("honest", "oracle", "both"), default="honest")
    p.add_argument("--set", dest="sets", action="append", default=[], help="KEY=VALUE on every configuration")
    p.add_argument("--net", default=None, help="a netem profile (configs/net/) on every configuration")
    args = p.parse_args()
    from twinsync.config import parse_assignment
    from twinsync.studies.experiment import mean_over_seeds
    from twinsync.twins import ARCHITECTURES

    archs = tuple(ARCHITECTURES) if args.archs == "all" else tuple(args.archs.split(","))
    levels = ("honest", "oracle") if args.knowledge == "both" else (args.knowledge,)
    paths = args.configs or sorted((ROOT / "configs").glob("*.toml"))
    over = dict(parse_assignment(s) for s in args.sets)
    for path in paths:
        base = load_config(path, over or None)
        if args.net:
            base = base.with_network_profile(args.net)
        results: dict[str, list[dict]] = {k: [] for k in levels}
        refused = []
        for seed in range(args.seeds):
            try:
                model, _, _ = cached_model(replace(base, seed=seed))
            except ValueError as exc:
                refused.append(f"seed {seed}: {exc}")
                continue
            for level in levels:
                cfg = base.with_overrides({"seed": seed, "twin.knowledge": level})
                results[level].append(run_experiment(cfg, model, archs).to_json())
        n = len(results[levels[0]])
        refusals = f"; {len(refused)} identifications refused" if refused else ""
        link = f", {base.network.label()}" if args.net else ""
        print(f"\n### {path.name}{link} ({n} seeds{refusals})")
        if not n:
            continue
        fault = bool(base.faults)
        head = ["architecture", "mean\\|e\\| true (m)", "settle (s)", "settle robust (s)"]
        head += ["re-sync (s)", "lost sync (s after fault)", "alarm (s after fault)"] if fault else []
        head += ["false alarms / h (h in sync)"]
        print("| " + " | ".join(head) + " |")
        print("|" + "---|" * len(head))
        for level in levels:
            agg = mean_over_seeds(results[level])
            for a in archs:
                m = agg[a]
                cells = [f"{a} ({level})" if len(levels) > 1 else a, f"{m['mean_abs_error_true']:.5f}",
                         _counted(m, "settling_time_s", "settled_runs", n),
                         _counted(m, "settling_time_robust_s", "settled_runs_robust", n)]
                if fault:
                    cells += [_counted(m, "resync_time_s", "resynced_runs", n),
                              _counted(m, "lost_sync_s", "lost_sync_runs", n),
                              _counted(m, "alarm_latency_s", "alarmed_runs", n)]
                rate = m["false_alarms_per_hour"]
                hours = sum(r["architectures"][a]["in_sync_hours"] for r in results[level])
                cells.append(f"{'-' if rate is None else f'{rate:.2f}'} ({hours:.2f} h)")
                print("| " + " | ".join(cells) + " |")
        honest = results[levels[0]]
        bound = {key: np.mean([r["bound"][key] for r in honest]) for key in
                 ("true_mean_abs_predicted", "identified_actual_mean_abs", "run_mean_abs")}
        blank = " |" * (len(head) - 2)
        print(f"| bound (a): true model, no loss, steady | {bound['true_mean_abs_predicted']:.5f} |{blank}")
        print(f"| bound (b): identified model's filter on the true plant | {bound['identified_actual_mean_abs']:.5f} |"
              f"{blank}")
        print(f"| bound (c): true model, the loss, from the prior, over the run | {bound['run_mean_abs']:.5f} |{blank}")
        ratio = [r["bound_ratio"]["ratio"] for r in honest]
        best = {r["bound_ratio"]["best"] for r in honest}
        print(f"\nbest {levels[0]} twin ({', '.join(sorted(best))}) / bound (c): mean {np.mean(ratio):.3f} "
              f"(seeds {min(ratio):.3f}..{max(ratio):.3f})")
        for line in refused:
            print(f"refused: {line}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
