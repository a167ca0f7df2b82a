"""The three bound figures (twinsync.scoring.bound) for seeds 0..9 with each seed's identified model, beside what the
twins achieve in the same run; and the time bounds() takes.

    .venv/bin/python bench/bound_check.py [--seeds N] [--no-runs]

Columns (m, mean |e| against the true position): gain = identified acceleration gain; (a) true = the optimal
predictor with the true model; (b1) claim = the identified model's own steady-state figure (the old bound);
(b2) actual = the identified-model Kalman predictor on the true closed loop; (c) = with loss, steady;
(c) run = with loss over the run from architecture II's prior diag(1e-3, 1e-4), and from a diffuse diag(1, 1);
then the twins' mean |e| and the ratio best / (c) run, with one run's sampling spread of that ratio.
"""

from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import replace

import numpy as np

from twinsync.config import NetworkConfig, RunConfig
from twinsync.scoring.bound import best_twin, bounds, bounds_for_run
from twinsync.studies.model_cache import cached_model

POINTS = ((0.040, 0.025), (0.100, 0.10))
ARCHS = ("kalman", "kalman-nowcast", "pid-tracking")
TWIN_P0 = np.diag([1e-3, 1e-4])
DIFFUSE = np.diag([1.0, 1.0])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--no-runs", action="store_true", help="skip the twin runs (bounds only)")
    args = ap.parse_args()
    base = RunConfig()
    ts = []
    for _ in range(20):
        t0 = time.perf_counter()
        bounds(base.plant, base.noise, 0.04, 0.025, cached_model(base)[0], np.random.default_rng(0),
               n_samples=5000, prior_P0=TWIN_P0)
        ts.append(time.perf_counter() - t0)
    print(f"bounds() at the defaults (model, n_samples=5000, prior): median {statistics.median(ts) * 1e3:.0f} ms, "
          f"max {max(ts) * 1e3:.0f} ms over {len(ts)}")
    for delay, loss in POINTS:
        print(f"\n### delay {delay * 1e3:g} ms, loss {loss:.1%}\n")
        head = ["seed", "gain", "(a) true", "(b1) claim", "(b2) actual", "(c) steady", "(c) run", "(c) run diffuse"]
        if not args.no_runs:
            head += [*ARCHS, "ratio best/(c) run"]
        print("| " + " | ".join(head) + " |")
        print("|" + "---|" * len(head))
        for seed in range(args.seeds):
            cfg = replace(base, seed=seed, network=NetworkConfig(delay_s=delay, loss=loss))
            model = cached_model(cfg)[0]
            b = bounds_for_run(cfg, model, prior_P0=TWIN_P0)
            bd = bounds_for_run(cfg, model, prior_P0=DIFFUSE)
            d = b.as_dict()
            row = [str(seed), f"{model.acceleration_gain:.4f}", f"{d['true_mean_abs_predicted']:.5f}",
                   f"{d['mean_abs_predicted']:.5f}", f"{d['identified_actual_mean_abs']:.5f}",
                   f"{d['with_loss_mean_abs']:.5f} ±{d['with_loss_mean_abs_se'] / d['with_loss_mean_abs']:.2%}",
                   f"{d['run_mean_abs']:.5f}", f"{bd.as_dict()['run_mean_abs']:.5f}"]
            if not args.no_runs:
                from twinsync.studies.experiment import run_experiment

                res = run_experiment(cfg, model, ARCHS).to_json()
                archs = res["architectures"]
                row += [f"{archs[a]['mean_abs_error_true']:.5f}" for a in ARCHS]
                name, best = best_twin(archs)
                row.append(f"{b.ratio(best):.2f} ±{b.ratio_sd:.2f} ({name})")
            print("| " + " | ".join(row) + " |")


if __name__ == "__main__":
    main()
