"""The headline that cannot flatter: one fixed architecture's steady-state error against the steady loss-aware bound.

Two ways a headline can read better than the twin is: (i) the start-up transient -- bound (c) over the run assumes
the twin's prior error, and a run that starts where the prior's mean is beats it in the first ticks -- so the
headline's ratio is taken at t >= the settling window (:data:`twinsync.scoring.metrics.SETTLE_WINDOW_S`) against
(c)'s steady figure (``with_loss_mean_abs``: the stationary E|e_k|; where (c)'s own transient outlasts the window,
the expectation over the window is above it, so the ratio can only come out high; for a link whose loss is not
independent, the link's Monte Carlo over the same window, ``link_mc_steady_mean_abs``); (ii) a per-seed pick of
whichever architecture came closest to the truth, which no deployment can make -- so one architecture is chosen
for all seeds, the one whose steady ratio has the lowest mean over them, and its mean is given with a 95 %
t-interval over the seeds (n - 1 degrees of freedom; none for one run).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from twinsync.scoring.metrics import SETTLE_WINDOW_S
from twinsync.scoring.result import Headline


def t_interval95(values: Sequence[float]) -> tuple[float, float] | None:
    """The 95 % Student t-interval of the mean of ``values`` (None for fewer than two)."""
    n = len(values)
    if n < 2:
        return None
    from scipy.stats import t

    mean = sum(values) / n
    sd = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1))
    half = float(t.ppf(0.975, n - 1)) * sd / math.sqrt(n)
    return mean - half, mean + half


def run_bound(bound: Mapping[str, Any]) -> float:
    """(c) over the run (with the start-up transient) if the run has it, else (c)'s steady figure
    (:attr:`twinsync.scoring.bound.Bounds.headline`), m; the link's Monte Carlo where its loss is not independent."""
    return bound.get("link_mc_run_mean_abs", bound.get("run_mean_abs", bound["with_loss_mean_abs"]))


def steady_bound(bound: Mapping[str, Any]) -> float:
    """(c)'s steady figure, m: the stationary one, or for loss that is not independent the link's Monte Carlo
    over the run's steady part (t >= the settling window)."""
    return float(bound.get("link_mc_steady_mean_abs", bound["with_loss_mean_abs"]))


def headline(runs: Sequence[Any]) -> Headline | None:
    """The headline over ``runs`` (:class:`~twinsync.scoring.result.RunResult` or its JSON form, one per seed):
    the architecture with the lowest mean steady ratio among those every run has a steady figure of (None if
    none has). One run: its own figures, no interval."""
    if not runs:
        return None
    archs = [a for a in runs[0]["architectures"]
             if all(r["architectures"].get(a, {}).get("mean_abs_error_true_steady") is not None for r in runs)]
    if not archs:
        return None
    bounds = [steady_bound(r["bound"]) for r in runs]
    ratios = {a: [r["architectures"][a]["mean_abs_error_true_steady"] / b for r, b in zip(runs, bounds, strict=True)]
              for a in archs}
    mean = {a: sum(v) / len(v) for a, v in ratios.items()}
    best = min(archs, key=mean.__getitem__)
    n = len(runs)
    run_ratio = [r["architectures"][best]["mean_abs_error_true"] / run_bound(r["bound"]) for r in runs]
    return Headline(best_fixed_arch=best, ratio_steady=mean[best], ratio_steady_ci95=t_interval95(ratios[best]),
                    ratio_run=sum(run_ratio) / n, settle_window_s=SETTLE_WINDOW_S, seeds=n,
                    mean_abs_steady=sum(r["architectures"][best]["mean_abs_error_true_steady"] for r in runs) / n,
                    bound_steady=sum(bounds) / n, ratio_steady_by_arch=mean)


__all__ = ["headline", "run_bound", "steady_bound", "t_interval95"]
