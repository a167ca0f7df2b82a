"""PNG figures like the paper's Fig. 5 (outputs) and Fig. 6 (errors with the 2 % band).

Every figure has one panel per architecture (one run: :func:`plot_outputs`, :func:`plot_errors`) or one panel
per run (several runs, e.g. the logs given to ``twinsync report``: :func:`plot_runs_outputs`,
:func:`plot_runs_errors`); panels share the time axis but not the y-axis, so a diverging twin (architecture
I: errors of metres) cannot squash the others. Inside a panel the y-range covers the plant's own range
(truth, setpoint, beam end; the error band) plus at most one plant span more: a twin that leaves it is
clipped and the panel says where it went ("off scale after ...").

Fig. 5 panel: setpoint (dashed), measured y (light), true y, twin y', beyond the beam end (y > L, shaded) and the
settling
time (paper definition; "never settles" if None). Fig. 6 panel: e = y - y' against the true position, the
+-2 % |y| band (shaded) and the settling times (paper definition, and the robust 1 s moving-RMS variant).

Functions are pure: numpy arrays in, a PNG path out (``*_figure`` build the matplotlib Figure without
saving, for tests or further editing). matplotlib is imported lazily and no pyplot state is used.

File names (:func:`figure_paths`, :func:`figure_stem`): ``fig5_outputs_<stem>.png`` and
``fig6_errors_<stem>.png`` in the output directory, the stem a name (the configuration's) and a short hash of
what the figures show, so a rerun of the same configuration replaces its own figures and no other's.
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from twinsync.scoring.metrics import SYNC_BAND
from twinsync.twins.names import paper_numeral

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

#: Beam length L of the default plant (m), ``BallBeamParams().L``: the "beam end" line is drawn at r = L.
DEFAULT_BEAM_LENGTH_M = 1.0
PANEL_WIDTH_IN = 10.0
PANEL_HEIGHT_IN = 2.6
HEADER_HEIGHT_IN = 0.7  # suptitle and the time label
DPI = 120

_TWIN_COLORS = ("C0", "C1", "C2", "C5", "C6", "C8", "C9")  # C3 beam end, C4 settling markers
_BEAM_COLOR = "C3"
_SETTLE_COLOR = "C4"


class _NotGiven:
    """Marker for "no settling time known" (None means "never settles")."""

    _instance: _NotGiven | None = None

    def __new__(cls) -> _NotGiven:
        if cls._instance is None:
            cls._instance = super().__new__(cls)
        return cls._instance

    def __repr__(self) -> str:
        return "NOT_GIVEN"

    def __bool__(self) -> bool:
        return False


#: Default of the settling fields of :class:`RunSeries`: no marker at all (None would say "never settles").
NOT_GIVEN: Any = _NotGiven()


# ---------------------------------------------------------------------------------------------- labels, names


def _num(x: float) -> str:
    """Compact number for titles and file names: 40, 2.5, 0.125 (no float noise such as 2.5000000000000004)."""
    return f"{round(float(x), 6):g}"


@dataclass(frozen=True)
class RunLabel:
    """A run's configuration, for figure titles and file names; every field optional.

    ``seed``; ``delay_s`` uplink delay (s); ``loss`` uplink loss probability (0..1); ``scenario`` name or
    TOML path; ``archs`` architectures of the run (canonical names or numerals); ``extra`` free text appended
    to the title and part of the hash (e.g. ``"clock lockstep"``).
    """

    seed: int | None = None
    delay_s: float | None = None
    loss: float | None = None
    scenario: str | None = None
    archs: tuple[str, ...] = ()
    extra: str = ""

    @classmethod
    def from_result(cls, result: Mapping[str, Any], extra: str = "") -> RunLabel:
        """From a result object of ``twinsync experiment --json`` / ``twinsync report`` (one run)."""
        return cls(seed=result.get("seed"), delay_s=result.get("delay_s"), loss=result.get("loss"),
                   scenario=result.get("scenario"), archs=tuple(result.get("architectures", {})), extra=extra)

    def title(self) -> str:
        """``seed 0 · delay 40 ms · loss 2.5 % · scenario paper`` (fields that are None are left out)."""
        parts = []
        if self.seed is not None:
            parts.append(f"seed {self.seed}")
        if self.delay_s is not None:
            parts.append(f"delay {_num(self.delay_s * 1000)} ms")
        if self.loss is not None:
            parts.append(f"loss {_num(self.loss * 100)} %")
        if self.scenario is not None:
            parts.append(f"scenario {self.scenario}")
        if self.extra:
            parts.append(self.extra)
        return " · ".join(parts)

    def __str__(self) -> str:
        return self.title()

    def key(self) -> str:
        """8 hex digits of a SHA-1 of all fields (as JSON): tells apart configurations whose readable stem
        agrees (a rounded loss, two scenario files with the same name, another ``extra``)."""
        blob = json.dumps([self.seed, self.delay_s, self.loss, self.scenario, list(self.archs), self.extra])
        return hashlib.sha1(blob.encode()).hexdigest()[:8]

    def stem(self) -> str:
        """File-name stem from the configuration: ``seed0_delay40ms_loss2.5pct_paper_I-II-III_<key>``.

        Only ``[A-Za-z0-9._-]``; a scenario given as a path contributes its file stem; fields that are None
        are left out; the hash :meth:`key` always ends it.
        """
        parts = []
        if self.seed is not None:
            parts.append(f"seed{self.seed}")
        if self.delay_s is not None:
            parts.append(f"delay{_num(self.delay_s * 1000)}ms")
        if self.loss is not None:
            parts.append(f"loss{_num(self.loss * 100)}pct")
        if self.scenario:
            parts.append(Path(self.scenario).stem)
        if self.archs:
            parts.append("-".join(paper_numeral(a) or a for a in self.archs))
        parts.append(self.key())
        return _safe("_".join(parts))


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "-", name).strip("-.") or "run"


class FigurePaths(NamedTuple):
    outputs: Path  # Fig. 5 style
    errors: Path  # Fig. 6 style


def figure_paths(outdir: str | Path, stem: str | RunLabel = "") -> FigurePaths:
    """``outdir/fig5_outputs_<stem>.png`` and ``outdir/fig6_errors_<stem>.png`` (no ``_<stem>`` if the stem
    is empty); a :class:`RunLabel` stands for its :meth:`RunLabel.stem`. Creates nothing."""
    s = stem.stem() if isinstance(stem, RunLabel) else _safe(stem) if stem else ""
    tail = f"_{s}" if s else ""
    outdir = Path(outdir)
    return FigurePaths(outdir / f"fig5_outputs{tail}.png", outdir / f"fig6_errors{tail}.png")


def figure_stem(name: str, *identity: Any) -> str:
    """A short file-name stem: ``name`` (e.g. the configuration's file stem) and 8 hex digits of a SHA-1 of
    ``identity`` (what makes the figures these: the configuration's digest and architectures, the logs): the same
    figures are always the same files, so a rerun replaces its own and never another's."""
    key = hashlib.sha1(json.dumps(identity, default=str).encode()).hexdigest()[:8]
    return f"{_safe(name)}-{key}"


# --------------------------------------------------------------------------------------------------- the data


@dataclass(frozen=True)
class RunSeries:
    """One panel's data: a label, sample times (s), true position (m) and twin output y' (m); optional the
    setpoint (m), the measured position (m), the settling times (s; None = never settles, :data:`NOT_GIVEN` =
    no marker) and the beam length L (m; None = the figure's ``beam_length``)."""

    label: str
    t: np.ndarray
    y_true: np.ndarray
    y_twin: np.ndarray
    setpoint: np.ndarray | None = None
    y_measured: np.ndarray | None = None
    settling_time_s: float | None = NOT_GIVEN
    settling_time_robust_s: float | None = NOT_GIVEN
    beam_length: float | None = None


def arch_title(arch: str) -> str:
    """Panel title of an architecture: ``Architecture II · kalman`` (the name alone if the paper has no numeral for
    it)."""
    numeral = paper_numeral(arch)
    return f"Architecture {numeral} · {arch}" if numeral is not None else arch


def twin_series(t: np.ndarray, y_true: np.ndarray, twins: Mapping[str, np.ndarray], *,
                setpoint: np.ndarray | None = None, y_measured: np.ndarray | None = None,
                settling: Mapping[str, float | None] | None = None,
                settling_robust: Mapping[str, float | None] | None = None) -> list[RunSeries]:
    """One run's architectures as panels (what :func:`plot_outputs` and :func:`plot_errors` draw): one
    :class:`RunSeries` per ``twins`` entry, titled by :func:`arch_title`; an architecture missing from
    ``settling``/``settling_robust`` gets no marker there."""
    settling = settling or {}
    settling_robust = settling_robust or {}
    return [RunSeries(arch_title(a), t, y_true, y, setpoint=setpoint, y_measured=y_measured,
                      settling_time_s=settling.get(a, NOT_GIVEN),
                      settling_time_robust_s=settling_robust.get(a, NOT_GIVEN)) for a, y in twins.items()]


# ---------------------------------------------------------------------------------------------- public plots


def plot_outputs(path: str | Path, t: np.ndarray, y_true: np.ndarray, twins: Mapping[str, np.ndarray],
                 title: str | RunLabel = "Plant and twin outputs", *, setpoint: np.ndarray | None = None,
                 y_measured: np.ndarray | None = None, settling: Mapping[str, float | None] | None = None,
                 beam_length: float | None = DEFAULT_BEAM_LENGTH_M) -> Path:
    """Fig. 5 of one run: a panel per architecture with setpoint, measured y, true y, twin y' (m), beam end
    and settling time, over time (s). See :func:`outputs_figure` for the title."""
    series = twin_series(t, y_true, twins, setpoint=setpoint, y_measured=y_measured, settling=settling)
    return _save(outputs_figure(series, title, beam_length=beam_length), path)


def plot_errors(path: str | Path, t: np.ndarray, y_true: np.ndarray, twins: Mapping[str, np.ndarray],
                title: str | RunLabel = "Synchronization error y - y' (vs true position)", *,
                settling: Mapping[str, float | None] | None = None,
                settling_robust: Mapping[str, float | None] | None = None, band: float = SYNC_BAND) -> Path:
    """Fig. 6 of one run: a panel per architecture with e = y - y' (m, true y), the +-band*|y| region and the
    settling times (paper definition and robust), over time (s)."""
    series = twin_series(t, y_true, twins, settling=settling, settling_robust=settling_robust)
    return _save(errors_figure(series, title, band=band), path)


def plot_runs_outputs(path: str | Path, runs: Sequence[RunSeries], title: str | RunLabel = "Plant and twin outputs",
                      ylim_pad: float | None = None, *, beam_length: float | None = DEFAULT_BEAM_LENGTH_M,
                      overlay: bool = False) -> Path:
    """Fig. 5 across runs: one panel per run (or all on one axes with ``overlay=True``)."""
    return _save(outputs_figure(runs, title, ylim_pad=ylim_pad, beam_length=beam_length, overlay=overlay), path)


def plot_runs_errors(path: str | Path, runs: Sequence[RunSeries],
                     title: str | RunLabel = "Synchronization error y - y' (vs true position)",
                     band: float = SYNC_BAND, *, overlay: bool = False) -> Path:
    """Fig. 6 across runs: one panel per run (or all on one axes with ``overlay=True``)."""
    return _save(errors_figure(runs, title, band=band, overlay=overlay), path)


def outputs_figure(runs: Sequence[RunSeries], title: str | RunLabel = "Plant and twin outputs", *,
                   ylim_pad: float | None = None, beam_length: float | None = DEFAULT_BEAM_LENGTH_M,
                   overlay: bool = False) -> Figure:
    """The Fig. 5 figure (not saved): one axes per run, in order, sharing the time axis.

    ``title``: a string is used as it is; a :class:`RunLabel` gives "Plant and twin outputs" over its
    :meth:`RunLabel.title`. ``ylim_pad``: how far (m) beyond the plant's range (truth, setpoint, beam end) a
    twin is still shown; default one plant span. ``beam_length``: L (m) for runs without their own, None for
    no beam-end line. ``overlay``: every run on one axes (each distinct truth once) instead of panels.
    """
    runs = _check(runs)
    fig, axes = _figure(1 if overlay else len(runs), _title("Plant and twin outputs", title))
    if overlay:
        _overlay_outputs(axes[0], runs, ylim_pad, beam_length)
    else:
        for i, (ax, r) in enumerate(zip(axes, runs, strict=True)):
            _outputs_panel(ax, r, _TWIN_COLORS[i % len(_TWIN_COLORS)], ylim_pad, beam_length)
    _finish(axes, "ball position y (m)")
    return fig


def errors_figure(runs: Sequence[RunSeries], title: str | RunLabel = "Synchronization error y - y' (vs true position)",
                  *, band: float = SYNC_BAND, overlay: bool = False) -> Figure:
    """The Fig. 6 figure (not saved): one axes per run, in order, sharing the time axis; e = y_true - y_twin,
    the +-``band``*|y_true| region shaded. ``title`` as in :func:`outputs_figure`."""
    runs = _check(runs)
    fig, axes = _figure(1 if overlay else len(runs), _title("Synchronization error y - y' (vs true position)", title))
    if overlay:
        _overlay_errors(axes[0], runs, band)
    else:
        for i, (ax, r) in enumerate(zip(axes, runs, strict=True)):
            _errors_panel(ax, r, _TWIN_COLORS[i % len(_TWIN_COLORS)], band)
    _finish(axes, "error e = y - y' (m)")
    return fig


# ------------------------------------------------------------------------------------------------- internals


def _check(runs: Sequence[RunSeries]) -> list[RunSeries]:
    runs = list(runs)
    if not runs:
        raise ValueError("no runs to plot")
    for r in runs:
        if not len(r.t) == len(r.y_true) == len(r.y_twin):
            raise ValueError(f"run {r.label!r}: t, y_true and y_twin differ in length "
                             f"({len(r.t)}, {len(r.y_true)}, {len(r.y_twin)})")
    return runs


def _title(kind: str, title: str | RunLabel) -> str:
    if isinstance(title, RunLabel):
        sub = title.title()
        return f"{kind}\n{sub}" if sub else kind
    return title


def _figure(n: int, title: str) -> tuple[Figure, list[Axes]]:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(PANEL_WIDTH_IN, PANEL_HEIGHT_IN * n + HEADER_HEIGHT_IN), dpi=DPI, layout="constrained")
    axes = fig.subplots(n, 1, sharex=True, sharey=False, squeeze=False)[:, 0]
    fig.suptitle(title, fontsize=11)
    return fig, list(axes)


def _finish(axes: list[Axes], ylabel: str) -> None:
    for ax in axes:
        ax.set_ylabel(ylabel, fontsize=8)
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=8)
        # outside the plot area, right: the legend never hides data
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7, frameon=False, borderaxespad=0.0)
    axes[-1].set_xlabel("time t (s)", fontsize=9)


