"""What a person reads: the paper-style table and the PNG figures."""

from twinsync._lazy import lazy_submodules

__all__ = ["plots", "sweep_plots", "table"]
__getattr__ = lazy_submodules(__name__, tuple(__all__))
