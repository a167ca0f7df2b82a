"""Independent implementations under node (tests/interop): the npm packages pinned by tests/interop/package-lock.json,
installed with ``npm ci`` into the git-ignored tests/interop/node_modules when missing or stale, then reused. The
``node_modules`` fixture skips (naming why) only when node or npm is absent."""

from __future__ import annotations

import fcntl
import json
import shutil
import subprocess
from pathlib import Path

import pytest

INTEROP = Path(__file__).parent / "interop"
MODULES = INTEROP / "node_modules"
NODE, NPM = shutil.which("node"), shutil.which("npm")


def _installed_ok() -> bool:
    """Whether node_modules holds every package of the lock file at its locked version."""
    locked = json.loads((INTEROP / "package-lock.json").read_text())["packages"]
    for where, entry in locked.items():
        pj = INTEROP / where / "package.json"
        if where and (not pj.is_file() or json.loads(pj.read_text()).get("version") != entry["version"]):
            return False
    return True


@pytest.fixture(scope="session")
def node_modules() -> Path:
    """tests/interop/node_modules as tests/interop/package-lock.json pins it."""
    if NODE is None or NPM is None:
        pytest.skip("node and npm are needed for the interop tests (@mcap/core, @foxglove/ws-protocol)")
    with open(INTEROP / "package-lock.json") as lock:  # two test runs at once: one installs
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not _installed_ok():
            r = subprocess.run([NPM, "ci", "--no-audit", "--no-fund", "--prefix", str(INTEROP)], capture_output=True,
                               text=True, timeout=600)
            assert r.returncode == 0, f"npm ci failed:\n{r.stdout}\n{r.stderr}"
            assert _installed_ok(), "npm ci did not leave the locked versions in tests/interop/node_modules"
    return MODULES
