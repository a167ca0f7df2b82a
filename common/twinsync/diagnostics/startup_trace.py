"""A bench-only timeline of a service's start-up and end: ``time.time_ns()`` stamps (Unix ns) of the moments a
process goes through, so a benchmark can say where the time outside the data phase goes.

Off unless ``$TWINSYNC_STARTUP_TRACE`` names a folder: then :func:`startup_timeline` gives a :class:`Timeline`
that keeps the first stamp of each moment in memory and writes them at :meth:`Timeline.close` as
``<folder>/<service>-<pid>.json`` (``{"service", "pid", "stamps": {moment: Unix ns}, "cpu": {moment: the
process's CPU ns}}``). Off, it is a
:class:`NoTimeline`, whose ``mark`` does nothing.

Moments (in the order a service meets them; the launcher's ``spawn`` and ``exit`` are its own):

- ``python``: the interpreter is up (``twinsync.services`` imported, before the service's own imports), or, for a
  service forked from the fork server, its fork (the server's own timeline, ``fork_server``, has ``python`` and
  ``imported``: its imports done);
- ``imported``: the service's module imported (its ``main`` runs);
- ``configured``: flags parsed, the run configuration built and checked;
- ``session``: its Zenoh session open;
- ``announced``: its subscribers declared and its liveliness token too;
- ``peers``: every peer it waits for seen alive;
- ``start``: the plant published the run's start; the others took it;
- ``complete``: the evaluator took the run's last message (its backlog worked off);
- ``finished``: the run's end as this service sees it (the evaluator sent ``done``; the plant got it);
- ``returned``: the service's body returned (the evaluator printed its table);
- ``closed``: its session closed (the MCAP file finished before); the process then exits.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

STARTUP_TRACE_ENV = "TWINSYNC_STARTUP_TRACE"
MOMENTS = ("python", "imported", "configured", "session", "announced", "peers", "start", "complete", "finished",
           "returned", "closed")


class NoTimeline:
    """The timeline when tracing is off: nothing kept, nothing written."""

    def mark(self, moment: str, ns: int | None = None) -> None:
        pass

    def close(self) -> None:
        pass


class Timeline(NoTimeline):
    """The first stamp (Unix ns) of each moment of one process, written once at :meth:`close`."""

    def __init__(self, folder: Path, service: str) -> None:
        self.path = Path(folder) / f"{service}-{os.getpid()}.json"
        self.service = service
        self.stamps: dict[str, int] = {}
        self.cpu: dict[str, int] = {}  # the process's CPU ns (user + system, every thread) at each moment

    def mark(self, moment: str, ns: int | None = None) -> None:
        """Stamp ``moment`` now (or at ``ns``, its CPU time unknown), unless it was stamped before."""
        if moment not in self.stamps:
            self.stamps[moment] = time.time_ns() if ns is None else ns
            if ns is None:
                self.cpu[moment] = time.process_time_ns()

    def close(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path, "w") as f:
            json.dump({"service": self.service, "pid": os.getpid(), "stamps": self.stamps, "cpu": self.cpu}, f)


def startup_timeline(service: str, env: dict[str, str] | None = None) -> NoTimeline:
    """A :class:`Timeline` for ``service`` if ``$TWINSYNC_STARTUP_TRACE`` is set (the folder), else a no-op."""
    folder = (os.environ if env is None else env).get(STARTUP_TRACE_ENV)
    return Timeline(Path(folder), service) if folder else NoTimeline()


def read_timelines(folder: Path, what: str = "stamps") -> dict[str, dict[str, int]]:
    """Every timeline in ``folder``: service -> its stamps (``what="cpu"``: its CPU times), a restarted
    service's of its last process."""
    out: dict[str, dict[str, int]] = {}
    for path in sorted(Path(folder).glob("*.json"), key=lambda p: p.stat().st_mtime_ns):
        data = json.loads(path.read_text())
        out[data["service"]] = {k: int(v) for k, v in data.get(what, {}).items()}
    return out


__all__ = ["MOMENTS", "NoTimeline", "STARTUP_TRACE_ENV", "Timeline", "read_timelines", "startup_timeline"]
