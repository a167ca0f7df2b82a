"""``kalman-input-nowcast`` (the plant's input predicted by a controller copy) against the twins that hold the last
input, over seeds, on the paper's scenario under netem profiles with gaps: per architecture the steady mean |e|
(t >= the settling window) and the mean |e| on the ticks inside a long gap (the newest sample sent a delay ago is
at least ``--gap`` samples after the newest one received: the link lost every sample since), and per seed the
ratio of the input-nowcast to kalman-nowcast with a 95 % t-interval.

A script, not a test: no assertions. Deterministic (seeded).

    .venv/bin/python bench/input_nowcast.py [--seeds 30] [--nets outage,flapping,wifi-bursty]
"""

from __future__ import annotations

import argparse
import statistics

import numpy as np
from scipy import stats

from twinsync.config import RunConfig
from twinsync.scoring.metrics import SETTLE_WINDOW_S
from twinsync.studies.experiment import run_experiment
from twinsync.studies.model_cache import cached_model

ARCHS = ("kalman", "kalman-nowcast", "kalman-input-nowcast", "ukf")
BASE, NEW = "kalman-nowcast", "kalman-input-nowcast"


def gap_ticks(lost: np.ndarray, delay: int, gap: int) -> np.ndarray:
    """Ticks k whose sample k - delay and the ``gap`` - 1 before it were all lost (bool per tick)."""
    n = len(lost)
    last = np.maximum.accumulate(np.where(~lost, np.arange(n), -1))  # newest received sample <= j
    out = np.zeros(n, dtype=bool)
    j = np.arange(n) - delay
    ok = j >= 0
    out[ok] = (j[ok] - last[j[ok]]) >= gap
    return out


def ci95(xs: list[float]) -> tuple[float, float, float]:
    m = statistics.fmean(xs)
    h = stats.t.ppf(0.975, len(xs) - 1) * statistics.stdev(xs) / len(xs) ** 0.5
    return m, m - h, m + h


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, default=30)
    p.add_argument("--nets", default="outage,flapping,wifi-bursty")
    p.add_argument("--gap", type=int, default=10, help="samples (default 10: 100 ms)")
    a = p.parse_args()
    for net in a.nets.split(","):
        steady = {x: [] for x in ARCHS}
        in_gap = {x: [] for x in ARCHS}
        ratio, gap_share = [], []
        for seed in range(a.seeds):
            cfg = RunConfig(seed=seed).with_network_profile(net)
            model, _, _ = cached_model(cfg)
            res = run_experiment(cfg, model, ARCHS)
            tr = res.trace
            late = tr.t >= SETTLE_WINDOW_S
            delay = round(cfg.network.netem.delay_s / cfg.plant.Ts)
            # every twin is fed through its own link on the same seed: one loss pattern for all
            g = gap_ticks(res.runs[ARCHS[0]].lost, delay, a.gap) & late
            for x in ARCHS:
                e = np.abs(res.runs[x].y_twin - tr.r)
                steady[x].append(float(e[late].mean()))
                if g.any():
                    in_gap[x].append(float(e[g].mean()))
            gap_share.append(float(g.mean()))
            ratio.append(steady[NEW][-1] / steady[BASE][-1])
        share = 100 * statistics.fmean(gap_share)
        print(f"## {net}: {a.seeds} seeds, ticks in a gap of >= {a.gap} samples: {share:.2f} %")
        print("| architecture | steady mean|e| mm | in a gap mm |")
        print("|---|---|---|")
        for x in ARCHS:
            g = f"{1e3 * statistics.fmean(in_gap[x]):.2f}" if in_gap[x] else "-"
            print(f"| {x} | {1e3 * statistics.fmean(steady[x]):.3f} | {g} |")
        m, lo, hi = ci95(ratio)
        better = sum(r < 1 for r in ratio)
        print(f"{NEW} / {BASE}, steady, per seed: {m:.4f} [{lo:.4f}, {hi:.4f}] (95 %), lower in {better}/{len(ratio)}")
        if in_gap[NEW]:
            m, lo, hi = ci95([n / b for n, b in zip(in_gap[NEW], in_gap[BASE], strict=True)])
            print(f"{NEW} / {BASE}, in a gap, per seed: {m:.4f} [{lo:.4f}, {hi:.4f}] (95 %)")
        print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
