"""The identification of a run's twin model: the closed-loop experiment of ``[identify]`` and the checked ARMAX fit."""

from __future__ import annotations

from collections.abc import Callable

from twinsync.config import RunConfig
from twinsync.plant.loop import LocalLoop, PlantTrace, simulate
from twinsync.sysid.model import IdentifiedModel


def identify(cfg: RunConfig | None = None, progress: Callable[[int, int], None] | None = None,
             ) -> tuple[IdentifiedModel, PlantTrace]:
    """Run the closed-loop identification experiment (steps + PRBS dither) of ``cfg`` and fit the model;
    ``progress(done, n)`` follows the experiment's samples."""
    cfg = cfg or RunConfig()
    scenario = cfg.identify.scenario()
    trace = simulate(LocalLoop.of_run(cfg, scenario, streams="identify-"), scenario.n_samples(cfg.plant.Ts),
                     progress)
    from twinsync.sysid.armax import CheckLimits, fit_armax  # scipy.signal and .optimize: imported when a fit runs

    return fit_armax(trace.u, trace.y, cfg.plant.Ts, limits=CheckLimits.for_plant(cfg.plant)), trace


__all__ = ["identify"]
