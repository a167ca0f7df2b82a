"""The wire: key expressions, message types, their encoding and JSON Schemas (single-plant and fleet), and their
authentication (the run secret and every message's MAC)."""

from twinsync._lazy import lazy_submodules, submodules

__all__ = submodules(__path__)
__getattr__ = lazy_submodules(__name__, tuple(__all__))
