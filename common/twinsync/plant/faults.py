"""Plant faults as scenario data: each kind changes the physical plant from a given time on, behind one
interface, picked by name from :data:`FAULTS`.

A fault is a ``[[faults]]`` table of the run configuration (:class:`~twinsync.config.FaultConfig`)::

    [[faults]]
    kind = "actuator-gain"   # mass | sensor-bias | actuator-gain | actuator-stuck
    t_s = 30.0               # from this time on, s (within the run)
    value = 0.7              # the kind's parameter (below)

====================  ==========================================================================================
kind                  value and effect
====================  ==========================================================================================
``mass``              factor on the ball mass m (> 0); the inertia J is kept (a heavier ball of the same J), so
                      the linearised gain changes: K = -m g d / (L (J/R^2 + m)). (A solid ball scaled in
                      density scales J with m and leaves K unchanged: that fault would be invisible.)
``sensor-bias``       a bias added to the measured position, m
``actuator-gain``     factor on the gear angle the servo delivers (>= 0; 0.7 is "-30 %"); the command sent on
                      the uplink is unchanged: the cloud sees commands, not the gear
``actuator-stuck``    the gear stays at the angle it had at ``t_s`` (``value`` unused; give 0)
====================  ==========================================================================================

The plant applies a fault at the first sample at or after ``t_s``; the local controller and the twins are not
told (a twin must notice it from what arrives).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:  # the configuration checks a fault's kind here: the faults import none of it
    from twinsync.config import FaultConfig, PlantConfig, RunConfig


class Fault(Protocol):
    """One active fault: it may change the plant's parameters, the applied gear angle and the measurement."""

    def params(self, plant: PlantConfig) -> PlantConfig: ...

    def actuator(self, theta_cmd: float, theta_now: float) -> float: ...

    def measurement(self, y: float) -> float: ...


@dataclass
class _NoChange:
    value: float

    def params(self, plant: PlantConfig) -> PlantConfig:
        return plant

    def actuator(self, theta_cmd: float, theta_now: float) -> float:
        return theta_cmd

    def measurement(self, y: float) -> float:
        return y


class MassFault(_NoChange):
    def params(self, plant: PlantConfig) -> PlantConfig:
        return replace(plant, m=plant.m * self.value)


class SensorBias(_NoChange):
    def measurement(self, y: float) -> float:
        return y + self.value


class ActuatorGain(_NoChange):
    def actuator(self, theta_cmd: float, theta_now: float) -> float:
        return self.value * theta_cmd


@dataclass
class ActuatorStuck(_NoChange):
    stuck_at: float | None = None

    def actuator(self, theta_cmd: float, theta_now: float) -> float:
        if self.stuck_at is None:
            self.stuck_at = theta_now
        return self.stuck_at


FAULTS: dict[str, Callable[[float], Fault]] = {
    "mass": MassFault,
    "sensor-bias": SensorBias,
    "actuator-gain": ActuatorGain,
    "actuator-stuck": ActuatorStuck,
}


class FaultSchedule:
    """The faults of a run, switched on at their times; ``advance(t)`` once per sample, then ask."""

    def __init__(self, faults: tuple[FaultConfig, ...]):
        self.pending = sorted(faults, key=lambda f: f.t_s)
        self.active: list[Fault] = []

    def advance(self, t: float) -> bool:
        """Activate the faults due at time t (s); True if any became active now."""
        changed = False
        while self.pending and self.pending[0].t_s <= t + 1e-12:
            f = self.pending.pop(0)
            self.active.append(FAULTS[f.kind](f.value))
            changed = True
        return changed

    def params(self, plant: PlantConfig) -> PlantConfig:
        for f in self.active:
            plant = f.params(plant)
        return plant

    def actuator(self, theta_cmd: float, theta_now: float) -> float:
        for f in self.active:
            theta_cmd = f.actuator(theta_cmd, theta_now)
        return theta_cmd

    def measurement(self, y: float) -> float:
        for f in self.active:
            y = f.measurement(y)
        return y


def first_fault_s(cfg: RunConfig) -> float | None:
    """The time of the run's first plant fault, s (None without faults)."""
    return min((f.t_s for f in cfg.faults), default=None)


__all__ = ["ActuatorGain", "ActuatorStuck", "FAULTS", "Fault", "FaultSchedule", "MassFault", "SensorBias",
           "first_fault_s"]