def _save(fig: Figure, path: str | Path) -> Path:
    path = Path(path)
    fig.savefig(path, dpi=DPI)
    return path


def _finite(*arrays: np.ndarray | None) -> np.ndarray:
    parts = [np.asarray(a, float).ravel() for a in arrays if a is not None]
    v = np.concatenate(parts) if parts else np.empty(0)
    return v[np.isfinite(v)]


def _fmt_s(ts: float) -> str:
    return f"{round(float(ts), 2):g} s"


def _settling_markers(ax: Axes, r: RunSeries, robust: bool) -> None:
    """Vertical line(s) at the settling time(s); "never settles" as a legend entry if None."""
    marks = [("settled", r.settling_time_s, "--")]
    if robust:
        marks.append(("settled (robust, 1 s RMS)", r.settling_time_robust_s, ":"))
    for name, ts, ls in marks:
        if ts is NOT_GIVEN:
            continue
        if ts is None:
            ax.plot([], [], " ", label="never settles" if name == "settled" else "robust (1 s RMS): never settles")
        else:
            ax.axvline(float(ts), color=_SETTLE_COLOR, ls=ls, lw=1.3, label=f"{name} {_fmt_s(ts)}")


def _limits(ax: Axes, lo: float, hi: float, shown: np.ndarray, pad: float | None,
            what: str, t: np.ndarray, y: np.ndarray, who: str = "") -> None:
    """y-limits: [lo, hi] (the plant's own range) widened to the shown data, but at most ``pad`` (default the
    span) further; a note in the panel where data leaves that range (or is not finite)."""
    span = max(hi - lo, 1e-3)
    margin = span if pad is None else max(pad, 0.0)
    vlo, vhi = lo, hi
    if shown.size:
        vlo, vhi = max(min(lo, float(shown.min())), lo - margin), min(max(hi, float(shown.max())), hi + margin)
    room = 0.06 * (vhi - vlo)
    ax.set_ylim(vlo - room, vhi + room)
    y = np.asarray(y, float)
    off = ~np.isfinite(y) | (y < vlo - room) | (y > vhi + room)
    if off.any():
        k = int(np.flatnonzero(off)[0])
        fin = np.abs(y[np.isfinite(y)])
        peak = f"\nmax |{what}| {float(fin.max()):.3g} m" if fin.size else ""
        # below the legend, right of the plot area: hides no data
        head = f"{what} off scale" + (f"\n({who})" if who else "")
        ax.text(1.01, 0.0, f"{head}\nfrom t = {_fmt_s(t[k])}{peak}", transform=ax.transAxes,
                fontsize=7, color="C3", ha="left", va="bottom",
                bbox={"boxstyle": "round,pad=0.3", "fc": "white", "ec": "C3"})


