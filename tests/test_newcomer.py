"""Each rough edge a newcomer hit on a fresh clone (issue 7, "Newcomer defects"), as a test that failed before."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from tests.system import one_line_error, twinsync
from twinsync.config import RunConfig
from twinsync.logs.export import export_experiment, export_trace
from twinsync.logs.mcap_log import read_log
from twinsync.plant.loop import LocalLoop, simulate
from twinsync.report.table import format_table
from twinsync.scoring.result import TwinMetrics
from twinsync.studies.experiment import mean_over_seeds, run_experiment
from twinsync.twins import ARCHITECTURES

ROOT = Path(__file__).parent.parent


@pytest.fixture(scope="module")
def lockstep_log(tmp_path_factory, model_seed0):
    """A complete run log of the lockstep layout (exported from the in-process run)."""
    res = run_experiment(RunConfig(seed=0, clock="lockstep").with_overrides({"scenario.duration_s": 5.0}),
                         model_seed0, ("kalman",))
    return export_experiment(res, "kalman", tmp_path_factory.mktemp("log") / "run.mcap", clock="lockstep")


@pytest.mark.parametrize("args,needle", [
    (["up", "--log", "/proc/x.mcap"], "/proc/x.mcap"),
    (["up", "--duration", "0"], "scenario.duration_s"),
    (["up", "--scenario", "nosuch"], "nosuch"),
    (["up", "--loss", "2"], "--loss"),
    (["experiment", "--plot-dir", "/proc/foo"], "/proc/foo"),
])
def test_bad_input_is_refused_before_anything_launches(tmp_path, args, needle):
    r = twinsync(*args, cwd=tmp_path)
    one_line_error(r, needle)
    assert "plant|" not in r.stdout + r.stderr  # no service was started
    assert not (tmp_path / "runs").exists()


@pytest.fixture(scope="module")
def lockstep_up(tmp_path_factory, model_file):
    """A real lockstep `twinsync up --json` (four service processes) and its output."""
    log = tmp_path_factory.mktemp("up") / "up.mcap"
    r = twinsync("up", "--clock", "lockstep", "--duration", "3", "--model", str(model_file), "--log", str(log),
                 "--json", timeout=180)
    assert r.returncode == 0, r.stderr
    return log, r


def test_up_json_has_the_log_and_the_live_lines_name_each_service_once(lockstep_up):
    log, r = lockstep_up
    out = json.loads(r.stdout)
    assert out["log"] == str(log) and out["complete"] is True and out["samples"] == 300
    text = r.stderr
    for name in ("plant", "proxy", "twin", "evaluator"):
        assert re.search(rf"^{name}\s*\| ", text, re.M), text  # the launcher's prefix ...
        assert not re.search(rf"^{name}\s*\| {name}: ", text, re.M), text  # ... and not the service's again


def test_lockstep_logs_span_the_runs_virtual_time(lockstep_up):
    log, _ = lockstep_up
    data = read_log(str(log))
    times = [t for t, _, _ in data.messages("/twin")]
    pub = [p for _, p, _ in data.messages("/twin")]
    assert max(times) - min(times) == round(299 * 0.01 * 1e9)  # 3 s of samples, not the ~0.3 s it took
    assert max(pub) - min(pub) < max(times) - min(times)  # the wall-clock times are kept as publish times


def test_error_messages_are_a_wire_type(lockstep_up):
    log, _ = lockstep_up
    _, _, obj = read_log(str(log)).messages("/error")[0]
    assert obj["type"] == "error" and obj["v"] == 1 and obj["plant"] == "p0"
    from twinsync.wire.messages import ErrorSample, from_obj

    assert isinstance(from_obj(obj, ErrorSample), ErrorSample)


def test_report_says_a_run_is_partial(tmp_path, model_file):
    import signal
    import time

    log = tmp_path / "cut.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "twinsync.services.cli.main", "up", "--clock", "realtime",
                             "--duration", "30", "--model", str(model_file), "--log", str(log)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    for line in proc.stdout:  # wait until the run is live, then Ctrl-C it
        if "samples " in line and "/3000" in line and not line.rstrip().endswith(" 0/3000"):
            break
    time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    proc.communicate(timeout=30)
    r = twinsync("report", str(log))
    assert r.returncode == 0, r.stderr
    assert r.stdout.count("partial run") == 1 and "of 3000 samples" in r.stdout  # warned once; exit 0: scored
    r = twinsync("report", str(log), "--json")
    assert json.loads(r.stdout)["complete"] is False


def test_replay_of_a_realtime_log_on_the_cloud_stream_is_refused_up_front(tmp_path, model_file):
    log = tmp_path / "rt.mcap"
    r = twinsync("up", "--clock", "realtime", "--duration", "1", "--model", str(model_file), "--log", str(log),
                 "--json", timeout=120)
    assert r.returncode == 0, r.stderr
    r = twinsync("replay", str(log), "--stream", "cloud", cwd=tmp_path)
    one_line_error(r, "real-time", "--stream uplink")
    assert not (tmp_path / "runs").exists()


def test_replay_speed_in_lockstep_is_refused(tmp_path, lockstep_log):
    one_line_error(twinsync("replay", str(lockstep_log), "--speed", "10", cwd=tmp_path), "--speed", "lockstep")


def test_identify_from_a_paper_scenario_log_is_refused(tmp_path):
    cfg = RunConfig(seed=0)
    trace = simulate(LocalLoop.of_run(cfg), cfg.n_samples)
    log = export_trace(trace, tmp_path / "paper.mcap", config=cfg)
    r = twinsync("identify", "--from", str(log), "-o", str(tmp_path / "m.json"))
    assert r.returncode != 0 and "Traceback" not in r.stderr
    assert not (tmp_path / "m.json").exists()


def test_replay_writes_nothing_beside_its_output(tmp_path, lockstep_log):
    out = tmp_path / "elsewhere" / "out.mcap"
    work = tmp_path / "cwd"
    work.mkdir()
    r = twinsync("replay", str(lockstep_log), "--log", str(out), "--json", cwd=work)
    assert r.returncode == 0, r.stderr
    assert out.is_file() and list(work.iterdir()) == []
    assert sorted(p.name for p in out.parent.iterdir()) == ["out.mcap"]


def test_identify_never_overwrites_a_model_silently(tmp_path):
    (tmp_path / "model.json").write_text("mine")
    one_line_error(twinsync("identify", cwd=tmp_path), "model.json", "--force")
    assert (tmp_path / "model.json").read_text() == "mine"


def test_arch_all_means_all_and_paper_the_three(model_file):
    r = twinsync("experiment", "--model", str(model_file), "--json", "--no-plots", "--duration", "3")
    assert set(json.loads(r.stdout)["architectures"]) == set(ARCHITECTURES) >= {
        "controller-copy", "kalman", "kalman-nowcast", "pid-tracking", "pid-feedforward"}
    r = twinsync("experiment", "--model", str(model_file), "--json", "--no-plots", "--duration", "3", "--arch",
                 "paper")
    assert list(json.loads(r.stdout)["architectures"]) == ["controller-copy", "kalman", "pid-tracking"]


def test_settling_over_seeds_is_the_mean_of_those_that_settled():
    def run(s):
        m = TwinMetrics(mean_abs_error_true=0.01, mean_abs_error_measured=0.02, rms_error_true=0.01,
                        rms_error_measured=0.02, max_abs_error_after_25s_true=0.02, settling_time_s=s,
                        settling_time_robust_s=3.0, settling_time_measured_s=None, settling_time_robust_measured_s=None)
        return {"architectures": {"kalman": m}}

    mean = mean_over_seeds([run(10.0), run(None), run(20.0)])["kalman"]
    assert mean["settling_time_s"] == 15.0 and mean["settled_runs"] == 2
    assert mean_over_seeds([run(None)])["kalman"]["settling_time_s"] is None
    row = {"architectures": {"kalman": {
        "mean_abs_error_true": 0.01, "mean_abs_error_measured": 0.02, "rms_error_true": 0.01,
        "max_abs_error_after_25s_true": 0.02, "settling_time_s": 15.0, "settled_runs": 2,
        "settling_time_robust_s": 3.0, "settled_runs_robust": 3}}}
    text = format_table(row, seeds=3)
    assert "15.00 s (2/3)" in text and "3.00 s (3/3)" in text


def test_version_help_and_a_fast_light_start():
    r = twinsync("--version")
    assert r.returncode == 0 and r.stdout.startswith("twinsync ")
    code = ("import sys, contextlib, io\nfrom twinsync.services.cli.main import main\n"
            "with contextlib.redirect_stdout(io.StringIO()), contextlib.suppress(SystemExit):\n    main(['--help'])\n"
            "heavy = [m for m in ('scipy', 'zenoh', 'matplotlib', 'filterpy', 'control', 'mcap') if m in sys.modules]\n"
            "print(heavy)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]", out  # `twinsync --help` imports none of the numerical or transport packages


@pytest.mark.parametrize("service", ["plant", "proxy", "twin", "evaluator", "replay"])
def test_service_help_describes_it_in_whole_sentences(service):
    r = subprocess.run([sys.executable, "-m", f"twinsync.services.single.{service}", "--help"], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0
    desc = r.stdout.split("\n\n")[1].strip()
    assert desc.startswith(f"{service} service") and desc.endswith("."), desc


def test_arch_help_lists_the_names():
    r = twinsync("experiment", "--help")
    text = re.sub(r"-\s+", "-", re.sub(r"\s+", " ", r.stdout))  # argparse wraps lines at hyphens
    for name in ("controller-copy", "kalman", "pid-tracking", "kalman-nowcast", "paper", "all"):
        assert name in text


def test_the_model_is_identified_once_per_configuration(tmp_path):
    env = {"TWINSYNC_CACHE": str(tmp_path / "cache")}
    args = ("experiment", "--json", "--no-plots", "--duration", "2", "--arch", "kalman",
            "--set", "identify.duration_s=60", "--set", "identify.accept_uncertain=true", "--seed", "3")
    first = twinsync(*args, env=env)
    second = twinsync(*args, env=env)
    assert first.returncode == 0 and second.returncode == 0
    assert json.loads(first.stdout)["architectures"] == json.loads(second.stdout)["architectures"]
    assert len(list((tmp_path / "cache" / "models").glob("*.json"))) == 1
    other = twinsync(*args[:-1], "4", env=env)  # another seed: another model
    assert other.returncode == 0 and len(list((tmp_path / "cache" / "models").glob("*.json"))) == 2


def test_figures_are_named_by_the_configuration_and_a_rerun_replaces_its_own(tmp_path, model_file):
    """The same configuration twice: its two figures, replaced (no -2 pile-up); another configuration (its file's
    name and digest) beside them, titled by it."""
    names = []
    for config in ([], [], ["--config", str(ROOT / "configs" / "beam-2m.toml")]):
        r = twinsync("experiment", "--model", str(model_file), "--duration", "3", "--arch", "paper", "--plot-dir",
                     str(tmp_path), "--json", *config)
        assert r.returncode == 0, r.stderr
        names.append([Path(p).name for p in json.loads(r.stdout)["plots"]])
    assert names[0] == names[1] and re.fullmatch(r"fig5_outputs_default-[0-9a-f]{8}\.png", names[0][0]), names
    assert re.fullmatch(r"fig6_errors_beam-2m-[0-9a-f]{8}\.png", names[2][1]), names
    assert sorted(p.name for p in tmp_path.glob("*.png")) == sorted(names[0] + names[2])


def test_readme_says_how_to_reach_the_command():
    text = (ROOT / "README.md").read_text()
    assert ".venv/bin/twinsync" in text and "source .venv/bin/activate" in text


def _readme_python_example() -> list[str]:
    """The lines of the README's one ``python`` code block."""
    blocks = re.findall(r"^```python\n(.*?)^```", (ROOT / "README.md").read_text(encoding="utf-8"), re.M | re.S)
    assert len(blocks) == 1, "the README has one Python example"
    return blocks[0].splitlines()


