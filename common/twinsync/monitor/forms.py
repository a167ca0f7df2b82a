"""The sync monitor's one interface, which its scalar, batched and fleet forms share.

* :class:`~twinsync.monitor.health.SyncMonitor`: one twin's test, steppable (any packet order); the reference.
* :func:`~twinsync.monitor.batch.monitor_batch`: B whole runs at once, packets in order (the Monte Carlo).
* :class:`~twinsync.twins.online.OnlineMonitor`: B twins' tests tick by tick, packets in order (the fleet twin's
  vectorised core).

The scalar and the fleet form are each a :class:`SyncTest` (the batched and the fleet form read B scalar monitors'
constants with :func:`stack_tests`); every form's output is a :class:`HealthOut`
(:class:`~twinsync.monitor.health.Health` of one tick, :class:`~twinsync.monitor.batch.MonitorOut` of B runs or
twins). Every form gives the health, estimate and alarm of the scalar monitor, bit for bit
(``test_every_monitor_form_is_the_scalar_monitor`` in tests/test_forms.py).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class HealthOut(Protocol):
    """The test's output: of one twin and tick (floats; None: cannot tell) or of many (arrays; NaN)."""

    health: Any  # e^ / threshold: >= 1 raises the alarm
    sync_est: Any  # e^, the estimated sync error over the window, m
    alarm: Any  # bool: raised (the twin has lost sync)


@runtime_checkable
class SyncTest(Protocol):
    """The test's constants (one twin: floats; B twins: the per-twin ones as arrays of shape (B,)) and its step."""

    n_window: int  # samples in a full window
    min_n: int  # residuals the test needs
    keep: int  # past outputs kept for residuals
    limit: Any  # m, the largest residual that counts
    r_var: Any  # the sensor-noise variance R, m^2
    band: Any  # the in-sync band's share of |mean(y')|
    z: Any  # standard deviations beyond the band that raise the alarm

    def output(self, k: int, y_twin: Any) -> HealthOut:
        """The twin showed y'_k (m) at tick k: the residuals due are added, the old expired; the test after it."""
        ...


class StackedTest(NamedTuple):
    """The constants of B scalar tests stepped together: the window's as one, the others per test (arrays (B,))."""

    n_window: int
    min_n: int
    keep: int
    limit: np.ndarray  # m
    r_var: np.ndarray  # m^2
    band: np.ndarray
    z: np.ndarray


def stack_tests(tests: Sequence[SyncTest]) -> StackedTest:
    """What the batched and fleet forms read off B scalar monitors (one window, minimum and keep for all:
    ValueError otherwise)."""
    t0 = tests[0]
    if any((t.n_window, t.min_n, t.keep) != (t0.n_window, t0.min_n, t0.keep) for t in tests):
        raise ValueError("monitors stepped together need one window, minimum and keep")
    return StackedTest(t0.n_window, t0.min_n, t0.keep, *(np.array([getattr(t, f) for t in tests])
                                                          for f in ("limit", "r_var", "band", "z")))


__all__ = ["HealthOut", "StackedTest", "SyncTest", "stack_tests"]
