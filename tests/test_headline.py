"""The headline that cannot flatter (twinsync.scoring.headline): the best FIXED architecture's steady ratio against
the steady bound (c), its 95 % t-interval over seeds, the whole-run ratio; the JSON keys and the table's blocks."""

import json
import math

import msgspec
import pytest

from tests.system import twinsync
from twinsync.report.table import format_table
from twinsync.scoring.headline import headline, t_interval95
from twinsync.scoring.metrics import SETTLE_WINDOW_S, score
from twinsync.scoring.result import RunResult, SeedsResult

KEYS = ["best_fixed_arch", "ratio_steady", "ratio_steady_ci95", "ratio_run", "settle_window_s"]


def _run(steady: dict[str, float], whole: dict[str, float], bound_steady: float, bound_run: float) -> dict:
    """A run's result (JSON form) with the given steady and whole-run mean |e| (m) and bounds (m)."""
    return {"architectures": {a: {"mean_abs_error_true": whole[a], "mean_abs_error_true_steady": s}
                              for a, s in steady.items()},
            "bound": {"with_loss_mean_abs": bound_steady, "run_mean_abs": bound_run}}


def test_the_best_fixed_architecture_and_its_interval_by_hand():
    # steady ratios (bound 0.005 m): a 1.0, 1.2, 1.1 (mean 1.1); b 0.9, 1.5, 1.2 (mean 1.2). A per-seed pick takes b
    # in seed 0; the fixed one is a.
    a, b = [1.0, 1.2, 1.1], [0.9, 1.5, 1.2]
    runs = [_run({"a": 0.005 * ra, "b": 0.005 * rb}, {"a": 0.0055 * ra, "b": 0.0055 * rb}, 0.005, 0.0055)
            for ra, rb in zip(a, b, strict=True)]
    h = headline(runs)
    assert h.best_fixed_arch == "a" and h.seeds == 3 and h.settle_window_s == SETTLE_WINDOW_S == 5.0
    assert h.ratio_steady == pytest.approx(1.1) and h.ratio_run == pytest.approx(1.1)
    assert h.ratio_steady_by_arch == pytest.approx({"a": 1.1, "b": 1.2})
    assert h.mean_abs_steady == pytest.approx(0.0055) and h.bound_steady == pytest.approx(0.005)
    # by hand: sd 0.1, t(0.975, 2) = 4.302653, half width 4.302653 * 0.1 / sqrt(3) = 0.248414
    lo, hi = h.ratio_steady_ci95
    assert lo == pytest.approx(1.1 - 0.248414, abs=1e-6) and hi == pytest.approx(1.1 + 0.248414, abs=1e-6)
    assert t_interval95([2.0, 4.0]) == pytest.approx((3.0 - 12.706205, 3.0 + 12.706205))


def test_one_run_has_no_interval_and_a_run_shorter_than_the_window_no_headline():
    h = headline([_run({"a": 0.006, "b": 0.007}, {"a": 0.0063, "b": 0.0068}, 0.005, 0.006)])
    assert h.best_fixed_arch == "a" and h.ratio_steady_ci95 is None and h.seeds == 1
    assert h.ratio_steady == pytest.approx(1.2) and h.ratio_run == pytest.approx(1.05)
    assert headline([{"architectures": {"a": {"mean_abs_error_true": 0.1, "mean_abs_error_true_steady": None}},
                      "bound": {"with_loss_mean_abs": 0.005}}]) is None
    # the steady mean leaves out t < 5 s exactly
    t = [k * 0.01 for k in range(1000)]
    m = score(t, [1.0] * 1000, [1.0] * 1000, [0.0 if k < 500 else 0.99 for k in range(1000)])
    assert m.mean_abs_error_true_steady == pytest.approx(0.01) and m.mean_abs_error_true == pytest.approx(0.505)


