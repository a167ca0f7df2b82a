"""The plant side: the nonlinear ball and beam, its local controller, faults, scenarios and the local loop,
scalar and batched."""

from twinsync._lazy import lazy_submodules, submodules

__all__ = submodules(__path__)
__getattr__ = lazy_submodules(__name__, tuple(__all__))