def _beam_line(ax: Axes, r: RunSeries, beam_length: float | None) -> float | None:
    L = r.beam_length if r.beam_length is not None else beam_length
    if L is not None:
        _beyond_beam(ax, L)
    return L


def _beyond_beam(ax: Axes, L: float) -> None:
    """Beyond the beam's end (y > L) shaded, not a line: a setpoint at L stays its own line."""
    ax.axhspan(L, L + 1e6, color=_BEAM_COLOR, alpha=0.08, lw=0, label=f"beyond the beam end (y > L = {_num(L)} m)")


def _outputs_panel(ax: Axes, r: RunSeries, color: str, pad: float | None, beam_length: float | None) -> None:
    if r.y_measured is not None:
        ax.plot(r.t, r.y_measured, color="0.45", lw=0.6, alpha=0.3, label="measured y")
    if r.setpoint is not None:
        ax.plot(r.t, r.setpoint, color="0.2", ls="--", lw=1.0, label="setpoint")
    ax.plot(r.t, r.y_true, color="k", lw=1.5, label="plant y (true)")
    ax.plot(r.t, r.y_twin, color=color, lw=1.3, label="twin y'")
    L = _beam_line(ax, r, beam_length)
    _settling_markers(ax, r, robust=False)
    ax.set_title(r.label, fontsize=9, loc="left")
    meas = None
    if r.y_measured is not None and _finite(r.y_measured).size:
        meas = np.percentile(_finite(r.y_measured), [0.5, 99.5])  # noise spikes do not set the range
    ref = _finite(r.y_true, r.setpoint, meas, None if L is None else np.array([L]))
    lo, hi = (float(ref.min()), float(ref.max())) if ref.size else (-1.0, 1.0)
    _limits(ax, lo, hi, _finite(r.y_twin), pad, "y'", r.t, r.y_twin)


