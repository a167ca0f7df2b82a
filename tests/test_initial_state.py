"""A drawn initial state (``[scenario.initial_state]``): seeded per run, within its stated distribution, the twins
told only the distribution (their velocity prior; the bound's prior the same), refused where it puts the ball
off the beam, and the services in lockstep equal to the in-process run."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tests.system import one_line_error, run_system, twinsync
from twinsync.config import ConfigError, RunConfig, load_config
from twinsync.fastpath import fast_paths
from twinsync.logs.run_log import load_run
from twinsync.plant.loop import LocalLoop
from twinsync.studies.experiment import run_experiment, twin_prior
from twinsync.twins import PRIOR_VELOCITY_VAR, TwinContext, make_twin

DRAWN = {"scenario.initial_state.distribution": "uniform", "scenario.initial_state.r_mean": 0.4,
         "scenario.initial_state.r_sd": 0.1, "scenario.initial_state.v_sd": 0.2}


def test_a_drawn_initial_state_is_seeded_within_its_distribution_and_the_twin_is_told_only_the_distribution(
        model_seed0):
    fixed = RunConfig(seed=1)
    assert fixed.initial_state() == (0.0, 0.0) and "initial_state" not in fixed.to_dict()["scenario"]
    draws = np.array([RunConfig(seed=s).with_overrides(DRAWN).initial_state() for s in range(200)])
    cfg = RunConfig(seed=1).with_overrides(DRAWN)
    assert cfg.initial_state() == tuple(draws[1]) and RunConfig.from_toml(cfg.to_toml()) == cfg
    half = math.sqrt(3.0)
    assert np.all(np.abs(draws[:, 0] - 0.4) <= half * 0.1) and np.all(np.abs(draws[:, 1]) <= half * 0.2)
    assert abs(draws[:, 0].std() - 0.1) < 0.01 and abs(draws[:, 1].std() - 0.2) < 0.02 and len(set(draws[:, 0])) == 200
    r0, v0 = cfg.initial_state()
    assert LocalLoop.of_run(cfg).plant.x[:2] == (r0, v0)
    honest = TwinContext.of_run(cfg, model_seed0)
    assert honest.r0 is None and honest.initial_state == cfg.scenario.initial_state
    assert honest.velocity_var == pytest.approx(0.04) and twin_prior(cfg)[1, 1] == honest.velocity_var
    assert twin_prior(cfg)[0, 0] == pytest.approx(0.01) and honest.prior_r == 0.4  # the distribution's, not the draw
    for arch in ("kalman", "ukf", "pid-tracking"):  # before any packet: the stated mean position
        assert make_twin(arch, honest).step(0) == pytest.approx(0.4, rel=0.02), arch
    assert TwinContext.of_run(fixed, model_seed0).velocity_var == PRIOR_VELOCITY_VAR
    oracle = TwinContext.of_run(cfg.with_overrides({"twin.knowledge": "oracle"}), model_seed0)
    assert oracle.r0 == r0
    paths = fast_paths(cfg, "kalman")  # the batch plants and twins start at r0 at rest: the scalar cores run it
    assert paths.plant == paths.batch_twin == paths.online_twin == "a drawn initial state"
    assert fast_paths(fixed, "kalman").plant is None


@pytest.mark.parametrize("over, needle", [
    ({"scenario.initial_state.distribution": "normal", "scenario.initial_state.r_sd": 0.2}, "outside the beam"),
    ({"scenario.initial_state.distribution": "uniform", "scenario.initial_state.r_mean": 0.95,
      "scenario.initial_state.r_sd": 0.05}, "outside the beam"),
    ({"scenario.initial_state.distribution": "cauchy"}, "unknown distribution"),
])
def test_a_distribution_off_the_beam_is_refused(over, needle):
    with pytest.raises(ConfigError, match=needle):
        RunConfig().with_overrides(over)


def test_a_distribution_off_the_beam_exits_2_with_one_line():
    one_line_error(twinsync("experiment", "--no-plots", "--set", "scenario.initial_state.distribution=normal",
                            "--set", "scenario.initial_state.r_sd=0.2"), "scenario.initial_state", "outside the beam")


def test_lockstep_services_with_a_drawn_initial_state_equal_the_in_process_run(tmp_path, model_file, model_seed0):
    cfg = load_config(None, {"scenario.duration_s": 3.0, "clock": "lockstep", "seed": 5, **DRAWN})
    codes, _, log, _ = run_system(tmp_path, model_file, config=cfg)
    assert set(codes.values()) == {0}, codes
    ref = run_experiment(cfg, model_seed0, ("kalman",))
    run = load_run(log)
    assert run.r[0] == ref.trace.r[0] != 0.0 and np.array_equal(run.r, ref.trace.r)
    assert np.array_equal(run.y_twin, ref.runs["kalman"].y_twin)
    assert run.result().bound == ref.result().bound
