"""Identified models cached by what determines them, so that ``make up`` does not re-identify every time.

The key is a hash of the configuration keys the identification depends on (:data:`~twinsync.config.MODEL_INPUTS`:
the seed, plant, noise, local controller and identification experiment) and of the source of the modules
that compute it, so a change of either misses the cache. The folder is ``$TWINSYNC_CACHE``, else
``$XDG_CACHE_HOME/twinsync``, else ``~/.cache/twinsync``; a corrupt entry is identified afresh.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path
from typing import TYPE_CHECKING

from twinsync.bytecode import cache_dir
from twinsync.config import MODEL_INPUTS, RunConfig
from twinsync.model import IdentifiedModel

if TYPE_CHECKING:
    from twinsync.twins.noise_model import NoiseFit

_CODE = ("sysid.py", "plant.py", "controller.py", "local_loop.py", "seeds.py", "experiment.py")


def model_key(cfg: RunConfig) -> str:
    """Hash of the configuration and code that determine the identified model."""
    h = hashlib.sha256(cfg.digest(*MODEL_INPUTS).encode())
    here = Path(__file__).parent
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
            return IdentifiedModel.load(path), path, True
        except ValueError:
            pass  # corrupt entry: identify afresh
    from twinsync.experiment import identify  # (a miss only: a hit, e.g. `twinsync up`'s, does without its imports)

    if on_identify is not None:
        on_identify()
    model, _ = identify(cfg)
    _store(path, model.save)
    return model, path if path.is_file() else None, False


_NOISE_CODE = ("twins/noise_model.py", "model.py")  # what computes an honest twin's (q, r) from a model


def noise_fit_path(model: IdentifiedModel) -> Path:
    """The cache file of ``model``'s noise fit: a hash of the model's JSON and of the code that fits it."""
    h = hashlib.sha256(model.to_json().encode())
    here = Path(__file__).parent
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
        return NoiseFit(q=float(d["q"]), r=float(d["r"]), S=float(d["S"]), K_model=_pair(d["K_model"]),
                        K_fit=_pair(d["K_fit"]), mismatch=float(d["mismatch"]))
    except (OSError, ValueError, KeyError, TypeError):
        pass  # no entry, or a corrupt one: fit afresh
    fit = noise_from_model(model)
    _store(path, lambda tmp: tmp.write_text(json.dumps(dataclasses.asdict(fit))))
    return fit


def _pair(v) -> tuple[float, float]:
    a, b = v
    return float(a), float(b)


_BOUND_CODE = ("bound.py", "config.py", "model.py", "seeds.py")  # what computes a run's bound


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
    here = Path(__file__).parent
    for name in _BOUND_CODE:
        h.update((here / name).read_bytes())
    return cache_dir() / "bounds" / f"bound-{h.hexdigest()[:20]}.json"


def cached_bounds(cfg: RunConfig, model: IdentifiedModel | None, n_samples: int | None = None, prior_P0=None):
    """:func:`~twinsync.bound.bounds_for_run` from the cache (the same float64 numbers: JSON round-trips them
    exactly), computed and stored on a miss: the evaluator's end of a run then skips scipy.linalg and .special
    (~0.4 s of imports). Without a model it is computed (nothing to key it by). A corrupt entry is computed
    afresh; a read-only cache only costs time."""
    import msgspec

    from twinsync.bound import Bounds, bounds_for_run

    if model is None:
        return bounds_for_run(cfg, model, n_samples, prior_P0)
    path = bounds_path(cfg, model, n_samples, prior_P0)
    try:
        return msgspec.json.decode(path.read_bytes(), type=Bounds)
    except (OSError, msgspec.DecodeError, msgspec.ValidationError):
        pass  # no entry, or a corrupt one: compute afresh
    bounds = bounds_for_run(cfg, model, n_samples, prior_P0)
    data = msgspec.json.encode(bounds, enc_hook=_plain)
    if msgspec.json.decode(data, type=Bounds) != bounds:  # a NaN (JSON null) would not come back as it was
        return bounds
    _store(path, lambda tmp: tmp.write_bytes(data))
    return bounds


def _store(path: Path, write) -> None:
    """A cache entry: ``write(tmp)`` then an atomic rename (a concurrent reader never sees half a file); a
    read-only cache only costs time."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        write(tmp)
        tmp.replace(path)
    except OSError:
        pass


def _plain(obj):
    """numpy scalars as Python numbers (msgspec's encoder hook)."""
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    raise NotImplementedError(f"cannot cache a {type(obj).__name__}")
