"""Submodules of a package imported on first attribute access, so ``import twinsync`` stays light."""

from __future__ import annotations

import importlib
import pkgutil
from collections.abc import Callable, Iterable
from types import ModuleType


def lazy_submodules(package: str, names: tuple[str, ...]) -> Callable[[str], ModuleType]:
    """A module ``__getattr__`` for ``package``: imports ``package.<name>``, for each of ``names``, when first used."""

    def __getattr__(name: str) -> ModuleType:
        if name in names:
            return importlib.import_module(f"{package}.{name}")
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    return __getattr__


def submodules(path: Iterable[str]) -> list[str]:
    """The public submodules found in a package's ``__path__`` (no list by hand to drift from the folder)."""
    return sorted(m.name for m in pkgutil.iter_modules(path) if not m.name.startswith("_"))


__all__ = ["lazy_submodules", "submodules"]
