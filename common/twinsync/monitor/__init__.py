"""A twin's sync monitor: the test on its error against what it receives, scalar and batched."""

from twinsync._lazy import lazy_submodules, submodules

__all__ = submodules(__path__)
__getattr__ = lazy_submodules(__name__, tuple(__all__))
