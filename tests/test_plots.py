"""Figures (twinsync.report.plots): readable PNGs, one panel per architecture/run, the band and the beam end, per-panel
y-limits (a diverging twin squashes nobody else), settling markers, and file names that never overwrite."""

from __future__ import annotations

import re

import numpy as np
import pytest

from twinsync.report import plots as P

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
ARCHS = ("controller-copy", "kalman", "pid-tracking")


@pytest.fixture(scope="module")
def run():
    """A synthetic paper-like run: step to 1 m, ramp after 25 s; twins I (diverges to metres), II, III."""
    rng = np.random.default_rng(0)
    t = np.arange(0.0, 50.0, 0.01)
    setpoint = 1.0 + 0.01 * np.clip(t - 25.0, 0.0, None)
    y_true = setpoint * (1.0 - np.exp(-t / 2.0))
    y_meas = y_true + rng.normal(0.0, 0.03, t.size)
    twins = {
        "controller-copy": y_true - 0.002 * np.expm1(t / 4.0),  # -> about -550 m at 50 s
        "kalman": y_true + 0.3 * np.exp(-t / 3.0) + rng.normal(0.0, 0.003, t.size),
        "pid-tracking": y_true + 0.05 * np.exp(-t / 1.0),
    }
    settling = {"controller-copy": None, "kalman": 11.22, "pid-tracking": 1.77}
    robust = {"controller-copy": None, "kalman": 9.5, "pid-tracking": 1.2}
    return {"t": t, "y_true": y_true, "y_meas": y_meas, "setpoint": setpoint, "twins": twins,
            "settling": settling, "robust": robust}


def series(run, twins=None):
    return P.twin_series(run["t"], run["y_true"], twins or run["twins"], setpoint=run["setpoint"],
                         y_measured=run["y_meas"], settling=run["settling"], settling_robust=run["robust"])


def labels(ax) -> list[str]:
    return [h.get_label() for h in ax.get_legend().legend_handles] if ax.get_legend() else []


def legend_texts(ax) -> list[str]:
    return [t.get_text() for t in ax.get_legend().get_texts()]


def assert_png(path, min_bytes=20_000):
    assert path.read_bytes()[:8] == PNG_MAGIC
    assert path.stat().st_size > min_bytes
    import matplotlib.image

    img = matplotlib.image.imread(path)
    assert img.ndim == 3 and img.shape[0] > 300 and img.shape[1] > 1000  # 10 in wide at 120 dpi


def test_plot_outputs_and_errors_write_png(tmp_path, run):
    label = P.RunLabel(seed=0, delay_s=0.04, loss=0.025, scenario="paper", archs=ARCHS)
    f5 = P.plot_outputs(tmp_path / "f5.png", run["t"], run["y_true"], run["twins"], label,
                        setpoint=run["setpoint"], y_measured=run["y_meas"], settling=run["settling"])
    f6 = P.plot_errors(tmp_path / "f6.png", run["t"], run["y_true"], run["twins"], label,
                       settling=run["settling"], settling_robust=run["robust"])
    for f in (f5, f6):
        assert_png(f)
    import matplotlib.image

    h = matplotlib.image.imread(f5).shape[0]
    assert h == pytest.approx((3 * P.PANEL_HEIGHT_IN + P.HEADER_HEIGHT_IN) * P.DPI, abs=2)


def test_old_call_signatures_still_work(tmp_path, run):
    """The call sites before the redesign: positional arrays and an optional string title."""
    assert_png(P.plot_outputs(tmp_path / "a.png", run["t"], run["y_true"], run["twins"]))
    assert_png(P.plot_errors(tmp_path / "b.png", run["t"], run["y_true"], run["twins"], "my title"))
    rs = [P.RunSeries("x", run["t"], run["y_true"], run["twins"]["kalman"])]
    assert_png(P.plot_runs_outputs(tmp_path / "c.png", rs, title="t"))
    assert_png(P.plot_runs_errors(tmp_path / "d.png", rs, title="t"))


def test_plot_runs_write_png_per_run_and_overlay(tmp_path, run):
    rs = [P.RunSeries(f"run{i} {a}", run["t"], run["y_true"] * (1 + 0.1 * i), run["twins"][a] * (1 + 0.1 * i),
                      setpoint=run["setpoint"], settling_time_s=run["settling"][a])
          for i, a in enumerate(ARCHS)]
    for overlay in (False, True):
        assert_png(P.plot_runs_outputs(tmp_path / f"o{overlay}.png", rs, overlay=overlay))
        assert_png(P.plot_runs_errors(tmp_path / f"e{overlay}.png", rs, overlay=overlay))
    assert len(P.outputs_figure(rs).axes) == 3
    assert len(P.outputs_figure(rs, overlay=True).axes) == 1
    assert len(P.errors_figure(rs, overlay=True).axes) == 1


