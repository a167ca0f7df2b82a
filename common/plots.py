"""PNG figures like the paper's Fig. 5 (y and y' per architecture) and Fig. 6 (errors with the 2 % band); the
``plot_runs_*`` variants overlay several runs (e.g. logs given to ``twinsync report``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_outputs(path: Path, t: np.ndarray, y_true: np.ndarray, twins: dict[str, np.ndarray],
                 title: str = "Plant and twin outputs") -> Path:
    """Fig. 5: the plant's true position and every twin's y' (m) over time (s), one run."""
    return plot_runs_outputs(path, [RunSeries(name, t, y_true, y) for name, y in twins.items()], title)


def plot_errors(path: Path, t: np.ndarray, y_true: np.ndarray, twins: dict[str, np.ndarray],
                title: str = "Synchronization error y - y' (vs true position)") -> Path:
    """Fig. 6: e = y - y' (m) per twin, with the +-2 % |y| settling band, one run."""
    return plot_runs_errors(path, [RunSeries(name, t, y_true, y) for name, y in twins.items()], title)


@dataclass(frozen=True)
class RunSeries:
    """One run for the overlay plots: label, sample times (s), true position (m) and twin output y' (m)."""

    label: str
    t: np.ndarray
    y_true: np.ndarray
    y_twin: np.ndarray


def _truth_groups(runs: list[RunSeries]) -> list[tuple[RunSeries, list[str]]]:
    """Runs grouped by the same plant truth (equal t and y, or one a prefix of the other, e.g. a recovered
    log): one truth curve per group, the longest."""
    groups: list[list] = []  # [reference run, labels]
    for r in runs:
        for g in groups:
            ref = g[0]
            n = min(len(ref.t), len(r.t))
            if n and np.array_equal(ref.t[:n], r.t[:n]) and np.array_equal(ref.y_true[:n], r.y_true[:n]):
                g[1].append(r.label)
                if len(r.t) > len(ref.t):
                    g[0] = r
                break
        else:
            groups.append([r, [r.label]])
    return [(g[0], g[1]) for g in groups]


def plot_runs_outputs(path: Path, runs: list[RunSeries], title: str = "Plant and twin outputs",
                      ylim_pad: float = 0.5) -> Path:
    """Fig. 5 across runs: each distinct plant truth y (solid) and every run's twin output y' (dashed), m."""
    if not runs:
        raise ValueError("no runs to plot")
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(9, 4.5), dpi=110)
    groups = _truth_groups(runs)
    for i, (ref, labels) in enumerate(groups):
        label = "plant y (true)" if len(groups) == 1 else f"plant y (true), {', '.join(labels)}"
        ax.plot(ref.t, ref.y_true, color="k" if len(groups) == 1 else f"{0.15 + 0.5 * i / len(groups):.2f}",
                lw=1.6, label=label)
    styles = ["--", "-.", ":", (0, (5, 1)), (0, (3, 1, 1, 1))]
    for i, r in enumerate(runs):
        ax.plot(r.t, r.y_twin, linestyle=styles[i % len(styles)], lw=1.2, label=f"twin y', {r.label}")
    lo = min(float(np.min(r.y_true)) for r in runs)
    hi = max(float(np.max(r.y_true)) for r in runs)
    ax.set_ylim(lo - ylim_pad, hi + ylim_pad)  # a diverging twin would hide the rest
    ax.set_xlabel("time (s)")
    ax.set_ylabel("ball position (m)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_runs_errors(path: Path, runs: list[RunSeries],
                     title: str = "Synchronization error y - y' (vs true position)", band: float = 0.02) -> Path:
    """Fig. 6 across runs: e = y - y' (m) of every run, with the +-2 % |y| band of each distinct plant truth."""
    if not runs:
        raise ValueError("no runs to plot")
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(9, 4.5), dpi=110)
    groups = _truth_groups(runs)
    bmax = 0.0
    for ref, labels in groups:
        b = band * np.abs(ref.y_true)
        bmax = max(bmax, float(np.max(b)) if len(b) else 0.0)
        label = f"±{band:.0%} of |y|" if len(groups) == 1 else f"±{band:.0%} of |y|, {', '.join(labels)}"
        ax.fill_between(ref.t, -b, b, color="0.8", alpha=0.9 if len(groups) == 1 else 0.4, label=label)
    spread = 0.0
    for r in runs:
        e = r.y_true - r.y_twin
        ax.plot(r.t, e, lw=0.9, label=f"twin {r.label}")
        if np.all(np.isfinite(e)) and np.max(np.abs(e)) < 1.0:
            spread = max(spread, float(np.percentile(np.abs(e), 99.5)))
    spread = max(spread, bmax if bmax > 0 else 0.05) * 1.5
    ax.set_ylim(-spread, spread)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("error (m)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
