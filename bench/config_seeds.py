"""Every example configuration over seeds: each architecture's mean |e| (vs the true position) beside the bound.

``python bench/config_seeds.py [--seeds 10] [--archs kalman,kalman-nowcast] [CONFIG ...]`` (default: every
file in configs/). Prints a markdown table per configuration: mean over the seeds of each architecture's mean
|e|, of bound (c) over the run (true model, the configured loss, from the twin's prior) and of bound (a), the
best twin's ratio to (c), settling (robust, mean of the seeds that settled) and, with faults, the re-sync
time. Not a test: numbers for the README and the closing notes. Deterministic (seeded)."""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from twinsync.config import load_config  # noqa: E402
from twinsync.experiment import run_experiment  # noqa: E402
from twinsync.model_cache import cached_model  # noqa: E402


def _fmt(v) -> str:
    return "never" if v is None else f"{v:.4f}" if abs(v) < 1 else f"{v:.3g}"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("configs", nargs="*", type=Path)
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--archs", default="kalman,kalman-nowcast")
    p.add_argument("--set", dest="sets", action="append", default=[], help="KEY=VALUE on every configuration")
    args = p.parse_args()
    archs = tuple(args.archs.split(","))
    paths = args.configs or sorted((ROOT / "configs").glob("*.toml"))
    from twinsync.config import parse_assignment

    over = dict(parse_assignment(s) for s in args.sets)
    for path in paths:
        base = load_config(path, over or None)
        rows: dict[str, list] = {a: [] for a in archs}
        bc, ba, ratio, refused = [], [], [], []
        for seed in range(args.seeds):
            cfg = replace(base, seed=seed)
            try:
                model, _, _ = cached_model(cfg)
            except ValueError as exc:
                refused.append(f"seed {seed}: {exc}")
                continue
            res = run_experiment(cfg, model, archs).to_json()
            for a in archs:
                rows[a].append(res["architectures"][a])
            bc.append(res["bound"]["run_mean_abs"])
            ba.append(res["bound"]["true_mean_abs_predicted"])
            ratio.append(res["bound_ratio"]["ratio"])
        n = len(bc)
        refusals = f"; {len(refused)} identifications refused" if refused else ""
        print(f"\n### {path.name} ({n} seeds{refusals})")
        resync = any("resync_time_s" in r[0] for r in rows.values() if r)
        head = "| architecture | mean\\|e\\| true (m) | settle robust (s, settled) |" + (" re-sync (s, re-synced) |"
                                                                                       if resync else "")
        print(head)
        print("|---|---|---|" + ("---|" if resync else ""))
        for a, rs in rows.items():
            if not rs:
                continue
            mean = np.mean([r["mean_abs_error_true"] for r in rs])
            st = [r["settling_time_robust_s"] for r in rs if r["settling_time_robust_s"] is not None]
            line = f"| {a} | {mean:.5f} | {_fmt(np.mean(st)) if st else 'never'} ({len(st)}/{n}) |"
            if resync:
                rt = [r["resync_time_s"] for r in rs if r.get("resync_time_s") is not None]
                line += f" {_fmt(np.mean(rt)) if rt else 'never'} ({len(rt)}/{n}) |"
            print(line)
        if n:
            print(f"| bound (c), over the run | {np.mean(bc):.5f} | |" + (" |" if resync else ""))
            print(f"| bound (a), no loss, steady | {np.mean(ba):.5f} | |" + (" |" if resync else ""))
            print(f"\nbest twin / bound (c): mean {np.mean(ratio):.3f} (seeds {min(ratio):.3f}..{max(ratio):.3f})")
        for line in refused:
            print(f"refused: {line}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
