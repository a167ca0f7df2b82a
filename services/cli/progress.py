"""One progress display for everything that takes more than a few seconds (identification, seeds, replays,
a running system): on a terminal a rich progress line that updates in place, with other output printed above
it; piped (CI, a file), plain lines, at most one a second, and always the last one. Progress goes to stderr so
that stdout holds only results (``--json``)."""

from __future__ import annotations

import sys
import threading
import time
from typing import TextIO


class Progress:
    """``update(done, total, status)`` as work advances; ``print(text)`` for any other line."""

    def __init__(self, description: str, total: float | None = None, stream: TextIO | None = None,
                 live: bool | None = None, min_interval_s: float = 1.0):
        self.stream = stream or sys.stderr
        self.description = description
        self.total = total
        self.live = self.stream.isatty() if live is None else live
        self.min_interval_s = min_interval_s
        self._last_plain: float | None = None  # monotonic s of the last plain line (None: none yet)
        self._pending: str | None = None
        self._lock = threading.Lock()
        self._bar = None
        self._task = None

    def __enter__(self) -> Progress:
        if self.live:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn
            from rich.progress import Progress as RichProgress

            self._bar = RichProgress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                                     TimeElapsedColumn(), TextColumn("{task.fields[status]}"),
                                     console=Console(file=self.stream, force_terminal=True), transient=False)
            self._bar.start()
            self._task = self._bar.add_task(self.description, total=self.total, status="")
        return self

    def __exit__(self, *_exc: object) -> None:
        if self._bar is not None:
            self._bar.stop()
        elif self._pending is not None:
            self._write(self._pending)
            self._pending = None

    def update(self, done: float, total: float | None = None, status: str = "") -> None:
        if total is not None:
            self.total = total
        with self._lock:
            if self._bar is not None:
                self._bar.update(self._task, completed=done, total=self.total, status=status)
                return
            of = f"/{self.total:g}" if self.total else ""
            line = f"{self.description} {done:g}{of}" + (f" | {status}" if status else "") + "\n"
            now = time.monotonic()
            finished = self.total is not None and done >= self.total
            if finished or self._last_plain is None or now - self._last_plain >= self.min_interval_s:
                self._last_plain = now
                self._pending = None
                self._write(line)
            else:
                self._pending = line

    def print(self, text: str) -> None:
        """A line of other output (it keeps its own newline)."""
        with self._lock:
            if self._bar is not None:
                self._bar.console.print(text.rstrip("\n"), markup=False, highlight=False, soft_wrap=True)
            else:
                self._write(text if text.endswith("\n") else text + "\n")

    def _write(self, text: str) -> None:
        self.stream.write(text)
        self.stream.flush()
