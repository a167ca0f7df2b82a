"""What a fit's parameter uncertainty costs the twin (twinsync.scoring.model_cost) and identification refusing a fit
whose cost is beyond identify.max_cost."""

import json

import numpy as np
import pytest

from tests.system import twinsync
from twinsync.config import ConfigError, ControllerConfig, PlantConfig, RunConfig
from twinsync.scoring.bound import exact_model
from twinsync.scoring.model_cost import model_cost
from twinsync.studies.identification import identification

SEED46_30S = ("--seed", "46", "--duration", "30")  # gain -0.1256 (true -0.2100): its standard error 34 % of it


def _cost(cov_scale: float, seed: int = 0, **kw):
    m = exact_model(PlantConfig())
    g = m.b[0]
    cov = np.diag([1e-12, 1e-12, (0.1 * g) ** 2, (0.1 * g) ** 2, 1e-6, 1e-6]) * cov_scale
    m = type(m)(Ts=m.Ts, a=m.a, b=m.b, c=(-1.9, 0.905), noise_var=1e-3)  # a noise model of the plant's kind
    return model_cost(m, cov, ControllerConfig(), 4, np.random.default_rng(seed), setpoints=(0.3, 0.7), **kw)


def test_the_cost_grows_with_the_uncertainty_and_is_reproducible():
    small, large = _cost(0.01), _cost(1.0)
    assert 0.0 <= small.fraction < large.fraction
    assert small.fraction < 0.1 * large.fraction  # second order in the parameters' error: ~100x for 10x
    assert _cost(1.0) == large  # the same generator seed: the same draws, the same figures
    assert large.unstable == 0 and large.draws == 32 and large.delay_samples == 4


def test_the_needed_duration_brings_the_cost_within_the_limit():
    c = _cost(25.0, duration_s=30.0)
    assert not c.ok and c.duration_needed_s is not None and c.duration_needed_s > 30.0
    later = _cost(25.0 * 30.0 / (1.01 * c.duration_needed_s), duration_s=1.01 * c.duration_needed_s)
    assert later.ok  # the same draws with the covariance of the longer experiment
    assert f"an experiment of >= {int(np.ceil(c.duration_needed_s))} s would do" in c.summary()


def one_error_line(r, *needles: str) -> str:
    """Exit 2, no traceback, one error line on stderr holding every needle (beside the experiment's progress)."""
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    assert "Traceback" not in r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip() and not ln.startswith(("identifying (", "experiment "))]
    assert len(lines) == 1, r.stderr
    assert all(n in lines[0] for n in needles), lines[0]
    return lines[0]


def test_a_short_identification_is_refused_with_its_cost(tmp_path):
    out = tmp_path / "m.json"
    line = one_error_line(twinsync("identify", *SEED46_30S, "-o", str(out)), "identification refused",
                          "would cost the twin", "allowed <= 10%", "an experiment of >=")
    assert "34%" in line and "32 s would determine it" in line and "322.8%" in line and "1417 s would do" in line
    assert not out.exists()


def test_a_short_identification_accepted_uncertain_warns_and_says_its_cost(tmp_path):
    r = twinsync("identify", *SEED46_30S, "-o", str(tmp_path / "m.json"), "--accept-uncertain", "--json")
    assert r.returncode == 0, r.stderr
    assert "warning: identification accepted uncertain" in r.stderr
    cost = json.loads(r.stdout)["expected_cost"]
    assert cost["fraction"] > cost["limit"] == 0.1 and cost["draws"] == 32 and cost["duration_needed_s"] > 30


def test_the_default_identification_is_accepted_with_its_cost(tmp_path):
    r = twinsync("identify", "-o", str(tmp_path / "m.json"), "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["samples"] == 30000 and "warning" not in r.stderr
    cost = d["expected_cost"]
    assert 0.0 <= cost["fraction"] <= 0.1 and cost["duration_needed_s"] is None and cost["duration_s"] == 300.0


def test_an_experiment_on_a_refused_identification_exits_2(tmp_path):
    r = twinsync("experiment", "--json", "--no-plots", "--duration", "2", "--arch", "kalman",
                 "--set", "identify.duration_s=30", "--seed", "46", env={"TWINSYNC_CACHE": str(tmp_path)})
    one_error_line(r, "seed 46: identification refused", "would cost the twin")


def test_the_cost_uses_the_fit_alone():
    """The plant's true gain changes nothing in the cost but the data it produced: the same u, y give the same cost
    whatever the configuration says the plant is (its Ts and the controller aside)."""
    found = identification(RunConfig(seed=1))
    from twinsync.studies.identification import fit_checked

    other = RunConfig(seed=1).with_overrides({"plant.m": 0.2, "noise.process_var": 1e-4})
    assert fit_checked(found.trace.u, found.trace.y, other)[2] == found.cost


@pytest.mark.parametrize("value", ["0", "-0.1", "nan"])
def test_max_cost_must_be_positive(value):
    with pytest.raises(ConfigError, match="identify.max_cost"):
        RunConfig().with_overrides({"identify.max_cost": float(value)})


def test_an_experiment_accepting_an_uncertain_identification_warns_in_one_line(tmp_path):
    r = twinsync("experiment", "--json", "--no-plots", "--duration", "2", "--arch", "kalman",
                 "--set", "identify.duration_s=30", "--set", "identify.accept_uncertain=true", "--seed", "46",
                 env={"TWINSYNC_CACHE": str(tmp_path)})
    assert r.returncode == 0, r.stderr
    warned = [ln for ln in r.stderr.splitlines() if "warning" in ln.lower()]
    assert len(warned) == 1 and warned[0].startswith("warning: seed 46: identification accepted uncertain"), r.stderr
