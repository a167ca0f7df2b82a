"""Every twin architecture by name, with what the rest of the package needs to know of it, importing no twin.

An architecture is one module of :mod:`twinsync.twins` whose class registers itself (``@register(name)``) and one
:class:`Architecture` entry in :data:`ARCHITECTURES`: its name, the module to import when it is first used, the
paper's numeral and figures if it has them, and which fast paths have a form of it (:mod:`twinsync.fastpath`). The
help texts, the configuration's checks, the batch core's coverage, the fleet services, plots and tables read it
here.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class PaperFigures:
    """The paper's published figures of an architecture: mean |y - y'| (m) and settling time (s); ``note`` instead
    where it has none (I: unstable)."""

    mean_abs_error: float | None
    settling_time_s: float | None
    note: str = ""


@dataclass(frozen=True)
class Architecture:
    """One twin architecture (module docstring). ``numeral``: the paper's (I, II, III) or its extension's (III+),
    "" if none; ``aliases``: other names it is given by (the numeral in digits); ``paper``: the paper's figures, for
    the paper's architectures only; ``batch``: :mod:`twinsync.twins.batch` has it (whole traces at once);
    ``online``: :mod:`twinsync.twins.online` has it (a fleet's twins tick by tick, the sharded fleet's only core);
    ``copies_controller``: it runs a copy of the plant's local controller (the batch copies the ``pid`` one only)."""

    name: str
    module: str  # the module of twinsync.twins that registers it
    numeral: str = ""
    aliases: tuple[str, ...] = ()
    paper: PaperFigures | None = None
    batch: bool = False
    online: bool = False
    copies_controller: bool = False


#: Every architecture by canonical name, in the order ``--arch all`` runs them.
ARCHITECTURES: dict[str, Architecture] = {a.name: a for a in (
    Architecture("controller-copy", "controller_copy", "I", ("1",), PaperFigures(None, None, "unstable"),
                 batch=True, copies_controller=True),
    Architecture("kalman", "kalman", "II", ("2",), PaperFigures(0.0193, 11.22), batch=True, online=True),
    Architecture("kalman-nowcast", "kalman", batch=True),
    Architecture("kalman-input-nowcast", "kalman_input", copies_controller=True),
    Architecture("pid-tracking", "pid_tracking", "III", ("3",), PaperFigures(0.0054, 1.77), batch=True),
    Architecture("pid-feedforward", "pid_tracking", "III+", ("3+",), batch=True),
    Architecture("ukf", "ukf"),
)}
#: The numerals and other names of the architectures -> canonical name.
ALIASES: dict[str, str] = {alias: a.name for a in ARCHITECTURES.values()
                           for alias in ((a.numeral,) if a.numeral else ()) + a.aliases}
#: The paper's architectures (I, II, III).
PAPER_ARCHS: tuple[str, ...] = tuple(a.name for a in ARCHITECTURES.values() if a.paper is not None)
#: The numerals, in the order of :data:`ARCHITECTURES` (I, II, III, III+).
NUMERALS: tuple[str, ...] = tuple(a.numeral for a in ARCHITECTURES.values() if a.numeral)


def resolve(name: str) -> str:
    """Canonical architecture name for a name or the paper's numeral; ValueError if unknown."""
    canonical = ALIASES.get(name, ALIASES.get(name.upper(), name))
    if canonical not in ARCHITECTURES:
        known = ", ".join(list(ARCHITECTURES) + list(NUMERALS))
        raise ValueError(f"unknown architecture {name!r} (known: {known})")
    return canonical


def paper_numeral(name: str) -> str | None:
    """The paper's numeral of one of its architectures (``kalman`` -> II); None for any other name."""
    a = ARCHITECTURES.get(name)
    return a.numeral if a is not None and a.paper is not None else None



__all__ = ["ALIASES", "ARCHITECTURES", "NUMERALS", "PAPER_ARCHS", "Architecture", "PaperFigures", "paper_numeral",
           "resolve"]
