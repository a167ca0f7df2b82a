"""Every error twinsync raises on purpose: one root, :class:`TwinsyncError`, and a kind per cause, each with a
one-line message. Each kind keeps the built-in base an ``except`` may already name (``except ValueError`` catches a
:class:`ConfigError`)::

    TwinsyncError(Exception)
    ├── ConfigError(ValueError)          a configuration that cannot be used; ``key`` the dotted key at fault
    │   └── NetemError                   a netem profile or assignment; ``field`` the profile field at fault
    ├── WireError(ValueError)            a payload that is not a valid message of this wire version
    ├── LogError(ValueError)             a run log that cannot be read
    ├── SecretError(ValueError)          a run secret file that cannot be used (missing, open to others, malformed)
    ├── LogWriteError(OSError)           a run log that cannot be written (a full disk, an I/O error)
    ├── IdentificationError(ValueError)  identification refused (defined in twinsync.sysid.armax: it carries a
    │                                    ModelCheck and an IdentifiedModel)
    ├── SchedulingError                  the kernel refused a real-time scheduling setting
    ├── MissingServices(RuntimeError)    services whose liveliness tokens did not appear in time
    ├── MissingExtra(ImportError)        an optional part used without its extra installed (:func:`require_extra`)
    ├── UsageError                       bad input to the ``twinsync`` command: one line, exit code 2
    └── BadInput                         a bad flag, file or id given to a service: one line, exit code 2

Each is also importable from the module that raises it (``twinsync.config.ConfigError``,
``twinsync.wire.messages.WireError``, ``twinsync.services.cli.args.UsageError``, ...). Not beneath the root:
``twinsync.services.runtime.shell.Shutdown`` (SIGINT or SIGTERM arrived: a signal, not an error, so an
``except TwinsyncError`` never swallows it). One warning: :class:`UncertainModelWarning` (a fit accepted although its
uncertainty costs the twin more than ``identify.max_cost``). This module imports nothing of twinsync.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Iterable

MAX_WORD_SHOWN = 100  # characters of one word (a value, a path) shown in a ConfigError's line
MAX_KEY_SHOWN = 100  # characters of the key it names
MAX_LINE = 500  # characters of the whole line (a list of the keys known: a netem profile's take ~450)


def _cut(text: str, n: int) -> str:
    """``text``, or its first characters and "..." if it is longer than ``n``."""
    return text if len(text) <= n else f"{text[:n - 3]}..."


def _cut_words(text: str) -> str:
    """A one-line message whose long words (a value given, e.g. a 10 MB string) are cut to :data:`MAX_WORD_SHOWN`
    characters, and the whole to :data:`MAX_LINE`."""
    if len(text) > MAX_WORD_SHOWN:
        text = " ".join(_cut(w, MAX_WORD_SHOWN) for w in text.split(" "))
    return _cut(text, MAX_LINE)


class TwinsyncError(Exception):
    """The root of every error twinsync raises on purpose (one-line message)."""


class TwinsyncWarning(UserWarning):
    """The root of twinsync's warnings (something accepted that a user should know about)."""


class UncertainModelWarning(TwinsyncWarning):
    """A fit whose uncertainty costs the twin more than ``identify.max_cost``, accepted (``accept_uncertain``)."""


class ConfigError(TwinsyncError, ValueError):
    """A configuration that cannot be used; ``key`` is the dotted key at fault (one-line message)."""

    def __init__(self, key: str, problem: str):
        key, problem = _cut(key, MAX_KEY_SHOWN), _cut_words(problem)
        self.key, self.problem = key, problem
        super().__init__(f"{key}: {problem}" if key else problem)


class NetemError(ConfigError):
    """A profile or assignment that cannot be used; ``field`` (= ``key``) names the profile field at fault."""

    @property
    def field(self) -> str:
        return self.key


class WireError(TwinsyncError, ValueError):
    """A payload that is not a valid message of this wire version (one-line message)."""


class LogError(TwinsyncError, ValueError):
    """A run log that cannot be read (one-line message naming the file and the problem)."""


class SecretError(TwinsyncError, ValueError):
    """A run secret file that cannot be used (one-line message naming the file and the problem)."""


LOG_WRITE_FAILED = "cannot write the log"  # how a LogWriteError's line begins (a launcher reads it in a service's)


class LogWriteError(TwinsyncError, OSError):
    """A write to a run log that the system refused (``cause``: ENOSPC, EIO, ...): one line naming the file;
    ``chunks`` the writer had completed by then and the ``messages`` in them (what a recovery gets back) of the
    ``taken`` it had been given (the rest were in the chunk that failed)."""

    def __init__(self, path: str, cause: OSError, messages: int = 0, chunks: int = 0, taken: int = 0):
        self.path, self.cause, self.messages, self.chunks, self.taken = path, cause, messages, chunks, taken
        why = cause.strerror or type(cause).__name__
        super().__init__(cause.errno, f"{LOG_WRITE_FAILED} {path} ({why})")

    def __str__(self) -> str:
        return self.strerror


class SchedulingError(TwinsyncError):
    """The kernel refused a scheduling setting (the one-line reason)."""


class MissingServices(TwinsyncError, RuntimeError):
    """Some services' liveliness tokens did not appear in time; ``missing`` names them."""

    def __init__(self, missing: Iterable[str], timeout_s: float, prefix: str):
        self.missing = frozenset(missing)
        names = ", ".join(sorted(self.missing))
        super().__init__(f"services not alive after {timeout_s:g} s under {prefix}: {names}")


class MissingExtra(TwinsyncError, ImportError):
    """``what`` needs ``module``, which comes with the extra ``extra`` (``pip install 'twinsync[extra]'``)."""

    def __init__(self, module: str, extra: str, what: str):
        self.module, self.extra, self.what = module, extra, what
        super().__init__(f"{what} needs the [{extra}] extra ({module}): pip install 'twinsync[{extra}]'", name=module)


class UsageError(TwinsyncError):
    """Bad input from the user: printed by ``twinsync`` as one line, prefixed with the command, exit code 2."""


class BadInput(TwinsyncError):
    """A bad flag, file or id given to a service: one line on stderr, exit code 2."""


def require_extra(module: str, extra: str, what: str) -> None:
    """Raise :class:`MissingExtra` unless ``module`` (dotted: its parents are imported, not the module itself) can
    be imported; ``extra`` is the pyproject extra that brings it, ``what`` the command or call that needs it."""
    try:
        found = importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):  # a parent missing, or a module in sys.modules without a spec
        found = False
    if not found:
        raise MissingExtra(module, extra, what)


__all__ = ["LOG_WRITE_FAILED", "BadInput", "ConfigError", "LogError", "LogWriteError", "MissingExtra",
           "MissingServices", "NetemError", "SchedulingError", "SecretError", "TwinsyncError", "TwinsyncWarning",
           "UncertainModelWarning", "UsageError", "WireError",
           "require_extra"]
