"""Run logs in MCAP: the writer and reader, the run log layout, segments and export of in-process runs."""

from twinsync._lazy import lazy_submodules

__all__ = ["export", "log_time", "mcap_log", "run_log", "segment_paths", "segments"]
__getattr__ = lazy_submodules(__name__, tuple(__all__))
