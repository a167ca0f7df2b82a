"""How a service ends: SIGINT/SIGTERM as a :class:`Shutdown` exception in the main thread (never inside a critical
section), a bad flag, file or id as :class:`BadInput` (exit 2), the exit codes of an incomplete run, and the
process's exit once its session is closed (:func:`exit_service`)."""

from __future__ import annotations

import gc
import signal
import sys
from typing import NoReturn

from twinsync.errors import BadInput

__all__ = ["INCOMPLETE_EXIT", "PEER_GONE_EXIT", "BadInput", "Interrupts", "Shutdown", "exit_service"]

INCOMPLETE_EXIT = 3  # the exit code of a run that is not complete (a service gone, the evaluator scoring a part)
PEER_GONE_EXIT = INCOMPLETE_EXIT  # a service that ended because a peer it needs was gone


class Shutdown(Exception):
    """SIGINT or SIGTERM arrived."""


class Interrupts:
    """SIGINT/SIGTERM as a :class:`Shutdown` exception in the main thread, but never inside a critical
    section (e.g. closing an MCAP chunk: an exception there would lose the chunk); a signal that arrives in
    one is raised when the section ends. After the first signal, further ones are ignored."""

    def __init__(self) -> None:
        self.depth = 0
        self.pending: str | None = None

    def install(self) -> None:
        signal.signal(signal.SIGTERM, self._handler)
        signal.signal(signal.SIGINT, self._handler)

    @staticmethod
    def ignore() -> None:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        signal.signal(signal.SIGINT, signal.SIG_IGN)

    def _handler(self, signum, _frame) -> None:
        self.ignore()
        name = signal.Signals(signum).name
        if self.depth:
            self.pending = name
            return
        raise Shutdown(name)

    def critical(self) -> Interrupts:
        """A critical section (``with``; nestable): this object, whose enter and exit are plain methods (entered
        once per message: cheaper than a generator-based context manager)."""
        return self

    def __enter__(self) -> None:
        self.depth += 1

    def __exit__(self, *_exc) -> None:
        self.depth -= 1
        if self.depth == 0 and self.pending is not None:
            name, self.pending = self.pending, None
            raise Shutdown(name)


def exit_service(code: int) -> NoReturn:
    """End a service's process (``python -m``) with ``code``, after :func:`~twinsync.services.runtime.shell.
    run_service` closed its session and finished its files: the heap is frozen first (``gc.freeze``), so the
    interpreter's exit does not walk it with the collector again (~30 ms of CPU a service, four at once at a run's
    end; its exit then takes ~8 ms); the exit is otherwise the usual one (atexit, threads joined, streams flushed,
    objects freed by reference counting)."""
    gc.freeze()
    sys.exit(code)
