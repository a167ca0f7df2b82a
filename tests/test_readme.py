"""The README's shell blocks run as written on a copy of the clone (its tracked files), as a newcomer pastes them:
in the clone's folder, with ``.venv/bin`` first on PATH (``source .venv/bin/activate``), every line in one bash
with ``set -e``. The README marks the blocks that are long (installs, real-time runs, the full experiment) with
``<!-- long: why -->`` above them; those are listed, not run. Its quoted error lines are the real ones."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.system import twinsync

ROOT = Path(__file__).resolve().parents[1]
BLOCK = re.compile(r"(?:^<!-- (long[^>]*) -->\n)?^```sh\n(.*?)^```", re.M | re.S)


def readme_blocks() -> list[tuple[str | None, str]]:
    """Each ``sh`` block of the README: (its long note or None, its text)."""
    return [(m.group(1), m.group(2)) for m in BLOCK.finditer((ROOT / "README.md").read_text(encoding="utf-8"))]


def test_the_readme_marks_its_long_blocks_and_leaves_some_to_run():
    blocks = readme_blocks()
    assert len(blocks) >= 8 and any(note is None for note, _ in blocks)
    for note, text in blocks:  # what needs an install or minutes is marked, so the fast ones can run here
        if re.search(r"^make (up|test|install)\b(?!.*CLOCK=lockstep)|pip install|twinsync sweep", text, re.M):
            assert note is not None, text


def _clone(tmp: Path) -> Path:
    """The tracked files in ``tmp/twinsync``, with a ``.venv`` whose twinsync, python and ruff are this test's
    interpreter on the copy's code (its install stamp newer than pyproject.toml: make installs nothing)."""
    files = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout.split(b"\0")
    clone = tmp / "twinsync"
    for name in filter(None, (f.decode() for f in files)):
        src, dst = ROOT / name, clone / name
        dst.parent.mkdir(parents=True, exist_ok=True)
        if src.is_symlink():
            dst.symlink_to(os.readlink(src))
        elif src.is_file():
            shutil.copy2(src, dst)
    bin_ = clone / ".venv" / "bin"
    bin_.mkdir(parents=True)
    env = f'PYTHONPATH="{clone / "common"}" exec "{sys.executable}"'
    for name, run in (("python", ""), ("twinsync", " -m twinsync.services.cli.main"), ("ruff", " -m ruff")):
        (bin_ / name).write_text(f'#!/bin/sh\n{env}{run} "$@"\n')
        (bin_ / name).chmod(0o755)
    (clone / ".venv" / ".installed-stamp").touch()
    return clone


@pytest.mark.parametrize("i", [i for i, (note, _) in enumerate(readme_blocks()) if note is None])
def test_a_readme_block_runs_as_written_on_a_copy_of_the_clone(tmp_path, i):
    clone = _clone(tmp_path)
    text = readme_blocks()[i][1]
    env = {**os.environ, "PATH": f"{clone / '.venv' / 'bin'}{os.pathsep}{os.environ['PATH']}"}
    env.pop("PYTHONPATH", None)
    r = subprocess.run(["bash", "-e", "-c", text], cwd=clone, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, f"README block:\n{text}\n--- stdout:\n{r.stdout[-3000:]}\n--- stderr:\n{r.stderr[-3000:]}"
    assert "Traceback" not in r.stdout + r.stderr


def test_the_readmes_quoted_config_error_is_the_real_one():
    quoted = re.search(r"`(error: twinsync up: network\.dleay: [^`]*)`", (ROOT / "README.md").read_text()).group(1)
    r = twinsync("up", "--set", "network.dleay=0.1")
    assert r.returncode == 2 and r.stderr.strip() == quoted
