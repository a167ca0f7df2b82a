"""The identification of a run's twin model: the closed-loop experiment of ``[identify]``, the checked ARMAX fit and
what the fit's uncertainty would cost the twin (refused beyond ``identify.max_cost`` unless ``accept_uncertain``)."""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from twinsync.config import RunConfig
from twinsync.errors import UncertainModelWarning
from twinsync.plant.loop import LocalLoop, PlantTrace, simulate
from twinsync.sysid.model import IdentifiedModel

if TYPE_CHECKING:
    from twinsync.scoring.model_cost import ModelCost
    from twinsync.sysid.armax import ModelCheck


class Identification(NamedTuple):
    """An accepted fit: the model, the experiment (None for a fit of recorded data), its checks and its cost."""

    model: IdentifiedModel
    trace: PlantTrace | None
    check: ModelCheck
    cost: ModelCost


def cost_delay_samples(cfg: RunConfig) -> int:
    """The uplink delay (samples) the twin of ``cfg`` predicts across: what the fit's cost is taken at."""
    from twinsync.link.impairment import delay_ticks

    return delay_ticks(cfg.network.mean_delay_s, cfg.plant.Ts)


def fit_checked(u: np.ndarray, y: np.ndarray, cfg: RunConfig, accept_uncertain: bool | None = None,
                ) -> tuple[IdentifiedModel, ModelCheck, ModelCost]:
    """The checked fit of input ``u`` (rad) and measured ``y`` (m) sampled at ``cfg.plant.Ts``, and its cost to the
    twin of ``cfg`` (draws from the seed's stream ``identify-cost``). IdentificationError on a failed check, or on a
    gain the data do not determine or a cost beyond ``identify.max_cost`` (both naming the cost and the experiment
    that would do) unless ``accept_uncertain`` (default ``identify.accept_uncertain``)."""
    from twinsync.scoring.model_cost import model_cost  # scipy: imported when a fit runs
    from twinsync.seeds import rng_for
    from twinsync.sysid.armax import (
        UNDETERMINED_GAIN,
        CheckLimits,
        IdentificationError,
        identify_model,
        parameter_covariance,
    )

    Ts = cfg.plant.Ts

    def cost_of(model: IdentifiedModel) -> ModelCost:
        return model_cost(model, parameter_covariance(model, u, y), cfg.controller, cost_delay_samples(cfg),
                          rng_for(cfg.seed, "identify-cost"), setpoints=cfg.identify.levels,
                          limit=cfg.identify.max_cost, duration_s=len(y) * Ts)

    accept = cfg.identify.accept_uncertain if accept_uncertain is None else accept_uncertain
    try:
        model, check = identify_model(u, y, Ts, limits=CheckLimits.for_plant(cfg.plant))
    except IdentificationError as exc:  # a gain the data do not determine: uncertain, and what its error would cost
        model, check = exc.model, exc.check
        if model is None or check is None or not all(f.startswith(UNDETERMINED_GAIN) for f in check.failed):
            raise
        cost = cost_of(model)
        if not accept:
            raise IdentificationError(f"{exc}; {cost.summary()}", check, model, cost) from None
        return model, check, cost
    cost = cost_of(model)
    if not cost.ok and not accept:
        raise IdentificationError(f"identification refused: {cost.summary()}", check, model, cost)
    return model, check, cost


def identification(cfg: RunConfig | None = None, progress: Callable[[int, int], None] | None = None,
                   accept_uncertain: bool | None = None) -> Identification:
    """Run the closed-loop identification experiment (steps + PRBS dither) of ``cfg`` and fit the model
    (:func:`fit_checked`); ``progress(done, n)`` follows the experiment's samples."""
    cfg = cfg or RunConfig()
    scenario = cfg.identify.scenario()
    trace = simulate(LocalLoop.of_run(cfg, scenario, streams="identify-"), scenario.n_samples(cfg.plant.Ts),
                     progress)
    model, check, cost = fit_checked(trace.u, trace.y, cfg, accept_uncertain)
    return Identification(model, trace, check, cost)


def identify(cfg: RunConfig | None = None, progress: Callable[[int, int], None] | None = None,
             ) -> tuple[IdentifiedModel, PlantTrace]:
    """:func:`identification`'s model and experiment; a fit accepted beyond its cost (``identify.accept_uncertain``)
    warns (:class:`UncertainModelWarning`)."""
    found = identification(cfg, progress)
    if not found.cost.ok:
        warnings.warn(UncertainModelWarning(f"identification accepted uncertain: {found.cost.summary()}"),
                      stacklevel=2)
    return found.model, found.trace


__all__ = ["Identification", "cost_delay_samples", "fit_checked", "identification",
           "identify"]
