"""Cloud digital twins behind one small interface, picked by name from :data:`REGISTRY`.

A twin is fed the plant samples that the network delivered (``receive``) and is stepped once per cloud
sample time (``step(k)``), returning y'_k (m) for its "now" k from what has arrived by then.

What a twin knows is its :class:`TwinContext`, built by :meth:`TwinContext.of_run` for the run's
``twin.knowledge``:

* ``honest`` (the default): what a cloud can know -- the identified model (A, B, C and its noise model: the
  ARMAX C polynomial and innovations variance), the local controller's design with the sampling and saturation
  it runs at (architecture I copies it: the paper's design), the setpoint schedule (I needs it) and the twin's
  own settings. The plant's true noise variances and initial position are *not in the context* (``noise`` and
  ``r0`` are None), so no twin can read them by accident; the scenario itself is reduced to its setpoint
  schedule (:class:`SetpointSchedule`, which has no r0).
* ``oracle``: the same plus ``noise`` (the plant's true :class:`~twinsync.config.NoiseConfig`) and ``r0`` (the
  true initial position, m): each twin starts from the truth, so the cost of each piece of knowledge can be
  measured.

A scenario whose initial state is drawn (``scenario.initial_state``) tells the twins its distribution, never the
draw: ``initial_state`` in the context, whose position mean is what the twins start from before their first
packet (``prior_r``) and whose velocity variance is the Kalman twins' velocity prior (:func:`prior_velocity_var`);
the oracle is handed the drawn position as its ``r0``.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Protocol

from twinsync.config import (
    ControllerConfig,
    InitialState,
    LimitsConfig,
    NoiseConfig,
    PlantConfig,
    Ramp,
    RunConfig,
    ScenarioConfig,
    Step,
    TwinConfig,
    setpoint_at,
)
from twinsync.link.impairment import Packet
from twinsync.twins.names import ARCHITECTURES, resolve
from twinsync.twins.names import PAPER_ARCHS as PAPER_ARCHS  # (re-exported)

if TYPE_CHECKING:
    from twinsync.limits import Limits
    from twinsync.sysid.model import IdentifiedModel
    from twinsync.twins.noise_model import NoiseFit


@dataclass(frozen=True)
class SetpointSchedule:
    """The setpoint profile of a scenario and nothing else (no initial position): steps (m from t s on) and
    ramps (m/s added from t s on), evaluated exactly as :meth:`ScenarioConfig.setpoint`."""

    steps: tuple[Step, ...] = ScenarioConfig().steps
    ramps: tuple[Ramp, ...] = ScenarioConfig().ramps

    @classmethod
    def of(cls, scenario: ScenarioConfig) -> SetpointSchedule:
        return cls(steps=scenario.steps, ramps=scenario.ramps)

    def setpoint(self, t: float) -> float:
        """Setpoint (m) at time t (s), as :meth:`ScenarioConfig.setpoint`."""
        return setpoint_at(self.steps, self.ramps, t)


@dataclass(frozen=True)
class TwinContext:
    """What the cloud is given (see the module docstring for the knowledge levels).

    ``model`` the identified model; ``setpoints`` the scenario's setpoint schedule (for architecture I);
    ``controller`` and ``controller_plant`` the local controller's design and the sampling, saturation and gain
    sign it runs at (for architecture I); ``settings`` the twin's own settings (``knowledge``, ``window``, ...),
    ``limit_settings`` the run's ``[limits]`` (with the plant's: :attr:`limits`).
    Oracle only: ``noise`` the plant's true noise variances, ``r0`` its true initial position (m). An honest
    context refuses them (ValueError), an oracle one requires them. ``noise_fits``: where an honest twin gets
    :func:`~twinsync.twins.noise_model.noise_from_model` of its model (the same numbers, e.g. from a cache; None:
    computed).
    """

    model: IdentifiedModel
    setpoints: SetpointSchedule = field(default_factory=SetpointSchedule)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    controller_plant: PlantConfig = field(default_factory=PlantConfig)  # the controller's Ts, saturation, sign
    settings: TwinConfig = field(default_factory=TwinConfig)
    limit_settings: LimitsConfig = field(default_factory=LimitsConfig)  # the run's [limits]
    noise: NoiseConfig | None = None  # oracle only: the plant's true noise variances
    r0: float | None = None  # oracle only: the plant's true initial position, m
    initial_state: InitialState | None = None  # the stated distribution of a drawn initial state (None: fixed)
    noise_fits: Callable[[IdentifiedModel], NoiseFit] | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        if self.oracle:
            if self.noise is None or self.r0 is None:
                raise ValueError("an oracle twin context needs the plant's noise and r0")
        elif self.noise is not None or self.r0 is not None:
            raise ValueError("an honest twin context must not carry the plant's noise or r0 "
                             "(set settings.knowledge = 'oracle' to give them)")

    @property
    def limits(self) -> Limits:
        """The values a delivered packet may carry (twinsync.limits), from the plant, [limits] and the window."""
        from twinsync.limits import Limits

        return Limits.of_parts(self.controller_plant, self.limit_settings, self.settings.window)

    @property
    def oracle(self) -> bool:
        """Whether the twin is handed the plant's true noise and initial position."""
        return self.settings.knowledge == "oracle"

    @property
    def prior_r(self) -> float:
        """The prior mean of the ball's initial position, m: a drawn initial state's ``r_mean``, else 0 m (what
        the twins output before their first packet)."""
        return self.initial_state.r_mean if self.initial_state is not None else 0.0

    @property
    def velocity_var(self) -> float:
        """The Kalman twins' velocity prior, (m/s)^2 (:func:`prior_velocity_var`)."""
        return prior_velocity_var(self.oracle, self.initial_state)

    @classmethod
    def of_run(cls, cfg: RunConfig, model: IdentifiedModel) -> TwinContext:
        """The context of a run: ``noise`` and ``r0`` only when ``cfg.twin.knowledge`` is ``oracle``."""
        oracle = cfg.twin.knowledge == "oracle"
        ini = cfg.scenario.initial_state
        return cls(model=model, setpoints=SetpointSchedule.of(cfg.scenario), controller=cfg.controller,
                   controller_plant=cfg.plant, settings=cfg.twin, limit_settings=cfg.limits,
                   noise=cfg.noise if oracle else None, r0=cfg.initial_state()[0] if oracle else None,
                   initial_state=None if ini.distribution == "fixed" else ini)

    @classmethod
    def oracle_of(cls, model: IdentifiedModel, noise: NoiseConfig | None = None, r0: float = 0.0,
                  **kw) -> TwinContext:
        """An oracle context (tests, studies): ``noise`` defaults to the paper's, ``r0`` to 0 m."""
        settings = replace(kw.pop("settings", TwinConfig()), knowledge="oracle")
        return cls(model=model, settings=settings, noise=noise if noise is not None else NoiseConfig(), r0=r0, **kw)


