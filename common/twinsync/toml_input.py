"""TOML input read with bounds: every configuration-like file (a run configuration, a scenario, a netem profile, a
fleet) and every ``--set`` value goes through here, so no input can exhaust the parser or flood a message.

Bounds: a file of at most :data:`MAX_TOML_BYTES`, tables and arrays nested at most :data:`MAX_DEPTH` deep (the
deepest real file nests 4), keys and strings of at most :data:`MAX_STRING` characters. Anything beyond is refused
with one :class:`~twinsync.errors.ConfigError` line naming the key and the size, never a traceback (a parser's
``RecursionError`` included). This module imports nothing of twinsync but its errors.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from twinsync.errors import ConfigError

MAX_TOML_BYTES = 16 * 1024 * 1024  # bytes of a file (a fleet of 100 000 plants is a few MB)
MAX_DEPTH = 16  # tables and arrays within each other
MAX_STRING = 4096  # characters of a key or a string value (a path is at most 4096 bytes on Linux)


def loads(text: str, source: str) -> dict[str, Any]:
    """``text`` parsed as TOML and checked (:func:`check_bounds`); ConfigError (one line naming ``source``)."""
    if len(text) > MAX_TOML_BYTES:
        raise ConfigError("", f"{source} holds {len(text)} characters: at most {MAX_TOML_BYTES} are read")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("", f"{source} is not valid TOML ({exc})") from None
    except RecursionError:
        raise ConfigError("", f"{source} nests arrays or tables too deeply (at most {MAX_DEPTH} levels)") from None
    try:
        check_bounds(data, "")
    except ConfigError as exc:
        raise ConfigError(exc.key, f"{exc.problem} (in {source})") from None
    return data


def read(path: str | Path, what: str) -> dict[str, Any]:
    """The TOML file ``path`` (``what`` names it in messages, e.g. "config file"), read with the bounds of
    :func:`loads`: a larger file is refused before it is read. ConfigError (one line) if it is missing, unreadable,
    not UTF-8, not TOML, or beyond a bound."""
    p = Path(path)
    try:
        size = p.stat().st_size
        if size > MAX_TOML_BYTES:
            raise ConfigError("", f"{what} {p} is {size} bytes: at most {MAX_TOML_BYTES} are read")
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError("", f"{what} {p} not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError("", f"cannot read {what} {p} ({exc})") from None
    return loads(text, f"{what} {p}")


def check_bounds(value: Any, key: str) -> None:
    """ConfigError (naming the key) if ``value`` -- plain data: dicts, lists, strings, numbers -- nests deeper than
    :data:`MAX_DEPTH` or holds a key or string longer than :data:`MAX_STRING` (checked without recursion)."""
    stack: list[tuple[Any, str, int]] = [(value, key, 0)]
    while stack:
        v, at, depth = stack.pop()
        if isinstance(v, str):
            if len(v) > MAX_STRING:
                raise ConfigError(at, f"a string of {len(v)} characters: at most {MAX_STRING}")
        elif isinstance(v, (dict, list, tuple)):
            if depth >= MAX_DEPTH:
                raise ConfigError(at, f"nested more than {MAX_DEPTH} levels deep")
            if isinstance(v, dict):
                for k, x in v.items():
                    if isinstance(k, str) and len(k) > MAX_STRING:
                        raise ConfigError(at, f"a key of {len(k)} characters: at most {MAX_STRING}")
                    stack.append((x, f"{at}.{k}" if at else str(k), depth + 1))
            else:
                stack.extend((x, f"{at}[{i}]", depth + 1) for i, x in enumerate(v))


__all__ = ["MAX_DEPTH", "MAX_STRING", "MAX_TOML_BYTES", "check_bounds", "loads", "read"]
