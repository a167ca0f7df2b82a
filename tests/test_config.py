"""The run configuration: one typed RunConfig, strict TOML, flags over single fields, example configs."""

from __future__ import annotations

import json
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from tests.system import one_line_error, twinsync
from twinsync.config import ConfigError, RunConfig, load_config, parse_assignment
from twinsync.plant.loop import LocalLoop, simulate
from twinsync.scoring.result import to_json
from twinsync.studies.experiment import run_experiment

CONFIGS = sorted((Path(__file__).parent.parent / "configs").glob("*.toml"))


def test_the_defaults_round_trip_through_toml():
    cfg = RunConfig()
    text = cfg.to_toml()
    again = RunConfig.from_toml(text)
    assert again == cfg and again.to_toml() == text


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_every_example_config_round_trips(path):
    cfg = load_config(path)
    assert RunConfig.from_toml(cfg.to_toml()) == cfg
    assert RunConfig.from_toml(cfg.to_toml()).to_toml() == cfg.to_toml()


def test_paper_toml_is_the_default():
    assert load_config(Path(__file__).parent.parent / "configs" / "paper.toml") == RunConfig()


@pytest.mark.parametrize("key", ["network.dleay", "plnt"])
def test_an_unknown_override_names_the_keys_known_there_as_a_file_does(key):
    with pytest.raises(ConfigError) as in_file:
        RunConfig.from_toml("[network]\ndleay = 0.1" if "." in key else "plnt = 1")
    with pytest.raises(ConfigError) as in_set:
        RunConfig().with_overrides({key: 0.1})
    known = str(in_file.value).split("(known here: ")[1]
    assert in_set.value.key == key and str(in_set.value).endswith(f"(known here: {known}"), str(in_set.value)
    with pytest.raises(ConfigError, match=r"netwrk: unknown section \(known here: .*network"):
        RunConfig().with_overrides({"netwrk.delay_s": 0.1})


@pytest.mark.parametrize("text,key", [
    ("[network]\ndleay = 0.3", "network.dleay"),
    ("delay = 0.3", "delay"),
    ("[plant]\nL = 2.0\nLL = 1.0", "plant.LL"),
    ("[[scenario.stepz]]\nt = 1.0\nvalue = 0.5", "scenario.stepz"),
    ("[plnt]\nL = 2.0", "plnt"),
])
def test_unknown_keys_are_refused_and_named(text, key):
    with pytest.raises(ConfigError) as exc:
        RunConfig.from_toml(text)
    assert exc.value.key == key and "unknown key" in str(exc.value)


@pytest.mark.parametrize("text,key", [
    ('[plant]\nL = "long"', "plant.L"),
    ("seed = 1.5", "seed"),
    ("seed = true", "seed"),
    ("[network]\nloss = [0.1]", "network.loss"),
    ("[scenario]\nsteps = 3", "scenario.steps"),
    ("[[scenario.steps]]\nt = 1.0\nvalue = 'x'", "scenario.steps[0].value"),
])
def test_wrong_types_are_refused_and_named(text, key):
    with pytest.raises(ConfigError) as exc:
        RunConfig.from_toml(text)
    assert exc.value.key == key


@pytest.mark.parametrize("text,key", [
    ("[plant]\nL = -1.0", "plant.L"),
    ("[plant]\nTs = 0.01\ndt = 0.003", "plant.Ts"),
    ("[network]\nloss = 1.5", "network.loss"),
    ("[network]\ndelay_s = -0.1", "network.delay_s"),
    ("[network]\nmodel = 'carrier-pigeon'", "network.model"),
    ("[noise]\nmeasurement_var = -1e-3", "noise.measurement_var"),
    ("[scenario]\nduration_s = 0.0", "scenario.duration_s"),
    ("[twin]\narch = 'IV'", "twin.arch"),
    ("clock = 'sundial'", "clock"),
    ("seed = -1", "seed"),
    ("namespace = 'a/b'", "namespace"),
    ("[controller]\nstructure = 'pd-filtered'\nki = 0.1\nfilter_tau = 0.2", "controller.ki"),
    ("[identify]\nduration_s = 10.0", "identify.duration_s"),
])
def test_out_of_range_values_are_refused_and_named(text, key):
    with pytest.raises(ConfigError) as exc:
        RunConfig.from_toml(text)
    assert exc.value.key == key


