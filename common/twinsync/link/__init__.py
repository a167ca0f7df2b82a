"""The uplink between plant and cloud: impairment models (fixed delay with loss, netem-like profiles) and the
batched delivery schedule. Pure: no transport, no clock."""

from twinsync._lazy import lazy_submodules, submodules

__all__ = submodules(__path__)
__getattr__ = lazy_submodules(__name__, tuple(__all__))
