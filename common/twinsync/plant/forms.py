"""The plant loop's one interface, which its scalar, batched and fleet forms share.

* :class:`~twinsync.plant.loop.LocalLoop`: one plant, one sample at a time (floats); the reference.
* :class:`~twinsync.plant.batch_loop.BatchLoop`: B plants of one :func:`~twinsync.plant.batch.plant_key` stepped
  together (arrays of shape (B,)).
* :class:`~twinsync.plant.batch_loop.FleetLoop`: a fleet's plants (BatchLoops and LocalLoops) in the fleet's order.

Each is a :class:`PlantLoop`: ``step()`` gives sample k as a :class:`PlantStep`. The whole-trace forms run a loop to
the end: :func:`~twinsync.plant.loop.simulate` (one plant) and :func:`~twinsync.plant.batch.simulate_batch` (B plants
at once). Every form gives each plant the numbers of its LocalLoop, bit for bit
(``test_every_plant_loop_form_is_the_scalar_loop`` in tests/test_forms.py).
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable


@runtime_checkable
class PlantStep(Protocol):
    """Sample k of one plant (floats) or of B plants (arrays of shape (B,)), SI units."""

    k: int
    t: float  # s since run start
    u: Any  # gear command applied over the coming period, rad (saturated)
    y: Any  # measured position, m
    r: Any  # true position, m
    rdot: Any  # true velocity, m/s
    setpoint: Any  # m
    off_beam: Any  # bool: the ball beyond the beam's ends


@runtime_checkable
class PlantLoop(Protocol):
    """Plant + local controller, one sample period a step."""

    Ts: float  # sample period, s

    def step(self) -> PlantStep:
        """Sample k (the next one); the plant then advances over [k Ts, (k+1) Ts) with its command held."""
        ...


__all__ = ["PlantLoop", "PlantStep"]
