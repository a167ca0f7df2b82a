"""Where Python's bytecode goes when writing it is off (``PYTHONDONTWRITEBYTECODE``, as in many containers and CI
jobs): without it every twinsync process compiles every module it imports from source at every start -- 60-75 ms of
CPU a service (130 the evaluator's), four services on 2 cores. Then the services (and the ``twinsync`` command)
write and read their bytecode under the cache folder (``<cache>/pycache``, twinsync's caches: ``$TWINSYNC_CACHE``,
else ``$XDG_CACHE_HOME/twinsync``, else ``~/.cache/twinsync``), never beside the sources, compiled once per source
version. A ``PYTHONPYCACHEPREFIX`` of the caller's wins (bytecode writing then stays as it is)."""

from __future__ import annotations

import os
import sys
from pathlib import Path


def cache_dir() -> Path:
    """The folder of twinsync's caches (models, noise fits, bounds, bytecode)."""
    if os.environ.get("TWINSYNC_CACHE"):
        return Path(os.environ["TWINSYNC_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "twinsync"


def pycache_dir() -> Path:
    return cache_dir() / "pycache"


def with_bytecode_cache(env: dict[str, str]) -> dict[str, str]:
    """A child process's environment ``env``, bytecode cached when writing it is off and no prefix is given."""
    if not env.get("PYTHONDONTWRITEBYTECODE") or env.get("PYTHONPYCACHEPREFIX"):
        return env
    out = {k: v for k, v in env.items() if k != "PYTHONDONTWRITEBYTECODE"}
    out["PYTHONPYCACHEPREFIX"] = str(pycache_dir())
    return out


def use_bytecode_cache() -> None:
    """The same for this process's imports from now on (a program's entry point only: it changes the interpreter's
    settings)."""
    if sys.dont_write_bytecode and sys.pycache_prefix is None and not os.environ.get("PYTHONPYCACHEPREFIX"):
        sys.pycache_prefix = str(pycache_dir())
        sys.dont_write_bytecode = False


__all__ = ["cache_dir", "pycache_dir", "use_bytecode_cache", "with_bytecode_cache"]
