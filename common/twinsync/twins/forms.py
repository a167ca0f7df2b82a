"""The Kalman twin's interfaces, which its scalar, batched and fleet forms share.

* :class:`~twinsync.twins.kalman.KalmanTwin`: one twin (any knowledge, packets in any order: it rewinds), a
  :class:`~twinsync.twins.Twin` on the arithmetic of :mod:`twinsync.twins.linear2`; on a
  :class:`~twinsync.nodes.TwinNode` with its :class:`~twinsync.monitor.health.SyncMonitor` (the single twin service,
  the fleet twin service's "one twin core per plant"); the reference.
* :func:`~twinsync.twins.batch.kalman_batch`: B whole runs at once, packets in order (the Monte Carlo).
* :class:`~twinsync.twins.online.OnlineKalmanFleet`: B honest twins and their monitors, tick by tick, packets in
  order (the fleet twin service vectorised, each bucket of a sharded fleet: :mod:`twinsync.fleet.shard`).

The scalar and the fleet form are each a :class:`KalmanFilter` (its constants: floats, or arrays of shape (B,),
:data:`twinsync.twins.linear2.Num`); the batched and the fleet form read them off B scalar twins
(:func:`stack_filters`). A tick of a twin with its monitor is a :class:`TwinTickOut` in either form
(:class:`~twinsync.nodes.TwinTick`, :class:`~twinsync.twins.online.TwinTicks`). Every form gives each run the
outputs of its scalar twin on a TwinNode, bit for bit (``test_every_kalman_twin_form_is_the_scalar_twin`` in
tests/test_forms.py).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, NamedTuple, Protocol, runtime_checkable

import numpy as np

from twinsync.twins import linear2 as lin

if TYPE_CHECKING:
    from twinsync.twins.kalman import KalmanTwin
    from twinsync.twins.linear2 import Coeffs, State


@runtime_checkable
class KalmanFilter(Protocol):
    """A Kalman twin's filter in the model's physical basis (:mod:`twinsync.twins.linear2`): one twin's constants
    (floats) or B twins' (arrays of shape (B,))."""

    m: Coeffs  # A, B, C and u0 of the identified model
    q: Any  # process-noise variance on the velocity, (m/s)^2
    r: Any  # measurement-noise variance, m^2
    u0: Any  # the model's input offset, rad


@runtime_checkable
class TwinTickOut(Protocol):
    """Tick k of a twin and its monitor: one twin (floats; None: no sample yet, cannot tell) or B (arrays of shape
    (B,); -1, NaN)."""

    k: int
    y: Any  # y'_k, m
    newest: Any  # the newest sample index received
    health: Any  # the sync test's statistic (>= 1 raises the alarm)
    sync_est: Any  # the estimated sync error, m
    alarm: Any  # bool: the twin has lost sync


class StackedFilter(NamedTuple):
    """B scalar Kalman twins' filters as one over B (arrays of shape (B,))."""

    m: Coeffs
    q: np.ndarray  # (m/s)^2
    r: np.ndarray  # m^2
    prior: State  # (x0, x1, p00, p01, p10, p11) of each twin's prior
    prior_y: np.ndarray  # C x of the prior, m: the output before the first packet (honest: 0)


def stack_filters(twins: Sequence[KalmanTwin]) -> StackedFilter:
    """What the batched and fleet forms read off B scalar twins: the model, the noise and the prior (x0, P0)."""
    x0 = np.array([t.x0[0, 0] for t in twins])
    x1 = np.array([t.x0[1, 0] for t in twins])
    P0 = np.array([t.P0 for t in twins])
    m = lin.Coeffs.stack([t.m for t in twins])
    return StackedFilter(m, np.array([t.q for t in twins]), np.array([t.r for t in twins]),
                         (x0, x1, P0[:, 0, 0], P0[:, 0, 1], P0[:, 1, 0], P0[:, 1, 1]), lin.output(x0, x1, m))


__all__ = ["KalmanFilter", "StackedFilter", "TwinTickOut", "stack_filters"]
