"""Scoring a run: the metrics, their streaming form, the bounds, what a model's uncertainty costs and recovery after a
service was down."""

from twinsync._lazy import lazy_submodules, submodules

__all__ = submodules(__path__)
__getattr__ = lazy_submodules(__name__, tuple(__all__))
