"""Run logs in MCAP: the writer and reader, the run log layout, segments and export of in-process runs."""

from twinsync._lazy import lazy_submodules, submodules

__all__ = submodules(__path__)
__getattr__ = lazy_submodules(__name__, tuple(__all__))