def _errors_panel(ax: Axes, r: RunSeries, color: str, band: float) -> None:
    y = np.asarray(r.y_true, float)
    e = y - np.asarray(r.y_twin, float)
    b = band * np.abs(y)
    ax.fill_between(r.t, -b, b, color="0.6", alpha=0.35, lw=0, label=f"±{_num(band * 100)} % |y| band")
    ax.axhline(0.0, color="0.3", lw=0.6)
    ax.plot(r.t, e, color=color, lw=1.0, label="e = y - y' (true y)")
    _settling_markers(ax, r, robust=True)
    ax.set_title(r.label, fontsize=9, loc="left")
    lo, hi = _band_range(b)
    _limits(ax, lo, hi, _finite(e), _span(y), "e", r.t, e)


def _band_range(b: np.ndarray) -> tuple[float, float]:
    """An error panel always shows the band (1.5 times its widest)."""
    bmax = float(np.max(b[np.isfinite(b)])) if np.isfinite(b).any() else 0.0
    half = max(1.5 * bmax, 1e-3)
    return -half, half


def _span(*ys: np.ndarray) -> float:
    """The plant's range of motion (m): how large an error a panel still shows before clipping."""
    v = _finite(*ys)
    return max(float(v.max() - v.min()), 1e-3) if v.size else 1.0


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


