"""System identification: the identified model as data and the ARMAX fit by prediction-error minimisation."""

from twinsync._lazy import lazy_submodules, submodules

__all__ = submodules(__path__)
__getattr__ = lazy_submodules(__name__, tuple(__all__))
