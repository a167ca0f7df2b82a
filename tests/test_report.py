"""`twinsync report` and `twinsync identify --from` on real run logs made by twinsync.logs.export, and the export
itself (layout, per-tick deliveries, bad arguments). The CLI runs as a subprocess."""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import numpy as np
import pytest
from mcap.writer import Writer

from tests.system import one_line_error, twinsync
from twinsync.config import PlantConfig, RunConfig
from twinsync.link.impairment import delay_ticks
from twinsync.logs.export import export_experiment, export_trace
from twinsync.logs.mcap_log import read_log
from twinsync.logs.run_log import load_run
from twinsync.scoring.result import to_json
from twinsync.studies.experiment import run_experiment
from twinsync.studies.identification import identification, identify
from twinsync.sysid.armax import fit_armax

T0 = 1_700_000_000_000_000_000
ARCHS = ("kalman", "pid-tracking", "controller-copy")


@pytest.fixture(scope="module")
def experiment(model_seed0):
    return run_experiment(RunConfig(seed=0), model_seed0)


@pytest.fixture(scope="module")
def logs(experiment, tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("logs")
    return {a: export_experiment(experiment, a, d / f"exp_{a}.mcap", t0_ns=T0) for a in ARCHS}


def expected_result(experiment, arch: str) -> dict:
    return experiment.to_json((arch,))


# ---- the export ---------------------------------------------------------------------------------------------
def test_export_layout_matches_the_in_process_run(experiment, logs):
    run = load_run(logs["kalman"])
    tr, n = experiment.trace, len(experiment.trace.t)
    assert run.arch == "kalman" and run.meta.config.seed == 0 and run.meta.clock == "in-process" and run.missing == 0
    assert run.meta.config == experiment.config  # the whole configuration travels with the log
    assert np.array_equal(run.k, np.arange(n))
    for got, want in ((run.t, tr.t), (run.r, tr.r), (run.y, tr.y), (run.u, tr.u),
                      (run.y_twin, experiment.runs["kalman"].y_twin)):
        assert np.array_equal(got, want)
    lost = experiment.runs["kalman"].lost
    assert run.packets_lost == int(lost.sum()) > 0
    log = run.log
    alarm = experiment.runs["kalman"].alarm
    changes = int(np.count_nonzero(np.diff(np.concatenate([[False], alarm]))))
    assert log.counts == {"/plant/uplink": n, "/plant/truth": n, "/link": n, "/cloud": n, "/twin": n, "/error": n,
                          "/control": 2, **({"/alarm": changes} if changes else {})}
    assert np.array_equal(run.alarm, alarm)  # the twin's sync alarm travels in /twin, its changes in /alarm
    events = [o for _, _, o in log.messages("/alarm")] if changes else []
    assert [e["raised"] for e in events] == [i % 2 == 0 for i in range(changes)]
    assert all(alarm[e["k"]] == e["raised"] and (e["k"] == 0 or alarm[e["k"] - 1] != e["raised"]) for e in events)
    assert [o["kind"] for _, _, o in log.messages("/control")] == ["start", "end"]
    assert run.model == experiment.model
    assert json.loads(log.metadata["summary"]["json"]) == expected_result(experiment, "kalman")
    # timestamps on the sample grid
    ts_ns = round(experiment.config.plant.Ts * 1e9)
    assert [lt for lt, _, _ in log.messages("/plant/uplink")] == [T0 + k * ts_ns for k in range(n)]
    # lockstep frames: one per tick, each packet delivered exactly delay ticks after it was sent, none lost
    d = delay_ticks(experiment.config.network.delay_s, experiment.config.plant.Ts)
    frames = [o for _, _, o in log.messages("/cloud")]
    assert [f["tick"] for f in frames] == list(range(n))
    delivered = [(f["tick"], p["k"]) for f in frames for p in f["packets"]]
    assert all(tick == k + d for tick, k in delivered)
    assert sorted(k for _, k in delivered) == [k for k in range(n - d) if not lost[k]]
    latest = [o["latest_k"] for _, _, o in log.messages("/twin")]
    assert latest[d - 1] is None and latest[d] == 0 and latest[-1] == max(k for _, k in delivered)
    links = [o for _, _, o in log.messages("/link")]
    assert [o["lost"] for o in links] == [bool(x) for x in lost]
    assert all((o["arrival_ns"] is None) == o["lost"] for o in links)
    errs = [o for _, _, o in log.messages("/error")]
    assert errs[100]["e_true"] == tr.r[100] - experiment.runs["kalman"].y_twin[100]


def test_export_is_multi_chunk_on_sample_time(logs):
    from mcap.reader import make_reader

    with open(logs["kalman"], "rb") as f:
        summary = make_reader(f).get_summary()
    # 50 s at one chunk per simulated second, plus the end control message
    assert summary is not None and len(summary.chunk_indexes) == 51


def test_export_rejects_bad_arguments(experiment, tmp_path):
    with pytest.raises(ValueError, match="unknown architecture"):
        export_experiment(experiment, "quantum", tmp_path / "a.mcap")
    with pytest.raises(ValueError, match="unknown run metadata field"):
        export_experiment(experiment, "kalman", tmp_path / "b.mcap", colour="red")
    with pytest.raises(ValueError, match="clock must be one of"):
        export_experiment(experiment, "kalman", tmp_path / "c.mcap", clock="realtime")
    other_seed = dataclasses.replace(experiment, config=dataclasses.replace(experiment.config, seed=1))
    with pytest.raises(ValueError, match="different fate"):
        export_experiment(other_seed, "kalman", tmp_path / "d.mcap")


def test_export_overrides_and_lockstep_clock(experiment, tmp_path):
    p = export_experiment(experiment, "II", tmp_path / "ls.mcap", clock="lockstep", plant_id="p7", source="x.mcap")
    run = load_run(p)
    assert (run.meta.clock, run.meta.config.plant_id, run.meta.source, run.arch) == ("lockstep", "p7", "x.mcap",
                                                                                     "kalman")
    assert {o["plant"] for _, _, o in run.log.messages("/twin")} == {"p7"}


# ---- twinsync report ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("arch", ARCHS)
def test_report_json_equals_the_in_process_run_exactly(experiment, logs, arch):
    r = twinsync("report", str(logs[arch]), "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["architectures"][arch] == to_json(experiment.metrics[arch])  # ==, not approx
    assert out == expected_result(experiment, arch)
    assert set(out) == set(experiment.to_json())  # the keys of `twinsync experiment --json`


def test_report_table_for_one_log(experiment, logs):
    r = twinsync("report", str(logs["kalman"]))
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert str(logs["kalman"]) in lines[0] and "seed 0" in lines[0]
    assert lines[1].startswith("architecture")
    row = next(ln for ln in lines if ln.startswith("kalman"))
    m = experiment.metrics["kalman"]
    assert f"{m['mean_abs_error_true']:.4f} m" in row and f"{m['settling_time_robust_s']:.2f} s" in row
    assert "0.0193 m" in row  # the paper's figure beside ours
    assert any(ln.startswith("bound (c) (true model") for ln in lines)


def test_report_several_logs(experiment, logs, tmp_path):
    paths = [str(logs["kalman"]), str(logs["pid-tracking"])]
    r = twinsync("report", *paths, "--json", "--plot", str(tmp_path / "plots"))
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert [run["path"] for run in out["runs"]] == paths
    for run, arch in zip(out["runs"], ("kalman", "pid-tracking"), strict=True):
        assert {k: v for k, v in run.items() if k != "path"} == expected_result(experiment, arch)
    stem = logs["kalman"].stem  # the first log's and how many more, and a hash of the logs
    assert [re.sub(r"[0-9a-f]{8}\.png$", "", Path(p).name) for p in out["plots"]] == [
        f"fig5_outputs_{stem}-and-1-", f"fig6_errors_{stem}-and-1-"]
    for p in out["plots"]:
        data = Path(p).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000

    r = twinsync("report", *paths)
    assert r.returncode == 0, r.stderr
    rows = [ln for ln in r.stdout.splitlines() if ln.startswith("exp_")]
    assert rows[0].startswith("exp_kalman kalman") and rows[1].startswith("exp_pid-tracking pid-tracking")
    assert f"{experiment.metrics['pid-tracking']['mean_abs_error_true']:.4f} m" in rows[1]
    assert "0.0193 m" in rows[0] and "11.22 s" in rows[0]  # the paper's figures beside each run's
    assert "0.0054 m" in rows[1] and "1.77 s" in rows[1]


def test_report_same_stem_in_two_folders_gets_distinct_labels(logs, tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    for sub in ("a", "b"):
        (tmp_path / sub / "run.mcap").write_bytes(logs["kalman"].read_bytes())
    r = twinsync("report", str(tmp_path / "a" / "run.mcap"), str(tmp_path / "b" / "run.mcap"))
    assert r.returncode == 0, r.stderr
    assert f"{tmp_path / 'a' / 'run.mcap'} kalman" in r.stdout and f"{tmp_path / 'b' / 'run.mcap'} kalman" in r.stdout


def _foreign(path: Path) -> Path:
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("foo.Bar", "jsonschema", b'{"type": "object"}')
        cid = w.register_channel("/foo", "json", sid)
        w.add_message(cid, 1, b'{"x": 1}', 1)
        w.finish()
    return path


@pytest.fixture()
def bad_files(logs, tmp_path) -> dict[str, Path]:
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"definitely not MCAP \x00\x01\x02" * 100)
    cut = tmp_path / "cut.mcap"
    data = logs["kalman"].read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    return {"missing": tmp_path / "missing.mcap", "empty": empty, "garbage": garbage, "cut": cut,
            "foreign": _foreign(tmp_path / "foreign.mcap")}


REPORT_ERRORS = {
    "missing": ("does not exist",),
    "empty": ("is empty",),
    "garbage": ("not an MCAP file",),
    "cut": ("cut short", "twinsync recover"),
    "foreign": ("not a twinsync run log",),
}


@pytest.mark.parametrize("kind", sorted(REPORT_ERRORS))
def test_report_bad_input(bad_files, kind):
    line = one_line_error(twinsync("report", str(bad_files[kind])), *REPORT_ERRORS[kind])
    assert str(bad_files[kind]) in line


def test_report_bad_input_among_good_logs_names_the_bad_one(logs, bad_files):
    line = one_line_error(twinsync("report", str(logs["kalman"]), str(bad_files["cut"]), "--json"), "cut short")
    assert str(bad_files["cut"]) in line and str(logs["kalman"]) not in line


def test_report_plant_trace_without_twin_is_refused(tmp_path):
    trace = identification(RunConfig().with_overrides({"identify.duration_s": 30.0}), accept_uncertain=True).trace
    p = export_trace(trace, tmp_path / "plant_only.mcap")
    one_line_error(twinsync("report", str(p)), "missing topics /twin")


def test_report_without_arguments():
    one_line_error(twinsync("report"), "required")


# ---- twinsync identify --from ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def ident_log(tmp_path_factory):
    model, trace = identify()
    path = export_trace(trace, tmp_path_factory.mktemp("ident") / "identification.mcap", model=model, t0_ns=T0)
    return path, model, trace


def test_identify_from_log_equals_the_direct_fit(ident_log, tmp_path):
    path, model, trace = ident_log
    out_model = tmp_path / "model.json"
    r = twinsync("identify", "--from", str(path), "-o", str(out_model), "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    direct = fit_armax(trace.u, trace.y, 0.01)
    assert out["acceleration_gain"] == direct.acceleration_gain == model.acceleration_gain
    true = PlantConfig().acceleration_gain
    assert abs(out["acceleration_gain"] / true - 1) < 0.05
    assert out["samples"] == len(trace.u) and out["source"] == str(path) and out["samples_missing"] == 0
    assert out["saturation_fraction"] == trace.saturation_fraction
    from twinsync.sysid.model import IdentifiedModel

    assert IdentifiedModel.load(out_model) == direct


def test_identify_from_an_experiment_log_is_refused_for_want_of_excitation(experiment, logs, tmp_path):
    # the paper's scenario (one step, no dither, the ball off the beam's end) cannot identify the plant: the fit
    # used to be written with a gain off by 26,904 % and exit 0; now it is refused, and nothing is written
    r = twinsync("identify", "--from", str(logs["kalman"]), "-o", str(tmp_path / "m.json"), "--json")
    one_line_error(r, "identification refused", str(logs["kalman"]))
    assert not (tmp_path / "m.json").exists()
    up = read_log(logs["kalman"]).messages("/plant/uplink")
    assert np.array_equal([o["u"] for _, _, o in up], experiment.trace.u)  # it read the log's uplink


def test_identify_from_log_too_few_samples(ident_log, tmp_path):
    _, _, trace = ident_log
    short = dataclasses.replace(trace, **{f: getattr(trace, f)[:1000] for f in
                                          ("t", "u", "y", "r", "rdot", "setpoint", "saturated")})
    p = export_trace(short, tmp_path / "short.mcap")
    line = one_line_error(twinsync("identify", "--from", str(p), "-o", str(tmp_path / "m.json")), "too few samples")
    assert str(p) in line and not (tmp_path / "m.json").exists()


@pytest.mark.parametrize("kind", sorted(REPORT_ERRORS))
def test_identify_from_bad_input(bad_files, kind, tmp_path):
    r = twinsync("identify", "--from", str(bad_files[kind]), "-o", str(tmp_path / "m.json"))
    needles = ("cut short", "twinsync recover") if kind == "cut" else REPORT_ERRORS[kind]
    if kind == "foreign":
        needles = ("not a twinsync run log",)
    one_line_error(r, *needles)
    assert not (tmp_path / "m.json").exists()


def test_identify_from_log_without_uplink(logs, tmp_path):
    p = tmp_path / "no_uplink.mcap"
    from twinsync.logs.mcap_log import RunLogWriter
    from twinsync.logs.run_log import schema_for
    from twinsync.wire.messages import ErrorSample, to_obj

    with RunLogWriter(p, metadata={}) as w:
        w.write("/error", *schema_for(ErrorSample), to_obj(ErrorSample("p0", 0, 0.0, 0.0, 0.0, 0.0)), 1, 1)
    r = twinsync("identify", "--from", str(p), "-o", str(tmp_path / "m.json"))
    one_line_error(r, "missing topics /plant/uplink")


def test_identify_from_cannot_be_combined_with_seed(ident_log, tmp_path):
    path, _, _ = ident_log
    one_line_error(twinsync("identify", "--from", str(path), "--seed", "3"), "cannot be combined")


def test_help_of_the_log_commands():
    for args, needle in ((["report", "--help"], "--plot"), (["recover", "--help"], "-o OUT.mcap"),
                         (["identify", "--help"], "--from LOG.mcap")):
        r = twinsync(*args)
        assert r.returncode == 0 and "usage" in r.stdout and needle in r.stdout, r.stdout + r.stderr


def test_alarm_counts_are_integers_for_a_run_and_three_figures_over_seeds():
    from twinsync.report.table import _alarm_lines

    m = {"alarms_raised": 4 / 3, "false_alarms": 1 / 3, "in_sync_hours": 0.01, "false_alarms_per_hour": 33.3333}
    (line,) = _alarm_lines({"kalman": m}, 3)[1:]
    assert line.startswith("  kalman  1.33 raised; 0.333 false in 0.01 h (33.3/h)"), line
    one = dict(m, alarms_raised=2, false_alarms=0)
    assert _alarm_lines({"kalman": one}, None)[1].startswith("  kalman  2 raised; 0 false in"), _alarm_lines(
        {"kalman": one}, None)


def test_the_off_beam_note_is_one_short_line_naming_the_2m_beam():
    from twinsync.report.table import format_table

    text = format_table({"architectures": {}, "plant": {"samples_off_beam": 3, "first_off_beam_s": 9.99}})
    (note,) = [ln for ln in text.splitlines() if "beam" in ln]
    assert note.startswith("note: ") and "3 samples from t = 9.99 s" in note and "configs/beam-2m.toml" in note
    assert len(note) <= 120