def _overlay_marker(ax: Axes, r: RunSeries, color: str) -> None:
    """The paper's settling time of one run on a shared axes (its twin's colour)."""
    if r.settling_time_s is None:
        ax.plot([], [], " ", label=f"never settles, {r.label}")
    elif r.settling_time_s is not NOT_GIVEN:
        ax.axvline(float(r.settling_time_s), color=color, ls="--", lw=1.0,
                   label=f"settled {_fmt_s(r.settling_time_s)}, {r.label}")


def _overlay_outputs(ax: Axes, runs: list[RunSeries], pad: float | None, beam_length: float | None) -> None:
    groups = _truth_groups(runs)
    one = len(groups) == 1
    for i, (ref, labels) in enumerate(groups):
        suffix = "" if one else f", {', '.join(labels)}"
        if ref.setpoint is not None:
            ax.plot(ref.t, ref.setpoint, color="0.2", ls="--", lw=1.0, label=f"setpoint{suffix}")
        ax.plot(ref.t, ref.y_true, color="k" if one else f"{0.15 + 0.5 * i / len(groups):.2f}", lw=1.6,
                label=f"plant y (true){suffix}")
    for i, r in enumerate(runs):
        ax.plot(r.t, r.y_twin, color=_TWIN_COLORS[i % len(_TWIN_COLORS)], lw=1.2, label=f"twin y', {r.label}")
        _overlay_marker(ax, r, _TWIN_COLORS[i % len(_TWIN_COLORS)])
    Ls = [L for r in runs if (L := r.beam_length if r.beam_length is not None else beam_length) is not None]
    for L in sorted(set(Ls)):
        _beyond_beam(ax, L)
    ref = _finite(*(g[0].y_true for g in groups), *(g[0].setpoint for g in groups), np.array(Ls, float))
    lo, hi = (float(ref.min()), float(ref.max())) if ref.size else (-1.0, 1.0)
    worst = max(runs, key=lambda r: float(np.max(np.abs(_finite(r.y_twin)), initial=0.0)))
    _limits(ax, lo, hi, _finite(*(r.y_twin for r in runs)), pad, "y'", worst.t, worst.y_twin,
            worst.label if len(runs) > 1 else "")


