"""Bounded configuration input (issue 21, item 6): files built to exhaust the parser or flood a message are refused
with one short line and exit 2 -- by the command, before anything starts, and by a service started alone -- never a
traceback."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from tests.system import one_line_error, twinsync
from twinsync.config import MAX_ID, ConfigError, RunConfig, load_config
from twinsync.toml_input import MAX_DEPTH, MAX_STRING, check_bounds

MB10 = 10_000_000
BOMBS = {  # file -> (its text, what the one line says)
    "arrays": ("a = " + "[" * 100_000 + "]" * 100_000 + "\n", "nests arrays or tables too deeply"),
    "tables": ("a = " + "{b = " * 3000 + "1" + "}" * 3000 + "\n", "nests arrays or tables too deeply"),
    "namespace": (f'namespace = "{"n" * MB10}"\n', f"namespace: a string of {MB10} characters"),
    "arch": (f'[twin]\narch = "{"x" * MB10}"\n', f"twin.arch: a string of {MB10} characters"),
    "key": (f'[twin]\n{"k" * MB10} = 1\n', f"twin: a key of {MB10} characters"),
    "depth": ("seed = " + "[" * (MAX_DEPTH + 2) + "]" * (MAX_DEPTH + 2) + "\n", "nested more than"),
    "id": (f'plant_id = "{"p" * (MAX_ID + 1)}"\n', f"plant_id: {MAX_ID + 1} characters: at most {MAX_ID}"),
}
MAX_LINE = 300  # characters of the one line (the file's path in it too)


@pytest.fixture(scope="module")
def bombs(tmp_path_factory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("bombs")
    out = {}
    for name, (text, _) in BOMBS.items():
        out[name] = folder / f"{name}.toml"
        out[name].write_text(text)
    return out


@pytest.mark.parametrize("name", sorted(BOMBS))
def test_a_config_bomb_is_one_short_line_exit_2(bombs, name, tmp_path):
    line = one_line_error(twinsync("up", "--config", str(bombs[name]), cwd=tmp_path), BOMBS[name][1])
    assert len(line) <= MAX_LINE, line
    assert not any(tmp_path.iterdir())  # refused before anything is made (no runs/, no log)
    line = one_line_error(twinsync("config", "show", "--config", str(bombs[name])), BOMBS[name][1])
    assert len(line) <= MAX_LINE, line


@pytest.mark.parametrize("name", ["arrays", "namespace"])
def test_a_service_started_alone_refuses_a_bomb_in_one_line(bombs, name):
    r = subprocess.run([sys.executable, "-m", "twinsync.services.single.plant", "--config", str(bombs[name])],
                       capture_output=True, text=True, timeout=120)
    line = one_line_error(r, "plant: error: ", BOMBS[name][1])
    assert len(line) <= MAX_LINE, line


@pytest.mark.parametrize("flag", ["--scenario", "--net"])
def test_scenario_and_profile_files_are_bounded_too(bombs, flag, tmp_path):
    for name in ("arrays", "tables"):
        one_line_error(twinsync("up", flag, str(bombs[name]), cwd=tmp_path), "nests arrays or tables too deeply")


def test_a_fleet_file_is_bounded_too(bombs, tmp_path):
    one_line_error(twinsync("up", "--fleet", str(bombs["tables"]), cwd=tmp_path), "nests arrays or tables too deeply")


def test_a_model_file_bomb_is_one_line(tmp_path):
    bomb = tmp_path / "model.json"
    bomb.write_text("[" * 100_000 + "]" * 100_000)
    one_line_error(twinsync("up", "--model", str(bomb), cwd=tmp_path), "nests arrays or objects too deeply")


def test_an_override_is_bounded_and_a_long_value_is_cut_in_the_message():
    with pytest.raises(ConfigError, match=f"a string of {MAX_STRING + 1} characters"):
        RunConfig().with_overrides({"twin.arch": "x" * (MAX_STRING + 1)})
    with pytest.raises(ConfigError) as err:
        RunConfig().with_overrides({"twin.arch": "y" * MAX_STRING})
    assert len(str(err.value)) < MAX_LINE and "yyy..." in str(err.value)
    with pytest.raises(ConfigError, match="nested more than"):
        nested: list = [1]
        for _ in range(MAX_DEPTH):
            nested = [nested]
        check_bounds({"a": nested}, "")


def test_a_file_larger_than_the_bound_is_not_read(tmp_path, monkeypatch):
    import twinsync.toml_input as toml_input

    path = tmp_path / "big.toml"
    path.write_text("seed = 1\n" + "# padding\n" * 200)
    monkeypatch.setattr(toml_input, "MAX_TOML_BYTES", 1000)
    with pytest.raises(ConfigError, match="big.toml is 2009 bytes: at most 1000 are read"):
        load_config(path)
