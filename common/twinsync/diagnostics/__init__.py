"""Bench-only diagnostics: stage traces, start-up timelines, the bytecode cache location."""

from twinsync._lazy import lazy_submodules

__all__ = ["bytecode", "stage_trace", "startup_trace"]
__getattr__ = lazy_submodules(__name__, tuple(__all__))