def test_a_missing_key_takes_its_default_and_overrides_are_checked_whole():
    cfg = RunConfig.from_toml("[plant]\nL = 2.0")
    assert cfg.plant.L == 2.0 and cfg.plant.m == RunConfig().plant.m and cfg.network == RunConfig().network
    assert cfg.with_overrides({"network.delay_s": 0.1, "twin.arch": "III"}).twin.arch == "pid-tracking"
    with pytest.raises(ConfigError, match="network.delay_s"):
        cfg.with_overrides({"network.delay_s": -1.0})
    with pytest.raises(ConfigError, match="network.jitter"):
        cfg.with_overrides({"network.jitter": 0.01})
    assert parse_assignment("network.delay_s=0.1") == ("network.delay_s", 0.1)
    assert parse_assignment("twin.arch=kalman") == ("twin.arch", "kalman")


def test_differences_name_the_keys():
    a = RunConfig()
    b = a.with_overrides({"network.delay_s": 0.1, "plant.L": 2.0})
    assert a.differences(b) == ["network.delay_s: 0.04 != 0.1", "plant.L: 1.0 != 2.0"]
    assert a.differences(a) == [] and a.digest() != b.digest()


def test_the_configuration_changes_the_plant():
    """Every section reaches the code: a 2 m beam keeps the ball on it; no noise gives the true position."""
    paper = RunConfig().with_overrides({"scenario.duration_s": 20.0})
    long = paper.with_overrides({"plant.L": 2.0})
    assert simulate(LocalLoop.of_run(paper), paper.n_samples).beam["samples_off_beam"] > 0
    assert simulate(LocalLoop.of_run(long), long.n_samples).beam["samples_off_beam"] == 0
    quiet = paper.with_overrides({"noise.measurement_var": 0.0, "noise.process_var": 0.0})
    tr = simulate(LocalLoop.of_run(quiet), quiet.n_samples)
    assert np.array_equal(tr.y, tr.r)
    pd = paper.with_overrides({"controller.structure": "pd-filtered", "controller.kp": 10.0, "controller.ki": 0.0,
                               "controller.kd": 10.0, "controller.filter_tau": 0.3})
    assert not np.array_equal(simulate(LocalLoop.of_run(pd), pd.n_samples).u,
                              simulate(LocalLoop.of_run(paper), paper.n_samples).u)


def test_config_show_prints_the_resolved_configuration(tmp_path):
    r = twinsync("config", "show", "--config", str(CONFIGS[0]), "--set", "plant.L=2.5", "--seed", "7", "--arch", "II")
    assert r.returncode == 0, r.stderr
    data = tomllib.loads(r.stdout)
    assert data["plant"]["L"] == 2.5 and data["seed"] == 7 and data["twin"]["arch"] == "kalman"
    (tmp_path / "shown.toml").write_text(r.stdout)  # the output is itself a valid config file
    assert load_config(tmp_path / "shown.toml") == load_config(CONFIGS[0]).with_overrides(
        {"plant.L": 2.5, "seed": 7, "twin.arch": "kalman"})


@pytest.mark.parametrize("text,needle", [
    ("[network]\ndleay = 0.3", "network.dleay"),
    ('[plant]\nL = "long"', "plant.L"),
    ("[network]\nloss = 1.5", "network.loss"),
])
@pytest.mark.parametrize("command", [["config", "show"], ["experiment", "--no-plots"], ["up"], ["identify"]])
def test_bad_configs_are_one_line_and_exit_2_on_every_command(tmp_path, text, needle, command):
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    one_line_error(twinsync(*command, "--config", str(bad), cwd=tmp_path), needle)


def test_a_scenario_file_is_checked_as_strictly(tmp_path):
    sc = tmp_path / "sc.toml"
    sc.write_text("name = 'x'\nduration_s = 5.0\n[[stepz]]\nt = 0.0\nvalue = 0.5\n")
    one_line_error(twinsync("config", "show", "--scenario", str(sc)), "stepz")
    sc.write_text("name = 'x'\nduration_s = 5.0\n[[steps]]\nt = 0.0\nvalue = 0.5\n")
    r = twinsync("config", "show", "--scenario", str(sc), "--json")
    assert json.loads(r.stdout)["scenario"]["steps"] == [{"t": 0.0, "value": 0.5}]


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_every_example_config_runs_through_experiment(path):
    """Each example configuration runs (in process, as `twinsync experiment --config` does; the command itself
    is tested in test_cli_experiment.py), its twins tracking unless a fault breaks them."""
    from twinsync.studies.experiment import run

    cfg = load_config(path)
    if cfg.scenario.duration_s > 60:  # a long scenario: its first minute
        cfg = cfg.with_overrides({"scenario.duration_s": 60.0})
    out = run(cfg, archs=("kalman", "pid-tracking")).to_json()
    assert out["samples"] == cfg.n_samples and out["delay_s"] == cfg.network.mean_delay_s
    if not cfg.faults:  # a twin that tracks: well under the scale of the scenario (a fault may break it)
        for arch in ("kalman", "pid-tracking"):
            assert out["architectures"][arch]["mean_abs_error_true"] < 0.05, (arch, out["architectures"][arch])


