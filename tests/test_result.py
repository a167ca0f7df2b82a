"""The typed result schema (twinsync.scoring.result): every command's JSON is one of its structs, whole."""

import json

import msgspec
import pytest

from tests.system import twinsync
from twinsync.logs.run_log import load_run
from twinsync.scoring.result import FleetResult, RunResult, SeedsResult, TwinMetrics, to_json
from twinsync.studies.sweep import METRICS


def _decodes_whole(text: str, cls):
    """The JSON decodes into ``cls`` (unknown keys refused) and encodes back to the same object."""
    obj = json.loads(text)
    typed = msgspec.json.decode(text, type=cls)
    assert to_json(typed) == obj
    return typed


def test_experiment_json_of_one_seed_and_of_several_is_the_schema(tmp_path):
    r = twinsync("experiment", "--duration", "5", "--no-plots", "--json", "--arch", "all")
    assert r.returncode == 0, r.stderr
    one = _decodes_whole(r.stdout, RunResult)
    assert set(one.architectures) == {"controller-copy", "kalman", "kalman-nowcast",
                                      "kalman-input-nowcast", "pid-tracking", "pid-feedforward", "ukf"}
    r = twinsync("experiment", "--duration", "5", "--no-plots", "--json", "--arch", "paper", "--seeds", "2")
    assert r.returncode == 0, r.stderr
    many = _decodes_whole(r.stdout, SeedsResult)
    assert many.seeds == [0, 1] and [run.seed for run in many.runs] == [0, 1]
    assert many.mean.architectures["kalman"].settled_runs in (0, 1, 2)


def test_a_lockstep_run_its_report_and_a_fleet_are_the_schema(tmp_path):
    log = tmp_path / "run.mcap"
    r = twinsync("up", "--clock", "lockstep", "--duration", "3", "--log", str(log), "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    up = _decodes_whole(r.stdout, RunResult)
    assert up.log == str(log) and up.counts["logged"]["truth"] == 300 and up.samples == 300
    summary = _decodes_whole(load_run(log).log.metadata["summary"]["json"], RunResult)  # the evaluator's own
    assert summary.outages == [] and summary.twin_stale["samples"] == 0
    r = twinsync("report", str(log), "--json")
    assert r.returncode == 0, r.stderr
    assert to_json(_decodes_whole(r.stdout, RunResult).architectures) == to_json(up.architectures)
    r = twinsync("up", "--fleet", "3", "--clock", "lockstep", "--duration", "2", "--log", str(tmp_path / "f.mcap"),
                 "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    fleet = _decodes_whole(r.stdout, FleetResult)
    assert fleet.fleet.plants == 3 and set(fleet.plants) == {"p0", "p1", "p2"}


def test_an_unknown_key_is_refused_and_a_metric_is_named_once():
    with pytest.raises(msgspec.ValidationError, match="unknown field"):
        msgspec.convert({"mean_abs_error_tru": 1.0}, TwinMetrics)
    assert set(METRICS) <= set(TwinMetrics.__struct_fields__)  # the sweep's columns are the schema's names
    m = TwinMetrics(mean_abs_error_true=0.1, mean_abs_error_measured=0.2, rms_error_true=0.1, rms_error_measured=0.2,
                    max_abs_error_after_25s_true=None, settling_time_s=None, settling_time_robust_s=1.5,
                    settling_time_measured_s=None, settling_time_robust_measured_s=None)
    assert "resync_time_s" not in m and m["settling_time_robust_s"] == 1.5
    assert list(to_json(m))[0] == "mean_abs_error_true"
    with pytest.raises(KeyError):
        m["no_such_metric"] = 1.0