def _arch(mean: float, steady: float, settle: float, robust: float) -> dict:
    return {"mean_abs_error_true": mean, "mean_abs_error_measured": 0.026, "rms_error_true": mean * 1.25,
            "max_abs_error_after_25s_true": 0.02, "settling_time_s": settle, "settling_time_robust_s": robust,
            "mean_abs_error_true_steady": steady}


def test_the_table_says_the_headline_and_how_it_compares_with_the_paper():
    archs = {"kalman": _arch(0.0060, 0.0055, 30.0, 3.0), "pid-tracking": _arch(0.0075, 0.0070, 40.0, 6.0)}
    bound = {"delay_s": 0.04, "loss": 0.025, "with_loss_mean_abs": 0.005, "run_mean_abs": 0.0054,
             "run_mean_abs_measured": 0.0258, "true_mean_abs_predicted": 0.0052, "mean_abs_predicted": 0.0052,
             "identified_actual_mean_abs": 0.0053, "run_settle_s": 1.4}
    result = {"architectures": archs, "bound": bound}
    result["headline"] = json.loads(msgspec.json.encode(headline([result])))
    text = format_table(result)
    assert ("headline: best fixed architecture kalman, steady (t >= 5 s) 0.0055 m against the steady bound (c) "
            "0.0050 m: 1.100 x (one run: no interval); whole run 1.111 x (c) over the run") in text
    assert "after the 5 s window, so their steady figures hold some transient: pid-tracking 6.00 s" in text
    assert "compared with the paper (the paper's link):" in text
    assert "are nearest our settle robust" in text  # |log(3/11.22)| + |log(6/1.77)| < |log(30/11.22)| + |log(40/1.77)|
    assert "here II kalman 0.0060 < III pid-tracking 0.0075 m; the paper III 0.0054 < II 0.0193 m" in text
    assert f"II/III = {0.006 / 0.0075:.2f} here, {0.0193 / 0.0054:.2f} in the paper" in text
    assert "steady, III is 1.40 x (c), II 1.10 x" in text and "The paper's III is 1.00 x our (c) over the run" in text
    assert "compared with the paper" not in format_table(result, compare=False)
    result["bound"]["delay_s"] = 0.1
    assert "NOT the paper's link, 40 ms, 2.5%" in format_table(result)


def test_the_json_keys_of_one_run_and_of_seeds_and_the_table(tmp_path):
    r = twinsync("experiment", "--duration", "8", "--no-plots", "--json", "--arch", "paper", "--seeds", "2")
    assert r.returncode == 0, r.stderr
    many = json.loads(r.stdout)
    msgspec.json.decode(r.stdout, type=SeedsResult)
    assert list(many["headline"])[:5] == KEYS and many["headline"]["seeds"] == 2
    lo, hi = many["headline"]["ratio_steady_ci95"]
    assert lo < many["headline"]["ratio_steady"] < hi and many["headline"]["settle_window_s"] == 5.0
    assert many["headline"]["best_fixed_arch"] in ("kalman", "pid-tracking")  # I diverges
    for run in many["runs"]:
        assert list(run["headline"])[:5] == KEYS and run["headline"]["ratio_steady_ci95"] is None
        msgspec.convert(run, RunResult)
        k = run["architectures"]["kalman"]
        assert run["headline"]["ratio_steady_by_arch"]["kalman"] == pytest.approx(
            k["mean_abs_error_true_steady"] / run["bound"]["with_loss_mean_abs"])
    assert math.isclose(many["headline"]["ratio_steady"], sum(
        r["headline"]["ratio_steady_by_arch"][many["headline"]["best_fixed_arch"]] for r in many["runs"]) / 2)
    r = twinsync("experiment", "--duration", "8", "--no-plots", "--arch", "paper", "--seeds", "2")
    assert r.returncode == 0, r.stderr
    mean_table = r.stdout.split("mean over 2 seeds")[1]
    assert "headline: best fixed architecture" in mean_table and "over n = 2 seeds" in mean_table
    assert "compared with the paper (the paper's link):" in mean_table
    assert r.stdout.count("compared with the paper") == 1  # under the mean's table only