def _overlay_errors(ax: Axes, runs: list[RunSeries], band: float) -> None:
    groups = _truth_groups(runs)
    one = len(groups) == 1
    bands = []
    for ref, labels in groups:
        b = band * np.abs(np.asarray(ref.y_true, float))
        bands.append(b)
        suffix = "" if one else f", {', '.join(labels)}"
        ax.fill_between(ref.t, -b, b, color="0.6", alpha=0.35 if one else 0.2, lw=0,
                        label=f"±{_num(band * 100)} % |y| band{suffix}")
    ax.axhline(0.0, color="0.3", lw=0.6)
    errs = []
    for i, r in enumerate(runs):
        e = np.asarray(r.y_true, float) - np.asarray(r.y_twin, float)
        errs.append(e)
        c = _TWIN_COLORS[i % len(_TWIN_COLORS)]
        ax.plot(r.t, e, color=c, lw=0.9, label=f"e, {r.label}")
        _overlay_marker(ax, r, c)
    lo, hi = _band_range(np.concatenate(bands))
    worst = int(np.argmax([float(np.max(np.abs(_finite(e)), initial=0.0)) for e in errs]))
    _limits(ax, lo, hi, _finite(*errs), _span(*(g[0].y_true for g in groups)), "e", runs[worst].t, errs[worst],
            runs[worst].label if len(runs) > 1 else "")


__all__ = ["DEFAULT_BEAM_LENGTH_M", "DPI", "FigurePaths", "HEADER_HEIGHT_IN", "NOT_GIVEN",
           "PANEL_HEIGHT_IN", "PANEL_WIDTH_IN", "RunLabel", "RunSeries", "arch_title", "errors_figure", "figure_paths",
           "figure_stem", "outputs_figure", "plot_errors", "plot_outputs", "plot_runs_errors", "plot_runs_outputs",
           "twin_series"]
