"""Identified models cached by what determines them, so that ``make up`` does not re-identify every time.

The key is a hash of the configuration keys the identification depends on (:data:`~twinsync.config.MODEL_INPUTS`:
the seed, plant, noise, local controller and identification experiment) and of the source of the modules
that compute it, so a change of either misses the cache. The folder is ``$TWINSYNC_CACHE``, else
``$XDG_CACHE_HOME/twinsync``, else ``~/.cache/twinsync``; a corrupt entry is identified afresh.

The cache is bounded (:data:`~twinsync.config.CACHE_MAX_MB`, ``$TWINSYNC_CACHE_MAX_MB``): a hit marks its entry
used (its modification time), and each new entry prunes the least recently used ones until the rest fit
(:func:`prune`; ``twinsync cache`` shows it, ``--prune`` or ``--clear`` by hand). Safe against concurrent
processes: an entry appears whole (written aside, renamed into place), one process prunes at a time (an advisory
lock; another skips), and a reader whose entry is pruned under it still reads it (an open file outlives its
unlink) or, not yet open, misses and computes it afresh.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

from twinsync.config import CACHE_MAX_MB, MODEL_INPUTS, RunConfig
from twinsync.diagnostics.bytecode import cache_dir
from twinsync.sysid.model import IdentifiedModel

if TYPE_CHECKING:
    from twinsync.twins.noise_model import NoiseFit

_PACKAGE = Path(__file__).resolve().parent.parent  # the twinsync package: the code files below are relative to it
_CODE = ("sysid/armax.py", "plant/ball_beam.py", "plant/controller.py", "plant/loop.py", "seeds.py",
         "studies/identification.py", "scoring/model_cost.py")


def model_key(cfg: RunConfig) -> str:
    """Hash of the configuration and code that determine the identified model and whether it is accepted (its
    cost to the twin is taken at the run's uplink delay)."""
    from twinsync.link.impairment import delay_ticks  # identification.cost_delay_samples, without its imports

    h = hashlib.sha256(cfg.digest(*MODEL_INPUTS).encode())
    h.update(f"delay_samples={delay_ticks(cfg.network.mean_delay_s, cfg.plant.Ts)}".encode())
    here = _PACKAGE
    for name in _CODE:
        h.update((here / name).read_bytes())
    return h.hexdigest()[:20]


def cached_model(cfg: RunConfig, on_identify=None) -> tuple[IdentifiedModel, Path | None, bool]:
    """(model, its cache file (None if the cache cannot be written), whether it came from the cache);
    identifies and stores it on a miss. ``on_identify``
    is called (no arguments) before a fresh identification, e.g. to say that it takes a while."""
    path = cache_dir() / "models" / f"model-{model_key(cfg)}.json"
    if path.is_file():
        try:
            model = IdentifiedModel.load(path)
            _used(path)
            return model, path, True
        except (OSError, ValueError):
            pass  # corrupt entry, or pruned since: identify afresh
    from twinsync.studies.identification import identify  # a miss only: a hit (`twinsync up`'s) needs no simulation

    if on_identify is not None:
        on_identify()
    model, _ = identify(cfg)
    _store(path, model.save)
    return model, path if path.is_file() else None, False


_NOISE_CODE = ("twins/noise_model.py", "sysid/model.py")  # what computes an honest twin's (q, r) from a model


def noise_fit_path(model: IdentifiedModel) -> Path:
    """The cache file of ``model``'s noise fit: a hash of the model's JSON and of the code that fits it."""
    h = hashlib.sha256(model.to_json().encode())
    here = _PACKAGE
    for name in _NOISE_CODE:
        h.update((here / name).read_bytes())
    return cache_dir() / "noise" / f"noise-{h.hexdigest()[:20]}.json"


def cached_noise_fit(model: IdentifiedModel) -> NoiseFit:
    """:func:`~twinsync.twins.noise_model.noise_from_model` of ``model`` from the cache (the same float64 numbers:
    JSON round-trips them exactly), fitted and stored on a miss: a twin's start-up then skips scipy.optimize's
    imports (~0.4 s of CPU). A corrupt entry is fitted afresh; a read-only cache only costs time; the fit's
    ValueError (no (q, r) fits) is not cached."""
    from twinsync.twins.noise_model import NoiseFit, noise_from_model

    path = noise_fit_path(model)
    try:
        d = json.loads(path.read_text())
        fit = NoiseFit(q=float(d["q"]), r=float(d["r"]), S=float(d["S"]), K_model=_pair(d["K_model"]),
                       K_fit=_pair(d["K_fit"]), mismatch=float(d["mismatch"]))
        _used(path)
        return fit
    except (OSError, ValueError, KeyError, TypeError):
        pass  # no entry, or a corrupt one: fit afresh
    fit = noise_from_model(model)
    _store(path, lambda tmp: tmp.write_text(json.dumps(dataclasses.asdict(fit))))
    return fit


def _pair(v) -> tuple[float, float]:
    a, b = v
    return float(a), float(b)


_BOUND_CODE = ("scoring/bound.py", "config.py", "sysid/model.py", "seeds.py", "link/netem.py",
               "link/schedule.py")  # what computes a run's bound


def bounds_path(cfg: RunConfig, model: IdentifiedModel, n_samples: int | None, prior_P0) -> Path:
    """The cache file of a run's bound: a hash of the configuration (all of it but the namespace), the model, the
    run's length, the twin's prior and the code that computes it."""
    import numpy as np

    d = cfg.to_dict()
    d.pop("namespace", None)
    h = hashlib.sha256(json.dumps(d, sort_keys=True).encode())
    h.update(model.to_json().encode())
    h.update(repr(n_samples).encode())
    h.update(b"-" if prior_P0 is None else np.ascontiguousarray(prior_P0, dtype=float).tobytes())
    here = _PACKAGE
    for name in _BOUND_CODE:
        h.update((here / name).read_bytes())
    return cache_dir() / "bounds" / f"bound-{h.hexdigest()[:20]}.json"


def cached_bounds(cfg: RunConfig, model: IdentifiedModel | None, n_samples: int | None = None, prior_P0=None):
    """:func:`~twinsync.scoring.bound.bounds_for_run` from the cache (the same float64 numbers: JSON round-trips them
    exactly), computed and stored on a miss: the evaluator's end of a run then skips scipy.linalg and .special
    (~0.4 s of imports). Without a model it is computed (nothing to key it by). A corrupt entry is computed
    afresh; a read-only cache only costs time."""
    import msgspec

    from twinsync.scoring.bound import Bounds, bounds_for_run

    if model is None:
        return bounds_for_run(cfg, model, n_samples, prior_P0)
    path = bounds_path(cfg, model, n_samples, prior_P0)
    try:
        bounds = msgspec.json.decode(path.read_bytes(), type=Bounds)
        _used(path)
        return bounds
    except (OSError, msgspec.DecodeError, msgspec.ValidationError):
        pass  # no entry, or a corrupt one: compute afresh
    bounds = bounds_for_run(cfg, model, n_samples, prior_P0)
    data = msgspec.json.encode(bounds, enc_hook=_plain)
    if msgspec.json.decode(data, type=Bounds) != bounds:  # a NaN (JSON null) would not come back as it was
        return bounds
    _store(path, lambda tmp: tmp.write_bytes(data))
    return bounds


def _store(path: Path, write) -> None:
    """A cache entry: ``write(tmp)`` then an atomic rename (a concurrent reader never sees half a file), then the
    cache pruned to its bound; a read-only cache only costs time."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        write(tmp)
        tmp.replace(path)
    except OSError:
        return
    try:
        limit = max_bytes()
    except ValueError:
        return  # a bad $TWINSYNC_CACHE_MAX_MB never takes a run down (``twinsync cache`` names it)
    prune(path.parent.parent, limit)


def _used(path: Path) -> None:
    """Mark a cache hit (its modification time, which :func:`prune` orders by: access times are often not kept)."""
    try:
        os.utime(path)
    except OSError:
        pass  # a read-only cache: its order is only less fresh


# ---- the bound ------------------------------------------------------------------------------------------------
KINDS = ("models", "noise", "bounds")  # the cache's folders, one per kind of entry
STALE_TMP_S = 3600.0  # a writer's temporary file this old is left over from a process that died


class Entry(NamedTuple):
    """A cache file: its path, size (bytes) and last use (modification time, Unix s)."""

    path: Path
    size: int
    used: float


def max_bytes() -> int:
    """The cache's bound, bytes: ``$TWINSYNC_CACHE_MAX_MB`` (a number >= 0), else :data:`CACHE_MAX_MB`; a bad value
    is ValueError naming it."""
    text = os.environ.get("TWINSYNC_CACHE_MAX_MB", "").strip()
    try:
        mb = float(text) if text else CACHE_MAX_MB
    except ValueError:
        mb = -1.0
    if not mb >= 0 or mb == float("inf"):
        raise ValueError(f"$TWINSYNC_CACHE_MAX_MB must be a number of MB >= 0 (got {text!r})")
    return int(mb * 1e6)


def entries(root: Path | None = None) -> list[Entry]:
    """Every entry of the cache at ``root`` (default :func:`cache_dir`); one gone while it is listed is left out."""
    root = cache_dir() if root is None else Path(root)
    out = []
    for kind in KINDS:
        try:
            names = sorted((root / kind).glob("*.json"))
        except OSError:
            continue
        for path in names:
            try:
                st = path.stat()
            except OSError:
                continue  # pruned or replaced meanwhile
            out.append(Entry(path, st.st_size, st.st_mtime))
    return out


def victims(found: list[Entry], limit: int) -> list[Entry]:
    """The entries to remove so that the rest fit in ``limit`` bytes: the least recently used first (ties by
    path, so every process picks alike); pure."""
    total = sum(e.size for e in found)
    out = []
    for e in sorted(found, key=lambda e: (e.used, str(e.path))):
        if total <= limit:
            break
        out.append(e)
        total -= e.size
    return out


class Pruned(NamedTuple):
    removed: list[Path]
    kept: int  # entries left
    kept_bytes: int
    skipped: bool  # another process was pruning: nothing done


def prune(root: Path | None = None, limit: int | None = None, *, now: float | None = None) -> Pruned:
    """Remove the least recently used entries of the cache at ``root`` until the rest fit in ``limit`` bytes
    (default :func:`max_bytes`; 0 clears it), and writers' temporary files older than :data:`STALE_TMP_S`. One
    process at a time (``root/.prune.lock``, not waited for: ``skipped``); each removal is one unlink, so a
    concurrent reader has the whole entry or none. A cache that cannot be written is left as it is."""
    import fcntl

    root = cache_dir() if root is None else Path(root)
    limit = max_bytes() if limit is None else limit
    now = time.time() if now is None else now
    try:
        root.mkdir(parents=True, exist_ok=True)
        lock = open(root / ".prune.lock", "a")  # noqa: SIM115 - held until the end of the prune
    except OSError:
        found = entries(root)
        return Pruned([], len(found), sum(e.size for e in found), True)
    with lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            found = entries(root)
            return Pruned([], len(found), sum(e.size for e in found), True)
        removed = []
        for kind in KINDS:
            for tmp in (root / kind).glob("*.tmp"):
                try:
                    if now - tmp.stat().st_mtime > STALE_TMP_S:
                        tmp.unlink()
                        removed.append(tmp)
                except OSError:
                    pass
        found = entries(root)
        gone = set()
        for e in victims(found, limit):
            try:
                if e.path.stat().st_mtime != e.used:
                    continue  # used or written again since it was listed: kept (the next prune sees it anew)
                e.path.unlink()
            except FileNotFoundError:
                pass  # replaced or removed meanwhile
            except OSError:
                continue
            removed.append(e.path)
            gone.add(e.path)
        kept = [e for e in found if e.path not in gone]
        return Pruned(removed, len(kept), sum(e.size for e in kept), False)


def _plain(obj):
    """numpy scalars as Python numbers (msgspec's encoder hook)."""
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    raise NotImplementedError(f"cannot cache a {type(obj).__name__}")


__all__ = ["Entry", "KINDS", "Pruned", "STALE_TMP_S", "bounds_path", "cached_bounds", "cached_model",
           "cached_noise_fit", "entries", "max_bytes", "model_key", "noise_fit_path", "prune", "victims"]
