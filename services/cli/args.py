"""Argument types shared by the subcommands (each raises a one-line error naming the problem)."""

from __future__ import annotations

import argparse
import json
import math
import sys
import warnings

from twinsync.errors import UncertainModelWarning, UsageError
from twinsync.twins.names import ARCHITECTURES, PAPER_ARCHS, resolve


def non_negative_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(v) or v < 0:
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0 (got {text})")
    return v


def probability(text: str) -> float:
    v = non_negative_float(text)
    if v >= 1.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 1) (got {text})")
    return v


def non_negative_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0 (got {text})")
    return v


def positive_int(text: str) -> int:
    v = non_negative_int(text)
    if v == 0:
        raise argparse.ArgumentTypeError("must be >= 1")
    return v


def architectures(text: str) -> tuple[str, ...]:
    """'all' (every architecture), 'paper' (the paper's three), one name/numeral, or a comma-separated list."""
    if text == "all":
        return tuple(ARCHITECTURES)
    if text == "paper":
        return PAPER_ARCHS
    try:
        return tuple(dict.fromkeys(resolve(part.strip()) for part in text.split(",")))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def architecture(text: str) -> str:
    try:
        return resolve(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def model_file(text: str):
    """An identified model file (``IdentifiedModel``), checked when the flag is parsed."""
    from twinsync.sysid.model import IdentifiedModel

    try:
        return IdentifiedModel.load(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def arch_help(default: str) -> str:
    paper = ", ".join(ARCHITECTURES[a].numeral for a in PAPER_ARCHS)
    return (f"twin architecture(s): {', '.join(ARCHITECTURES)} (or {paper}), a comma list, 'paper' ({paper}) "
            f"or 'all' (default {default})")


def cached_model_or_refuse(cfg, on_identify=None):
    """(model, its cache file or None) for ``cfg`` from the model cache (identified on a miss); a refused
    identification becomes the command's one-line error (UsageError, exit 2)."""
    from twinsync.studies.model_cache import cached_model

    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", UncertainModelWarning)
            model, path, _ = cached_model(cfg, on_identify)
    except ValueError as exc:  # IdentificationError: the fit was refused (one line says why)
        raise UsageError(f"seed {cfg.seed}: {exc}") from None
    for w in caught:  # a fit accepted beyond its cost (identify.accept_uncertain): one line, as the command's own
        if issubclass(w.category, UncertainModelWarning):
            progress(f"warning: seed {cfg.seed}: {w.message}")
        else:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    return model, path


def progress(msg: str) -> None:
    """A progress line on stderr (stdout stays clean for --json)."""
    print(msg, file=sys.stderr, flush=True)


def print_json(obj) -> None:
    from twinsync.scoring.result import to_json

    print(json.dumps(to_json(obj), indent=2, allow_nan=False))


def codes_text(codes: dict[str, int | None]) -> str:
    """Services' exit codes for people: ``evaluator 0, twin 1``."""
    return ", ".join(f"{name} {code}" for name, code in codes.items())


def failed_services_exit(codes: dict[str, int], log, what: str = "run") -> int | None:
    """The exit code of ``twinsync up`` when a service did not end with 0 (said on stderr): 3 (incomplete) if every
    such service ended incomplete (what arrived is scored in ``log``), else 1; None if all ended with 0."""
    from twinsync.services.runtime.shell import INCOMPLETE_EXIT

    bad = {n: c for n, c in codes.items() if c != 0}
    if bad and set(bad.values()) == {INCOMPLETE_EXIT}:
        progress(f"up: the {what} is incomplete ({', '.join(bad)}: exit {INCOMPLETE_EXIT}); what arrived is scored "
                 f"in {log}")
        return INCOMPLETE_EXIT
    if bad:
        progress(f"up: services failed: {codes_text(bad)}")
        return 1
    return None