def test_the_readme_python_example_is_the_package_docstrings():
    import twinsync

    doc = [line.strip() for line in twinsync.__doc__.splitlines() if line.startswith("    ")]
    assert _readme_python_example() == doc  # the five lines, word for word (twinsync.report.plots included)


def test_the_readme_python_example_runs_as_written(tmp_path):
    """Run from a folder with the clone's configs/ (as from the clone's root), the example writes its figure."""
    (tmp_path / "configs").symlink_to(ROOT / "configs")
    code = "\n".join(_readme_python_example())
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "fig5.png").stat().st_size > 10_000


def test_progress_is_one_line_in_place_on_a_terminal_and_few_plain_lines_when_piped():
    import io

    from twinsync.services.cli.progress import Progress

    piped = io.StringIO()
    with Progress("samples", total=5000, stream=piped, live=False, min_interval_s=3600) as bar:
        for i in range(0, 5001, 100):
            bar.update(i, status=f"mean|e| {i}")
        bar.print("plant    | a line of other output\n")
    lines = piped.getvalue().splitlines()
    assert lines[0] == "samples 0/5000 | mean|e| 0" and lines[-2:] == [
        "samples 5000/5000 | mean|e| 5000", "plant    | a line of other output"]
    assert len(lines) == 3  # the first, the last (finished), the other line: not one per update
    tty = io.StringIO()
    with Progress("samples", total=5000, stream=tty, live=True) as bar:
        for i in range(0, 5001, 100):
            bar.update(i)
    out = tty.getvalue()
    assert "5000/5000" in out and "\x1b[" in out  # rich redraws the line in place (cursor control)
    assert out.count("\n") < 10


