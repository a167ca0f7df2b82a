"""Fleets: N plants of one run, their sharding over twin processes, the live view and the fleet report."""

from twinsync._lazy import lazy_submodules, submodules

__all__ = submodules(__path__)
__getattr__ = lazy_submodules(__name__, tuple(__all__))
