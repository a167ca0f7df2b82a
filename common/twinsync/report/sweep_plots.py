"""PNG figures of a sweep (twinsync.studies.sweep): each architecture's mean |e| against one axis (the others held at
the base configuration's nearest grid point), the spread over seeds shaded; and one heat map per architecture
over two axes. Pure: summary rows in, PNG paths out; matplotlib imported lazily, no pyplot state."""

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
    """One panel per architecture: mean |e| (mm, log colour scale shared by the panels) over two axes."""
    from matplotlib.colors import LogNorm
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
    finite = np.concatenate([g[np.isfinite(g)] for g in grids.values()]) if grids else np.array([])
    norm = LogNorm(vmin=max(float(finite.min()), 1e-6), vmax=max(float(finite.max()), 1e-6)) if finite.size else None
    cols = min(3, len(archs))
    rows = -(-len(archs) // cols)
    fig = Figure(figsize=(4.2 * cols, 3.4 * rows + 0.5), dpi=DPI, layout="constrained")
    axes = np.atleast_1d(fig.subplots(rows, cols, squeeze=False)).ravel()
    (xl, xs_scale), (yl, ys_scale) = _axis_label(x_axis), _axis_label(y_axis)
    mesh = None
    for ax, arch in zip(axes, archs, strict=False):
        mesh = ax.pcolormesh(_edges(np.array(xs) * xs_scale), _edges(np.array(ys) * ys_scale), grids[arch],
                             norm=norm, cmap="viridis", shading="flat")
        ax.set_title(arch, fontsize=9)
        ax.set_xlabel(xl, fontsize=8)
        ax.set_ylabel(yl, fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in axes[len(archs):]:
        ax.set_visible(False)
    if mesh is not None:
        bar = fig.colorbar(mesh, ax=list(axes[:len(archs)]), label="mean |y - y'| (mm)", shrink=0.9)
        _plain_log_ticks(bar.ax.yaxis)
    fig.suptitle(title, fontsize=11)
    path = Path(path)
    fig.savefig(path, dpi=DPI)
    return path


def _unit(name: str) -> str:
    """The unit an axis value is shown in, as a suffix (" ms", " %")."""
    label = _axis_label(name)[0]
    return f" {label[label.index('(') + 1:-1]}" if "(" in label else ""


def _plain_log_ticks(axis) -> None:
    """Log-scale ticks written as plain numbers (6, 8, 10 rather than 6x10^0)."""
    from matplotlib.ticker import FormatStrFormatter

    axis.set_major_formatter(FormatStrFormatter("%g"))
    axis.set_minor_formatter(FormatStrFormatter("%g"))


def _edges(centres: np.ndarray) -> np.ndarray:
    """Cell edges around grid values (half-way between neighbours; one value: +-0.5)."""
    if len(centres) == 1:
        return np.array([centres[0] - 0.5, centres[0] + 0.5])
    mid = (centres[1:] + centres[:-1]) / 2
    return np.concatenate([[centres[0] - (mid[0] - centres[0])], mid, [centres[-1] + (centres[-1] - mid[-1])]])


__all__ = ["DPI", "OFF_SCALE", "plot_curve", "plot_heatmaps"]
