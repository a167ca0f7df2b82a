"""The one interface through which a service reaches the bench-only diagnostics: its start-up timeline
(:mod:`twinsync.diagnostics.startup_trace`, ``$TWINSYNC_STARTUP_TRACE``), its real-time stage traces
(:mod:`twinsync.diagnostics.stage_trace`, ``$TWINSYNC_TRACE``), and its body's profile (``$TWINSYNC_PROFILE``) and
CPU seconds (``$TWINSYNC_CPU``). With none of these variables set it keeps and writes nothing:
:meth:`BenchHooks.mark` does nothing, :meth:`BenchHooks.stage_trace` is None and :meth:`BenchHooks.run` calls the
body.
"""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from twinsync.diagnostics.stage_trace import TRACE_ENV, StageTrace
from twinsync.diagnostics.startup_trace import startup_timeline

__all__ = ["BenchHooks"]


class BenchHooks:
    """One service process's bench-only diagnostics: the moments of its timeline and its stage traces, written
    at :meth:`write_traces` and :meth:`close`."""

    def __init__(self, service: str, env: Mapping[str, str] | None = None) -> None:
        env = os.environ if env is None else env
        self.service = service
        self._timeline = startup_timeline(service, env)  # (a no-op timeline unless its variable is set)
        self._trace_folder = env.get(TRACE_ENV) or None
        self._traces: list[StageTrace] = []
        self._profile_dir = env.get("TWINSYNC_PROFILE") or None
        self._cpu_dir = env.get("TWINSYNC_CPU") or None

    def mark(self, moment: str, ns: int | None = None) -> None:
        """Stamp a moment of the start-up timeline (now, or at Unix ns ``ns``); nothing when it is off."""
        self._timeline.mark(moment, ns)

    def stage_trace(self, fields: tuple[str, ...], name: str | None = None) -> StageTrace | None:
        """A trace of this service's real-time stages (None unless ``$TWINSYNC_TRACE`` names a folder), written
        by :meth:`write_traces`; ``name``: a second trace's (default the service's)."""
        if self._trace_folder is None:
            return None
        trace = StageTrace(Path(self._trace_folder), name or self.service, fields)
        self._traces.append(trace)
        return trace

    def write_traces(self) -> None:
        """Write the stage traces (a file that cannot be written: one warning line, and on)."""
        for trace in self._traces:
            try:
                trace.close()
            except OSError as exc:
                print(f"{self.service}: warning: cannot write the stage trace ({exc})", file=sys.stderr, flush=True)

    def close(self) -> None:
        """Write the start-up timeline."""
        self._timeline.close()

    def run(self, body: Callable[..., Any], *args: Any) -> Any:
        """``body(*args)``; under cProfile if ``$TWINSYNC_PROFILE`` names a directory (written to
        <dir>/<service>.prof: ``python -m pstats`` reads it), and with ``$TWINSYNC_CPU`` a directory, the process's
        CPU seconds (user + system, every thread) spent in the body written to <dir>/<service>.cpu.json."""
        profile_dir, cpu_dir = self._profile_dir, self._cpu_dir
        if profile_dir is None and cpu_dir is None:
            return body(*args)
        import cProfile
        import resource

        def cpu_s() -> float:
            r = resource.getrusage(resource.RUSAGE_SELF)
            return r.ru_utime + r.ru_stime

        prof = cProfile.Profile() if profile_dir is not None else None
        cpu0 = cpu_s()
        try:
            return prof.runcall(body, *args) if prof is not None else body(*args)
        finally:
            if prof is not None:
                prof.dump_stats(os.path.join(profile_dir, f"{self.service}.prof"))
            if cpu_dir is not None:
                with open(os.path.join(cpu_dir, f"{self.service}.cpu.json"), "w") as f:
                    json.dump({"cpu_s": cpu_s() - cpu0}, f)
