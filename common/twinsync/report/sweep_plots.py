"""PNG figures of a sweep (twinsync.studies.sweep): each architecture's mean |e| against one axis (the others held at
the base configuration's nearest grid point), the spread over seeds shaded; and one heat map per architecture
over two axes (a cell per grid point, its value in it, a colour scale per architecture). Pure: summary rows in,
PNG paths out; matplotlib imported lazily, no pyplot state."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

DPI = 120
_UNITS = {"delay": ("delay (ms)", 1e3), "loss": ("loss (%)", 100.0)}
OFF_SCALE = 20.0  # an architecture whose smallest error is this many times the best one's is listed, not drawn


def _axis_label(name: str) -> tuple[str, float]:
    if name in _UNITS:
        return _UNITS[name]
    if name.endswith("_s"):
        return f"{name} (ms)", 1e3
    return name, 1.0


def plot_curve(path: str | Path, summary: Sequence[dict], axis: str, fixed: dict[str, float], title: str) -> Path:
    """Mean |e| (mm) against ``axis`` per architecture, the others at ``fixed``; +-1 sd over seeds shaded."""
    from matplotlib.figure import Figure

    label, scale = _axis_label(axis)
    fig = Figure(figsize=(8.0, 4.6), dpi=DPI, layout="constrained")
    ax = fig.subplots()
    lines = {arch: sorted((s for s in summary if s["arch"] == arch
                           and all(s[k] == v for k, v in fixed.items() if k != axis)), key=lambda s: s[axis])
             for arch in sorted({s["arch"] for s in summary})}
    lines = {a: pts for a, pts in lines.items() if pts}
    best = min((min(p["mean"] for p in pts) for pts in lines.values()), default=0.0)
    off = {a: pts for a, pts in lines.items() if best > 0 and min(p["mean"] for p in pts) > OFF_SCALE * best}
    for arch, pts in lines.items():
        if arch in off:
            continue
        x = np.array([p[axis] for p in pts]) * scale
        m = np.array([p["mean"] for p in pts]) * 1e3
        sd = np.array([p["sd"] for p in pts]) * 1e3
        (line,) = ax.plot(x, m, marker="o", ms=3, lw=1.4, label=arch)
        ax.fill_between(x, m - sd, m + sd, color=line.get_color(), alpha=0.15, lw=0)
    held = ", ".join(f"{_axis_label(k)[0].split(' (')[0]} {v * _axis_label(k)[1]:g}"
                     f"{_unit(k)}" for k, v in fixed.items() if k != axis)
    ax.set_title(f"{title}" + (f" ({held})" if held else ""), fontsize=10)
    if off:
        note = "off scale: " + ", ".join(f"{a} ({min(p['mean'] for p in pts):.3g} m at best)" for a, pts in off.items())
        ax.text(0.01, 0.99, note, transform=ax.transAxes, va="top", fontsize=7, color="0.35")
    ax.set_xlabel(label, fontsize=9)
    ax.set_ylabel("mean |y - y'| vs true position (mm)", fontsize=9)
    ax.set_yscale("log")
    _plain_log_ticks(ax.yaxis)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, frameon=False, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    path = Path(path)
    fig.savefig(path, dpi=DPI)
    return path


def plot_heatmaps(path: str | Path, summary: Sequence[dict], x_axis: str, y_axis: str, fixed: dict[str, float],
                  title: str) -> Path:
    """One panel per architecture: mean |e| (mm) over two axes, one cell per grid point (ticks at the swept
    values), the value written in each cell, and each panel its own colour scale (an architecture metres off,
    e.g. controller-copy, cannot flatten the others)."""
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure

    archs = sorted({s["arch"] for s in summary})
    xs = sorted({s[x_axis] for s in summary})
    ys = sorted({s[y_axis] for s in summary})
    grids = {}
    for arch in archs:
        g = np.full((len(ys), len(xs)), np.nan)
        for s in summary:
            if s["arch"] == arch and all(s[k] == v for k, v in fixed.items() if k not in (x_axis, y_axis)):
                g[ys.index(s[y_axis]), xs.index(s[x_axis])] = s["mean"] * 1e3
        grids[arch] = g
    cols = min(3, len(archs))
    rows = -(-len(archs) // cols)
    fig = Figure(figsize=(4.6 * cols, 3.6 * rows + 0.5), dpi=DPI, layout="constrained")
    axes = np.atleast_1d(fig.subplots(rows, cols, squeeze=False)).ravel()
    (xl, xs_scale), (yl, ys_scale) = _axis_label(x_axis), _axis_label(y_axis)
    for ax, arch in zip(axes, archs, strict=False):
        g = grids[arch]
        fin = g[np.isfinite(g)]
        lo, hi = (float(fin.min()), float(fin.max())) if fin.size else (0.0, 1.0)
        norm = Normalize(vmin=lo, vmax=hi if hi > lo else lo + 1e-9)
        mesh = ax.pcolormesh(np.arange(len(xs) + 1), np.arange(len(ys) + 1), g, norm=norm, cmap="viridis")
        for (i, j), v in np.ndenumerate(g):
            if np.isfinite(v):
                dark = norm(v) < 0.6  # white text on viridis' dark end
                ax.text(j + 0.5, i + 0.5, f"{v:.3g}", ha="center", va="center", fontsize=7,
                        color="white" if dark else "black")
        ax.set_xticks(np.arange(len(xs)) + 0.5, [f"{v * xs_scale:g}" for v in xs])
        ax.set_yticks(np.arange(len(ys)) + 0.5, [f"{v * ys_scale:g}" for v in ys])
        ax.set_title(arch, fontsize=9)
        ax.set_xlabel(xl, fontsize=8)
        ax.set_ylabel(yl, fontsize=8)
        ax.tick_params(labelsize=7)
        bar = fig.colorbar(mesh, ax=ax, shrink=0.9, pad=0.02)
        bar.set_label("mean |y - y'| (mm)", fontsize=7)
        bar.ax.tick_params(labelsize=6)
        bar.ax.yaxis.set_major_formatter(_plain())
    for ax in axes[len(archs):]:
        ax.set_visible(False)
    fig.suptitle(f"{title} (mm; a colour scale per architecture)", fontsize=11)
    path = Path(path)
    fig.savefig(path, dpi=DPI)
    return path


def _plain():
    from matplotlib.ticker import FormatStrFormatter

    return FormatStrFormatter("%g")


def _unit(name: str) -> str:
    """The unit an axis value is shown in, as a suffix (" ms", " %")."""
    label = _axis_label(name)[0]
    return f" {label[label.index('(') + 1:-1]}" if "(" in label else ""


def _plain_log_ticks(axis) -> None:
    """Log-scale ticks written as plain numbers (6, 8, 10 rather than 6x10^0)."""
    axis.set_major_formatter(_plain())
    axis.set_minor_formatter(_plain())


__all__ = ["DPI", "OFF_SCALE", "plot_curve", "plot_heatmaps"]
