"""Studies in one process: the paper's experiment, Monte Carlo over many runs, sweeps, the model cache."""

from twinsync._lazy import lazy_submodules, submodules

__all__ = submodules(__path__)
__getattr__ = lazy_submodules(__name__, tuple(__all__))
