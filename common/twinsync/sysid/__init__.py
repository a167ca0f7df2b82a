"""System identification: the identified model as data and the ARMAX fit by prediction-error minimisation."""

from twinsync._lazy import lazy_submodules

__all__ = ["armax", "model"]
__getattr__ = lazy_submodules(__name__, tuple(__all__))
