"""The wire: key expressions, message types, their encoding and JSON Schemas (single-plant and fleet)."""

from twinsync._lazy import lazy_submodules, submodules

__all__ = submodules(__path__)
__getattr__ = lazy_submodules(__name__, tuple(__all__))
