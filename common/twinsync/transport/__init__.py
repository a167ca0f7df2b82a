"""The I/O wing for Zenoh: session configuration, the secure deployment, subscriber inboxes, scheduling."""

from twinsync._lazy import lazy_submodules, submodules

__all__ = submodules(__path__)
__getattr__ = lazy_submodules(__name__, tuple(__all__))
