"""One progress display for everything that takes more than a few seconds (identification, seeds, replays,
a running system): on a terminal a rich progress line that updates in place, with other output printed above
it, fitted to the terminal's width (:func:`fit_line`); piped (CI, a file), plain lines, at most one a second,
and always the last one. Progress goes to stderr so that stdout holds only results (``--json``)."""

from __future__ import annotations

import sys
import threading
import time
from typing import TextIO

SEP = " | "
BAR_COLUMNS = (10, 40)  # the bar's width: at least, at most (narrower: no bar)


def fit_line(description: str, done: float, total: float | None, elapsed_s: float, status: str, columns: int) -> str:
    """The progress line for a terminal ``columns`` wide (its last column left free): ``description done/total``,
    the elapsed time (m:ss), then the fields of ``status`` (``" | "``-separated, most important first). Fields go
    from the last while the line is too wide (none kept after one dropped); with every field in, a bar fills the
    room left; the first field alone is cut."""
    width = columns - 1
    fields = [f"{description} {_count(done)}" + (f"/{_count(total)}" if total else ""), _clock(elapsed_s),
              *(f for f in status.split(SEP) if f)]
    kept: list[str] = []
    for f in fields:
        if len(SEP.join([*kept, f])) > width:
            break
        kept.append(f)
    if not kept:
        return fields[0][: max(width - 1, 0)] + "…"
    room = width - len(SEP.join(kept)) - 1
    if total and len(kept) == len(fields) and room >= BAR_COLUMNS[0]:
        n = min(room, BAR_COLUMNS[1])
        filled = round(n * min(max(done / total, 0.0), 1.0))
        kept[0] += " " + "━" * filled + "─" * (n - filled)
    return SEP.join(kept)


def _count(x: float) -> str:
    return f"{int(x)}" if float(x).is_integer() else f"{x:g}"


def _clock(s: float) -> str:
    m, sec = divmod(int(s), 60)
    return f"{m // 60}:{m % 60:02d}:{sec:02d}" if m >= 60 else f"{m}:{sec:02d}"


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
            from rich.progress import Progress as RichProgress
            from rich.progress import ProgressColumn
            from rich.text import Text

            console = Console(file=self.stream, force_terminal=True)

            class Fitted(ProgressColumn):  # the whole line, fitted to the terminal's width at each refresh
                def render(self, task) -> Text:
                    return Text(fit_line(task.description, task.completed, task.total, task.elapsed or 0.0,
                                         task.fields["status"], console.width), no_wrap=True)

            self._bar = RichProgress(Fitted(), console=console, transient=False)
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
