"""PNG figures like the paper's Fig. 5 (y and y' per architecture) and Fig. 6 (errors with the 2 % band)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_outputs(path: Path, t: np.ndarray, y_true: np.ndarray, twins: dict[str, np.ndarray],
                 title: str = "Plant and twin outputs", ylim_pad: float = 0.5) -> Path:
    """Fig. 5: the plant's true position and every twin's y' (m) over time (s)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(9, 4.5), dpi=110)
    ax.plot(t, y_true, "k-", lw=1.6, label="plant y (true)")
    styles = ["--", "-.", ":", (0, (5, 1)), (0, (3, 1, 1, 1))]
    for i, (name, y) in enumerate(twins.items()):
        ax.plot(t, y, linestyle=styles[i % len(styles)], lw=1.3, label=f"twin {name}")
    lo, hi = float(np.min(y_true)), float(np.max(y_true))
    ax.set_ylim(lo - ylim_pad, hi + ylim_pad)  # a diverging twin would hide the rest
    ax.set_xlabel("time (s)")
    ax.set_ylabel("ball position (m)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_errors(path: Path, t: np.ndarray, y_true: np.ndarray, twins: dict[str, np.ndarray],
                title: str = "Synchronization error y - y' (vs true position)", band: float = 0.02) -> Path:
    """Fig. 6: e = y - y' (m) per twin, with the +-2 % |y| settling band."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(9, 4.5), dpi=110)
    b = band * np.abs(y_true)
    ax.fill_between(t, -b, b, color="0.85", label=f"±{band:.0%} of |y|")
    spread = 0.0
    for name, y in twins.items():
        e = y_true - y
        ax.plot(t, e, lw=0.9, label=f"twin {name}")
        if np.all(np.isfinite(e)) and np.max(np.abs(e)) < 1.0:
            spread = max(spread, float(np.percentile(np.abs(e), 99.5)))
    spread = max(spread, float(np.max(b)) if len(b) else 0.05) * 1.5
    ax.set_ylim(-spread, spread)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("error (m)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