def test_the_experiment_uses_the_configuration(model_seed0):
    base = RunConfig().with_overrides({"scenario.duration_s": 10.0})
    a = run_experiment(base, model_seed0, ("kalman",))
    b = run_experiment(replace(base, network=replace(base.network, loss=0.3)), model_seed0, ("kalman",))
    assert a.runs["kalman"].lost.mean() < 0.1 < b.runs["kalman"].lost.mean()
    assert np.array_equal(a.trace.r, b.trace.r)  # the network does not change the plant


def test_lockstep_make_up_with_a_config_is_bit_identical_to_the_experiment(tmp_path):
    """`make up CONFIG=configs/beam-2m.toml CLOCK=lockstep` (four processes over Zenoh) against `twinsync
    experiment --config configs/beam-2m.toml`: the same twin output to the bit, the same numbers; and `report`
    rebuilds the whole configuration from the log alone."""
    import subprocess

    from twinsync.logs.run_log import load_run
    from twinsync.studies.model_cache import cached_model

    root = Path(__file__).parent.parent
    path = root / "configs" / "beam-2m.toml"
    log = tmp_path / "beam.mcap"
    r = subprocess.run(["make", "-s", "up", f"CONFIG={path}", "CLOCK=lockstep", "DURATION=20", f"LOG={log}"], cwd=root,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    cfg = load_config(path).with_overrides({"clock": "lockstep", "scenario.duration_s": 20.0})
    run = load_run(log)
    assert run.meta.config == cfg  # the configuration travelled whole with the run
    model, _, _ = cached_model(cfg)
    ref = run_experiment(cfg, model, ("kalman",))
    assert np.array_equal(run.y_twin, ref.runs["kalman"].y_twin) and np.array_equal(run.r, ref.trace.r)
    exp = twinsync("experiment", "--config", str(path), "--duration", "20", "--arch", "kalman", "--json", "--no-plots")
    assert exp.returncode == 0, exp.stderr
    assert json.loads(exp.stdout)["architectures"] == to_json(run.result()["architectures"])
    rep = twinsync("report", str(log), "--json")
    assert json.loads(rep.stdout)["architectures"] == json.loads(exp.stdout)["architectures"]


def test_a_service_with_another_configuration_refuses_to_take_part(tmp_path, model_seed0):
    from tests.system import run_config, run_system

    model = tmp_path / "model.json"
    model_seed0.save(model)
    cfg = run_config(arch="kalman", clock="lockstep", seed=0, duration=2.0, namespace="x")
    codes, launcher, _, _ = run_system(tmp_path, model, config=cfg, extra={"twin": ["--set", "network.delay_s=0.1"]},
                                       timeout_s=60)
    assert codes["twin"] == 2, codes
    text = "".join(launcher.children["twin"].lines)
    assert "network.delay_s: 0.1 != 0.04" in text or "network.delay_s: 0.04 != 0.1" in text, text


def test_setpoints_equal_the_setpoint_of_every_sample():
    from twinsync.config import Ramp, ScenarioConfig, Step

    overlapping = ScenarioConfig(steps=(Step(0.0, 0.3), Step(1.5, 0.7), Step(1.0, 0.2)),
                                 ramps=(Ramp(0.5, -0.03), Ramp(2.0, 0.1)), duration_s=5.0)
    for sc in (ScenarioConfig().with_duration(120.0), overlapping, RunConfig().identify.scenario()):
        for Ts in (0.01, 0.003):
            each = np.array([sc.setpoint(k * Ts) for k in range(sc.n_samples(Ts))])
            assert np.array_equal(sc.setpoints(Ts), each) and len(each) == sc.n_samples(Ts)


def test_the_1khz_bench_config_keeps_the_identification_experiment_on_the_beam():
    """bench/realtime-1khz.toml (Ts = 1 ms, the process noise per sample scaled by the rate): the ball stays on
    the beam through the identification experiment's first 30 s, so a model can be identified at 1 kHz."""
    cfg = load_config(Path(__file__).parent.parent / "bench" / "realtime-1khz.toml")
    assert cfg.plant.Ts == 0.001
    cfg = replace(cfg, scenario=cfg.identify.scenario())
    y = np.asarray(simulate(LocalLoop.of_run(cfg), 30_000).y)
    assert np.all((y > -0.1) & (y < 1.1))