def test_one_axes_per_architecture_shared_time(run):
    for fig in (P.outputs_figure(series(run)), P.errors_figure(series(run))):
        axes = fig.axes
        assert len(axes) == 3
        assert [ax.get_title(loc="left") for ax in axes] == [
            "Architecture I · controller-copy", "Architecture II · kalman", "Architecture III · pid-tracking"]
        assert all(ax.get_xlim() == axes[0].get_xlim() for ax in axes)  # sharex
        assert axes[-1].get_xlabel() == "time t (s)"
        assert all("(m)" in ax.get_ylabel() for ax in axes)
        assert all(ax.get_legend() is not None for ax in axes)
    two = P.outputs_figure(series(run, {a: run["twins"][a] for a in ARCHS[1:]}))
    assert len(two.axes) == 2


def test_outputs_panel_has_setpoint_measured_beam_end_and_settling(run):
    fig = P.outputs_figure(series(run), P.RunLabel(seed=0, delay_s=0.04, loss=0.025, scenario="paper"))
    assert fig.get_suptitle() == "Plant and twin outputs\nseed 0 · delay 40 ms · loss 2.5 % · scenario paper"
    cc, kalman, pid = fig.axes
    for ax in fig.axes:
        lb = legend_texts(ax)
        assert {"setpoint", "measured y", "plant y (true)", "twin y'", "beyond the beam end (y > L = 1 m)"} <= set(lb)
        lines = {ln.get_label(): ln for ln in ax.get_lines()}
        assert lines["setpoint"].get_linestyle() == "--"
        assert lines["measured y"].get_alpha() <= 0.3
        assert not any("beam" in name for name in lines)  # a shaded region, not a line over a setpoint at L
        beam = next(p for p in ax.patches if p.get_label().startswith("beyond the beam end"))
        assert beam.get_y() == 1.0  # from y = L up
        assert ax.get_ylabel() == "ball position y (m)"  # one notation: y, as the legend
    assert "settled 11.22 s" in legend_texts(kalman)
    assert "settled 1.77 s" in legend_texts(pid)
    assert "never settles" in legend_texts(cc)
    marker = next(ln for ln in kalman.get_lines() if ln.get_label() == "settled 11.22 s")
    assert list(marker.get_xdata()) == [11.22, 11.22]  # vertical


def test_beam_length_per_run_or_none(run):
    r = P.RunSeries("x", run["t"], run["y_true"], run["twins"]["kalman"], beam_length=1.2)
    ax = P.outputs_figure([r]).axes[0]
    assert "beyond the beam end (y > L = 1.2 m)" in legend_texts(ax)
    r = P.RunSeries("x", run["t"], run["y_true"], run["twins"]["kalman"])
    ax = P.outputs_figure([r], beam_length=None).axes[0]
    assert not any("beam end" in s for s in legend_texts(ax))


def test_no_settling_given_means_no_marker(run):
    fig = P.errors_figure(P.twin_series(run["t"], run["y_true"], run["twins"]))
    for ax in fig.axes:
        assert not any("settle" in s for s in legend_texts(ax))


def test_errors_panel_band_and_both_settling_markers(run):
    fig = P.errors_figure(series(run))
    cc, kalman, pid = fig.axes
    for ax in fig.axes:
        bands = [c for c in ax.collections if c.get_label() == "±2 % |y| band"]
        assert len(bands) == 1
        # the shaded region spans -2 %|y| .. +2 %|y|: at the end |y| ~ 1.25 m
        verts = bands[0].get_paths()[0].vertices
        assert verts[:, 1].max() == pytest.approx(0.02 * np.abs(run["y_true"]).max(), rel=1e-6)
        assert verts[:, 1].min() == pytest.approx(-0.02 * np.abs(run["y_true"]).max(), rel=1e-6)
        lo, hi = ax.get_ylim()
        assert lo < -0.02 * 1.25 and hi > 0.02 * 1.25  # the band is always in view
        assert "e = y - y' (true y)" in legend_texts(ax)
    assert {"settled 11.22 s", "settled (robust, 1 s RMS) 9.5 s"} <= set(legend_texts(kalman))
    assert {"never settles", "robust (1 s RMS): never settles"} <= set(legend_texts(cc))
    e = next(ln for ln in kalman.get_lines() if ln.get_label() == "e = y - y' (true y)")
    np.testing.assert_allclose(e.get_ydata(), run["y_true"] - run["twins"]["kalman"])


