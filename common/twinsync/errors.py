"""The error every configuration-like input raises: one line naming the key at fault."""

from __future__ import annotations


class ConfigError(ValueError):
    """A configuration that cannot be used; ``key`` is the dotted key at fault (one-line message)."""

    def __init__(self, key: str, problem: str):
        self.key, self.problem = key, problem
        super().__init__(f"{key}: {problem}" if key else problem)
