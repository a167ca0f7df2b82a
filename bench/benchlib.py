"""Pieces shared by the benchmark scripts in bench/ (imported as ``benchlib``: the scripts are run as
``python bench/<script>.py``, which puts bench/ on sys.path)."""

from __future__ import annotations

import os
import platform
import subprocess
import sys
import threading
from collections.abc import Callable


def progress_for(name: str) -> Callable[[str], None]:
    """A ``progress(msg)`` that prints ``[name] msg`` to stderr, flushed."""

    def progress(msg: str) -> None:
        print(f"[{name}] {msg}", file=sys.stderr, flush=True)

    return progress


class ChildOutput:
    """Where the launcher relays the services' lines (its ``out``, or sys.stdout while it is made): everything to
    stderr with --verbose, else only the evaluator's once-a-second live line, warnings, errors and the launcher's
    own lines."""

    KEEP = ("evaluator: samples", "launcher:", "warning:", "error:", "Error", "Traceback")

    def __init__(self, verbose: bool):
        self.verbose = verbose
        self._lock = threading.Lock()

    def write(self, s: str) -> int:
        if self.verbose or any(k in s for k in self.KEEP):
            with self._lock:
                sys.stderr.write(s)
        return len(s)

    def flush(self) -> None:
        sys.stderr.flush()

    def isatty(self) -> bool:
        return False


def close_child(proc: subprocess.Popen, timeout_s: float = 10.0) -> None:
    """A child that runs until its stdin closes (an echo): closed, waited for, killed after ``timeout_s``."""
    if proc.stdin:
        proc.stdin.close()
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def host() -> dict:
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    return {"python": platform.python_version(), "cpus": os.cpu_count(), "loadavg_1m": load[0],
            "machine": platform.machine()}


def table(rows: list[tuple[str, ...]]) -> str:
    """Rows as aligned columns (first left, the others right), a dashed rule under the header row."""
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    out = []
    for i, r in enumerate(rows):
        out.append("  ".join(c.ljust(w) if j == 0 else c.rjust(w)
                             for j, (c, w) in enumerate(zip(r, widths, strict=True))).rstrip())
        if i == 0:
            out.append("  ".join("-" * w for w in widths))
    return "\n".join(out)