def test_band_fraction_is_a_parameter(run):
    ax = P.errors_figure(series(run)[1:2], band=0.05).axes[0]
    assert "±5 % |y| band" in legend_texts(ax)


@pytest.mark.parametrize("build", [P.outputs_figure, P.errors_figure])
def test_divergent_twin_does_not_change_other_panels_ylim(run, build):
    calm = {a: run["twins"][a] for a in ("kalman", "pid-tracking")}
    wild = dict(run["twins"], **{"controller-copy": run["twins"]["controller-copy"] * 1e3})  # kilometres
    without = build(series(run, calm)).axes
    with_cc = build(series(run, wild)).axes
    assert [ax.get_ylim() for ax in with_cc[1:]] == [ax.get_ylim() for ax in without]
    # the divergent panel itself stays readable: clipped near the plant's range, with a note
    lo, hi = with_cc[0].get_ylim()
    assert hi - lo < 10.0
    notes = [t.get_text() for t in with_cc[0].texts]
    assert any("off scale" in n for n in notes)
    assert not any("off scale" in t.get_text() for ax in with_cc[1:] for t in ax.texts)


def test_small_errors_use_their_own_range(run):
    """A well-synchronized twin's error panel is scaled to its error (and band), not to metres."""
    ax = P.errors_figure(series(run)).axes[2]
    lo, hi = ax.get_ylim()
    assert hi < 0.2 and lo > -0.2


def test_non_finite_twin_output(tmp_path, run):
    bad = run["twins"]["kalman"].copy()
    bad[3000:] = np.inf
    bad[2000:2100] = np.nan
    r = P.RunSeries("bad", run["t"], run["y_true"], bad, settling_time_s=None)
    for build in (P.outputs_figure, P.errors_figure):
        ax = build([r]).axes[0]
        lo, hi = ax.get_ylim()
        assert np.isfinite([lo, hi]).all()
        assert any("off scale from t = 20 s" in t.get_text().replace("\n", " ") for t in ax.texts)
    assert_png(P.plot_runs_errors(tmp_path / "bad.png", [r]))


def test_empty_and_mismatched_input(run):
    with pytest.raises(ValueError, match="no runs"):
        P.outputs_figure([])
    with pytest.raises(ValueError, match="differ in length"):
        P.errors_figure([P.RunSeries("x", run["t"], run["y_true"], run["y_true"][:-1])])


def test_run_label_title_and_stem():
    lb = P.RunLabel(seed=3, delay_s=0.040, loss=0.025, scenario="scenarios/step.toml", archs=ARCHS)
    assert lb.title() == "seed 3 · delay 40 ms · loss 2.5 % · scenario scenarios/step.toml"
    assert str(lb) == lb.title()
    assert lb.stem() == f"seed3_delay40ms_loss2.5pct_step_I-II-III_{lb.key()}"
    assert len(lb.key()) == 8
    assert P.RunLabel(seed=3).title() == "seed 3"
    # the hash separates configurations that the readable part does not
    assert lb.stem() != P.RunLabel(seed=3, delay_s=0.040, loss=0.025, scenario="other/step.toml", archs=ARCHS).stem()
    assert lb.stem() == P.RunLabel(seed=3, delay_s=0.040, loss=0.025, scenario="scenarios/step.toml",
                                   archs=ARCHS).stem()  # deterministic
    res = {"seed": 0, "delay_s": 0.04, "loss": 0.025, "scenario": "paper", "architectures": {"kalman": {}}}
    assert P.RunLabel.from_result(res).title() == "seed 0 · delay 40 ms · loss 2.5 % · scenario paper"
    assert P.RunLabel.from_result(res).archs == ("kalman",)
    assert P.figure_paths("d", lb).outputs.name == f"fig5_outputs_{lb.stem()}.png"


def test_figure_paths_names():
    p = P.figure_paths("out", "seed0")
    assert (p.outputs.as_posix(), p.errors.as_posix()) == ("out/fig5_outputs_seed0.png", "out/fig6_errors_seed0.png")
    assert P.figure_paths("out").outputs.name == "fig5_outputs.png"  # `twinsync report`'s names
    assert P.figure_paths("out", "a b/c").errors.name == "fig6_errors_a-b-c.png"  # file-safe


def test_figure_stem_is_short_and_the_same_for_the_same_figures():
    a = P.figure_stem("beam-2m", "digest0", ["kalman"])
    assert re.fullmatch(r"beam-2m-[0-9a-f]{8}", a) and a == P.figure_stem("beam-2m", "digest0", ["kalman"])
    assert a != P.figure_stem("beam-2m", "digest1", ["kalman"]) != P.figure_stem("beam-2m", "digest0", ["ukf"])
    assert len(P.figure_paths("out", a).outputs.name) < 40
