"""Scoring's interfaces, which its array and streaming forms share; the result types are in
:mod:`twinsync.scoring.result`.

* arrays (:mod:`twinsync.scoring.metrics`): :func:`twinsync.scoring.metrics.score` is a :class:`ScoreSeries` of a
  whole series; the in-process experiment, the Monte Carlo, ``report`` (:func:`twinsync.logs.run_log.run_result`)
  and the fleet evaluator (:meth:`twinsync.nodes.fleet_tally.FleetTally.scores`, per plant, whose result
  :mod:`twinsync.fleet.report` reads) score with it.
* streaming (:mod:`twinsync.scoring.streaming`): :class:`~twinsync.scoring.streaming.TwinScore` is a
  :class:`TwinScoring`, one aligned sample at a time with O(1) state, or many in turn (``add_many``, for speed:
  the evaluator's lockstep batches); :class:`~twinsync.scoring.streaming.RunScore` adds the plant's and the link's
  figures of a run; the single evaluator (:class:`~twinsync.nodes.EvaluatorNode`) scores with it.

Both give the same :class:`~twinsync.scoring.result.TwinMetrics`, bit for bit
(``test_every_scoring_form_gives_the_array_score`` in tests/test_forms.py).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol, runtime_checkable

if TYPE_CHECKING:
    import numpy as np

    from twinsync.scoring.result import TwinMetrics


class ScoreSeries(Protocol):
    """A twin's metrics from its whole aligned series (arrays in k order)."""

    def __call__(self, t: np.ndarray, r_true: np.ndarray, y_meas: np.ndarray, y_twin: np.ndarray,
                 fault_t: float | None = None, alarm: np.ndarray | None = None, fault: np.ndarray | None = None
                 ) -> TwinMetrics:
        """t in s, positions in m; with a fault at ``fault_t`` (s) the re-sync time; with ``alarm`` (bool per
        sample) the alarm's figures; with ``fault`` (bool per sample) the fault detector's."""
        ...


@runtime_checkable
class TwinScoring(Protocol):
    """A twin's metrics taken one aligned sample at a time, in k order."""

    def add(self, t: float, r: float, y: float, y_twin: float, alarm: bool = False, fault: bool = False) -> None:
        """One sample: t s, the true and the measured position and the twin's output (m), its alarm and fault
        flag."""
        ...

    def add_many(self, t: np.ndarray, r: np.ndarray, y: np.ndarray, y_twin: np.ndarray, alarm: np.ndarray,
                 fault: np.ndarray | None = None) -> None:
        """:meth:`add` of each sample in turn (float64 arrays, ``alarm`` bool), once the first two are taken by
        :meth:`add` (they set the series' period): the same state, bit for bit."""
        ...

    def metrics(self) -> TwinMetrics:
        """The metrics of the samples taken."""
        ...


__all__ = ["ScoreSeries", "TwinScoring"]
