import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.system import one_line_error, twinsync


@pytest.mark.parametrize(
    "args, needle",
    [
        (["experiment", "--arch", "quantum"], "unknown architecture 'quantum'"),
        (["experiment", "--delay", "-0.1"], "--delay"),
        (["experiment", "--loss", "1.0"], "[0, 1)"),
        (["experiment", "--loss", "-0.2"], "--loss"),
        (["experiment", "--loss", "100%"], "`twinsync net set loss=100%` cuts a running one"),
        (["experiment", "--loss", "ten"], "a probability (0.1) or a percentage (10%)"),
        (["experiment", "--model", "/nonexistent/model.json"], "not found"),
        (["experiment", "--seed", "abc"], "--seed"),
        (["bogus"], "invalid choice"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(args, needle):
    one_line_error(twinsync(*args), needle)


@pytest.mark.parametrize("text", ["10%", "0.1", "2.5%", "0"])
def test_loss_is_read_by_one_parser_on_the_command_line_and_in_net_set(text):
    from twinsync.link.netem import parse_assignments
    from twinsync.services.cli.run_args import FLAG_TYPES

    assert FLAG_TYPES["loss"](text) == parse_assignments([f"loss={text}"])["loss"]


def test_corrupt_model_file_is_one_line_and_exit_2(tmp_path):
    bad = tmp_path / "model.json"
    bad.write_text("{garbage")
    one_line_error(twinsync("experiment", "--model", str(bad)), "not valid JSON")


def test_identify_then_experiment_json(tmp_path):
    model = tmp_path / "model.json"
    r = twinsync("identify", "--seed", "0", "-o", str(model), "--json")
    assert r.returncode == 0, r.stderr
    assert abs(json.loads(r.stdout)["gain_error"]) < 0.05
    poles = json.loads(r.stdout)["poles"]  # numbers, [re, im] each
    assert len(poles) == 2 and all(len(p) == 2 and all(isinstance(x, float) for x in p) for p in poles)
    r = twinsync("experiment", "--model", str(model), "--duration", "20", "--json", "--plot-dir",
                 str(tmp_path / "plots"))
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    for arch in ("controller-copy", "kalman", "pid-tracking"):
        m = out["architectures"][arch]
        for key in ("mean_abs_error_true", "mean_abs_error_measured", "rms_error_true", "settling_time_s",
                    "settling_time_robust_s"):
            assert key in m
    assert out["acceleration_gain"] < 0 and out["bound"]["mean_abs_predicted"] > 0
    assert all((tmp_path / "plots" / p.split("/")[-1]).stat().st_size > 1000 for p in out["plots"])


def test_help_everywhere():
    for args in (["--help"], ["experiment", "--help"], ["identify", "--help"]):
        r = twinsync(*args)
        assert r.returncode == 0 and "usage" in r.stdout


_ROOT = Path(__file__).resolve().parent.parent
_CONFIGS = sorted(p.name for p in (_ROOT / "configs").glob("*.toml"))
_PROFILES = sorted(p.stem for p in (_ROOT / "configs" / "net").glob("*.toml"))


@pytest.mark.parametrize("config, net", [(c, "paper") for c in _CONFIGS] + [("paper.toml", n) for n in _PROFILES
                                                                             if n != "paper"])
def test_experiment_over_seeds_on_every_example_config_and_net_profile(config, net, tmp_path):
    """``experiment --seeds 2`` (the mean over seeds) on every example configuration and every built-in link: a
    mean of every number of the bound, its texts kept (a netem link's approximation note crashed the mean)."""
    duration = "35" if config.startswith("fault-") else "4"  # the faults come at 30 s
    r = twinsync("experiment", "--config", str(_ROOT / "configs" / config), "--net", net, "--seeds", "2",
                 "--duration", duration, "--no-plots", "--json", "--arch", "paper")
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout)
    bounds = [run["bound"] for run in out["runs"]]
    assert out["seeds"] == [0, 1] and set(out["mean"]["bound"]) == set(bounds[0])
    for key, value in out["mean"]["bound"].items():
        if isinstance(value, str):
            assert value == bounds[0][key]
        elif value is not None:
            present = [b[key] for b in bounds if b[key] is not None]
            assert value == pytest.approx(sum(present) / len(present))


def test_json_into_a_closed_pipe_exits_quietly():
    """``twinsync config show --json | head -0``: the reader is gone before the first write; no traceback."""
    proc = subprocess.Popen([sys.executable, "-m", "twinsync.services.cli.main", "config", "show", "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    proc.stdout.close()
    err = proc.stderr.read()
    assert proc.wait(timeout=60) == 0 and "Traceback" not in err and "BrokenPipe" not in err, err


def test_failed_services_are_said_without_python_reprs(capsys):
    from twinsync.services.cli.args import codes_text, failed_services_exit

    assert codes_text({"evaluator": 0, "twin": 1}) == "evaluator 0, twin 1"
    assert failed_services_exit({"evaluator": 0, "twin": 1, "plant": 2}, "run.mcap") == 1
    assert capsys.readouterr().err.strip() == "up: services failed: twin 1, plant 2"


def test_experiment_says_identifying_only_when_it_identifies(tmp_path):
    cache = {"TWINSYNC_CACHE": str(tmp_path / "cache")}
    argv = ("experiment", "--duration", "2", "--no-plots", "--arch", "II")
    first, again = twinsync(*argv, env=cache), twinsync(*argv, env=cache)
    assert first.returncode == 0 and again.returncode == 0, first.stderr + again.stderr
    assert "seed 0: identifying (cached for next time)" in first.stderr, first.stderr
    assert "model from the cache" not in first.stderr, first.stderr
    assert "seed 0: model from the cache; running 1 architecture" in again.stderr, again.stderr
    assert "identifying" not in again.stderr, again.stderr


def test_experiment_over_seeds_prints_a_line_per_seed_then_the_means(tmp_path):
    argv = ("experiment", "--seeds", "3", "--duration", "3", "--no-plots", "--arch", "paper")
    r, js = twinsync(*argv), twinsync(*argv, "--json")
    assert r.returncode == 0 and js.returncode == 0, r.stderr + js.stderr
    runs = json.loads(js.stdout)["runs"]
    lines = r.stdout.splitlines()
    for run in runs:
        best = run["bound_ratio"]["best"]
        line = (f"  seed {run['seed']}: {run['packets_lost']} packets lost; best {best}, "
                f"mean|e| {run['architectures'][best]['mean_abs_error_true']:.4f} m")
        assert line in lines, r.stdout
    assert r.stdout.count("architecture ") == 1 and "mean over 3 seeds (0..2)" in r.stdout, r.stdout  # one table
    assert len(lines) < 40, r.stdout
