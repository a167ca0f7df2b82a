"""The wire: key expressions, message types, their encoding and JSON Schemas (single-plant and fleet)."""

from twinsync._lazy import lazy_submodules

__all__ = ["auth", "fleet", "messages", "run_start"]
__getattr__ = lazy_submodules(__name__, tuple(__all__))
