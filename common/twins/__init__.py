"""Cloud digital twins behind one small interface, picked by name from :data:`REGISTRY`.

A twin is fed the plant samples that the network delivered (``receive``) and is stepped once per cloud
sample time (``step(k)``), returning y'_k (m) for its "now" k from what has arrived by then.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

from common.controller import PIDConfig
from common.impairment import Packet
from common.scenario import Scenario
from common.sysid import IdentifiedModel


@dataclass(frozen=True)
class TwinContext:
    """What the cloud knows: the identified model, the scenario (setpoints, r0) and the local controller's
    design (for architecture I), and the paper's noise covariances (for architecture II)."""

    model: IdentifiedModel
    scenario: Scenario
    pid: PIDConfig = field(default_factory=PIDConfig)
    process_var: float = 5e-6  # (m/s)^2 per sample, on the ball velocity
    measurement_var: float = 1e-3  # m^2


class Twin(Protocol):
    name: str

    def receive(self, pkt: Packet) -> None:
        """A plant sample arrived from the network."""
        ...

    def step(self, k: int) -> float:
        """Advance to cloud sample time k and return the twin's output y'_k (m)."""
        ...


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
    if canonical not in REGISTRY:
        known = ", ".join(list(REGISTRY) + ["I", "II", "III"])
        raise ValueError(f"unknown architecture {name!r} (known: {known})")
    return canonical


def make_twin(name: str, ctx: TwinContext) -> Twin:
    return REGISTRY[resolve(name)](ctx)


# populate the registry
from common.twins import controller_copy, kalman, pid_tracking  # noqa: E402,F401
