"""twinsync: keep a digital twin in sync with its plant across an impaired network.

The Python API, in five lines::

    import twinsync
    cfg = twinsync.load_config("configs/beam-2m.toml", {"network.loss": 0.1})   # or twinsync.RunConfig()
    res = twinsync.run(cfg)                                     # identify (cached), run every architecture
    res.trace.t, res.trace.r, res.runs["kalman"].y_twin, res.metrics["kalman"]["mean_abs_error_true"]
    twinsync.report.plots.plot_outputs("fig5.png", res.trace.t, res.trace.r, {a: r.y_twin for a, r in res.runs.items()})

Names are imported on first use, so ``import twinsync`` (and the ``twinsync`` command's start-up) stays light.
"""

from __future__ import annotations

import importlib

_LAZY = {
    "RunConfig": "twinsync.config",
    "TwinsyncError": "twinsync.errors",
    "ConfigError": "twinsync.errors",
    "load_config": "twinsync.config",
    "identify": "twinsync.studies.identification",
    "run_experiment": "twinsync.studies.experiment",
    "run": "twinsync.studies.experiment",
    "ExperimentResult": "twinsync.studies.experiment",
    "IdentifiedModel": "twinsync.sysid.model",
    "load_run": "twinsync.logs.run_log",
}
#: the concept packages, imported on first use (``twinsync.report.plots``, ``twinsync.scoring.metrics``, ...)
_SUBMODULES = ("config", "errors", "plant", "link", "twins", "monitor", "sysid", "scoring", "nodes", "wire",
               "transport", "logs", "studies", "fleet", "report")

__all__ = [*_LAZY, *_SUBMODULES]


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    if name in _SUBMODULES:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module 'twinsync' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