def test_the_live_line_drops_fields_by_priority_to_fit_the_terminal():
    from types import SimpleNamespace

    from twinsync.nodes.evaluator_node import EvaluatorNode, Live
    from twinsync.services.cli.progress import fit_line
    from twinsync.services.runtime.launcher import PROGRESS

    node = EvaluatorNode.__new__(EvaluatorNode)  # the evaluator's own line (as the launcher reads it), of these figures
    node.live = lambda: Live(1234, 5000, 0.0073, 0.025, 40.0, False, 0)
    node.lateness = {"plant": SimpleNamespace(late_ticks=0), "twin": SimpleNamespace(late_ticks=3)}
    status = PROGRESS.match(node.live_line()).group(3)
    lines = {w: fit_line("samples", 1234, 5000, 72.4, status, w) for w in (80, 120, 200)}
    assert lines[80] == "samples 1234/5000 | 1:12 | mean|e| 0.0073 m | loss seen 2.5% | twin lag 40 ms"
    assert lines[120] == lines[80] + " | alarms 0 | late ticks plant 0 twin 3"
    assert lines[200] == lines[120].replace(" | ", " " + "━" * 10 + "─" * 30 + " | ", 1)  # room for the bar too
    assert all(len(line) < w for w, line in lines.items())
    assert fit_line("samples", 1234, 5000, 72.4, status, 40) == "samples 1234/5000 | 1:12"  # whole fields only
    assert fit_line("identifying (seed 0, 60 s experiment)", 12, 6000, 1, "", 20) == "identifying (seed …"


def test_identification_shows_progress(tmp_path):
    r = twinsync("identify", "--duration", "60", "--accept-uncertain", "-o", str(tmp_path / "m.json"))
    assert r.returncode == 0, r.stderr
    assert "identifying" in r.stderr and "6000/6000" in r.stderr


def test_the_python_api_in_five_lines(tmp_path):
    code = f"""
import sys
import twinsync
assert "scipy" not in sys.modules  # import twinsync is light
cfg = twinsync.load_config("{ROOT / 'configs' / 'beam-2m.toml'}", {{"scenario.duration_s": 5.0}})
res = twinsync.run(cfg, ("kalman",))
print(res.trace.t.shape[0], res.metrics["kalman"]["mean_abs_error_true"] < 0.05, res.trace.beam["samples_off_beam"])
twinsync.report.plots.plot_outputs("{tmp_path / 'fig5.png'}", res.trace.t, res.trace.r,
                            {{a: r.y_twin for a, r in res.runs.items()}})
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["500", "True", "0"]
    assert (tmp_path / "fig5.png").stat().st_size > 10_000
