"""Cloud digital twins behind one small interface, picked by name from :data:`REGISTRY`.

A twin is fed the plant samples that the network delivered (``receive``) and is stepped once per cloud
sample time (``step(k)``), returning y'_k (m) for its "now" k from what has arrived by then.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

from twinsync.config import ControllerConfig, NoiseConfig, PlantConfig, RunConfig, ScenarioConfig, TwinConfig
from twinsync.impairment import Packet

if TYPE_CHECKING:
    from twinsync.sysid import IdentifiedModel


@dataclass(frozen=True)
class TwinContext:
    """What the cloud is given: the identified model, the scenario (setpoints, r0), the local controller's
    design with the sampling and saturation it runs at (for architecture I), the noise covariances (for
    architecture II) and the twin's own settings."""

    model: IdentifiedModel
    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    controller_plant: PlantConfig = field(default_factory=PlantConfig)  # the controller's Ts, saturation, sign
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    settings: TwinConfig = field(default_factory=TwinConfig)

    @classmethod
    def of_run(cls, cfg: RunConfig, model: IdentifiedModel) -> TwinContext:
        return cls(model=model, scenario=cfg.scenario, controller=cfg.controller, controller_plant=cfg.plant,
                   noise=cfg.noise, settings=cfg.twin)


class Twin(Protocol):
    name: str

    def receive(self, pkt: Packet) -> None:
        """A plant sample arrived from the network."""
        ...

    def step(self, k: int) -> float:
        """Advance to cloud sample time k and return the twin's output y'_k (m)."""
        ...


#: Every architecture by name, and the module (in this package) that registers it: imported when first used,
#: so naming and listing architectures (CLI help, config checks) costs no numerical imports.
ARCHITECTURES: dict[str, str] = {"controller-copy": "controller_copy", "kalman": "kalman",
                                 "kalman-nowcast": "kalman", "pid-tracking": "pid_tracking"}
REGISTRY: dict[str, Callable[[TwinContext], Twin]] = {}
ALIASES = {"I": "controller-copy", "II": "kalman", "III": "pid-tracking", "1": "controller-copy",
           "2": "kalman", "3": "pid-tracking"}
PAPER_ARCHS = ("controller-copy", "kalman", "pid-tracking")


def register(name: str):
    def deco(cls):
        REGISTRY[name] = cls
        cls.name = name
        return cls

    return deco


def resolve(name: str) -> str:
    """Canonical architecture name for a name or the paper's numeral; ValueError if unknown."""
    canonical = ALIASES.get(name, ALIASES.get(name.upper(), name))
    if canonical not in ARCHITECTURES:
        known = ", ".join(list(ARCHITECTURES) + ["I", "II", "III"])
        raise ValueError(f"unknown architecture {name!r} (known: {known})")
    return canonical


def twin_class(name: str) -> Callable[[TwinContext], Twin]:
    canonical = resolve(name)
    if canonical not in REGISTRY:
        importlib.import_module(f"{__name__}.{ARCHITECTURES[canonical]}")
    return REGISTRY[canonical]


def make_twin(name: str, ctx: TwinContext) -> Twin:
    return twin_class(name)(ctx)