class Twin(Protocol):
    name: str

    def receive(self, pkt: Packet) -> None:
        """A plant sample arrived from the network."""
        ...

    def step(self, k: int) -> float:
        """Advance to cloud sample time k and return the twin's output y'_k (m)."""
        ...


#: The Kalman twins' velocity priors, (m/s)^2: honest (diffuse, see twins.kalman) and the oracle's (the plant at
#: rest, known). Here, not in twins.kalman, so the bound's start-up transient reads them without the filter's imports.
PRIOR_VELOCITY_VAR = 1.0
ORACLE_VELOCITY_VAR = 1e-4


def prior_velocity_var(oracle: bool, initial_state: InitialState | None = None) -> float:
    """The Kalman twins' velocity prior, (m/s)^2: a drawn initial state's velocity variance (at least the oracle's,
    so that the prior stays positive definite), else :data:`PRIOR_VELOCITY_VAR` (honest) or
    :data:`ORACLE_VELOCITY_VAR` (oracle: the plant at rest)."""
    if initial_state is not None and initial_state.distribution != "fixed":
        return max(initial_state.v_sd ** 2, ORACLE_VELOCITY_VAR)
    return ORACLE_VELOCITY_VAR if oracle else PRIOR_VELOCITY_VAR

#: The twin classes registered so far, by canonical name: each architecture's module (twinsync.twins.names) is
#: imported when first used, so naming and listing architectures (CLI help, config checks) costs no numerical imports.
REGISTRY: dict[str, Callable[[TwinContext], Twin]] = {}


def register(name: str):
    """Class decorator: the twin class of architecture ``name`` (an entry of twinsync.twins.names.ARCHITECTURES)."""
    if name not in ARCHITECTURES:
        raise ValueError(f"architecture {name!r} is not in twinsync.twins.names.ARCHITECTURES")

    def deco(cls):
        REGISTRY[name] = cls
        cls.name = name
        return cls

    return deco


def twin_class(name: str) -> Callable[[TwinContext], Twin]:
    canonical = resolve(name)
    if canonical not in REGISTRY:
        importlib.import_module(f"{__name__}.{ARCHITECTURES[canonical].module}")
    return REGISTRY[canonical]


def make_twin(name: str, ctx: TwinContext) -> Twin:
    return twin_class(name)(ctx)


__all__ = ["ARCHITECTURES", "ORACLE_VELOCITY_VAR", "PAPER_ARCHS", "PRIOR_VELOCITY_VAR", "REGISTRY",
           "SetpointSchedule", "Twin", "TwinContext", "make_twin", "prior_velocity_var", "register", "resolve",
           "twin_class"]
