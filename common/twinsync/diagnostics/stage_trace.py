"""A bench-only diagnostic: each service stamps the stages a real-time packet goes through (Unix ns), so a
benchmark can say where the latency beyond the configured delay goes.

Off unless ``$TWINSYNC_TRACE`` names a folder: then :func:`stage_trace` gives a :class:`StageTrace` that keeps
one row per event in memory (a tuple append: nothing is written on the hot path) and writes them at close as
``<folder>/<service>-<pid>.json`` (``{"service", "fields", "rows"}``). Off, it is None and a shell's
``if trace is not None`` is all it costs.

Stages (field names; every time is ``time.time_ns()`` of the process that stamps it):

- proxy, one row per released copy: ``k``, ``sent`` (the plant's send time, from the message), ``cb`` (the
  proxy's subscriber callback), ``pickup`` (its main thread took the item off the queue), ``due`` (when the
  link model says the copy arrives), ``wake`` (the main loop woke to release it), ``put`` (the cloud frame
  handed to Zenoh) and ``put_done`` (the put returned);
- evaluator, one row per cloud frame: ``k``, ``cb`` (its subscriber callback: the arrival it logs) and
  ``pickup`` (its main thread took the item);
- twin, one row per tick: ``k``, ``due``, ``wake`` (the tick loop's wake-up) and ``done`` (its output put);
- twin-rx, one row per cloud packet the twin takes in: ``k`` and ``cb`` (its subscriber callback): the receipt on
  the control path (the evaluator's is busy logging what the plant sent at the same moment).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

TRACE_ENV = "TWINSYNC_TRACE"


class StageTrace:
    """Rows of stage times for one service, written once at :meth:`close`."""

    def __init__(self, folder: Path, service: str, fields: tuple[str, ...]) -> None:
        self.path = Path(folder) / f"{service}-{os.getpid()}.json"
        self.service = service
        self.fields = fields
        self.rows: list[tuple] = []

    def add(self, *row: int | None) -> None:
        self.rows.append(row)

    def close(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path, "w") as f:
            json.dump({"service": self.service, "fields": list(self.fields), "rows": self.rows}, f)


def stage_trace(service: str, fields: tuple[str, ...], env: dict[str, str] | None = None) -> StageTrace | None:
    """A trace for ``service`` if ``$TWINSYNC_TRACE`` is set (the folder), else None."""
    folder = (os.environ if env is None else env).get(TRACE_ENV)
    return StageTrace(Path(folder), service, fields) if folder else None


def read_traces(folder: Path) -> dict[str, list[dict]]:
    """Every trace file in ``folder``: service -> rows as dicts (several files of a service are concatenated)."""
    out: dict[str, list[dict]] = {}
    for path in sorted(Path(folder).glob("*.json")):
        data = json.loads(path.read_text())
        fields = data["fields"]
        out.setdefault(data["service"], []).extend(dict(zip(fields, row, strict=True)) for row in data["rows"])
    return out


__all__ = ["StageTrace", "TRACE_ENV", "read_traces", "stage_trace"]
