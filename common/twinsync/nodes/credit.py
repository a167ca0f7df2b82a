"""Lockstep flow control by credit: the plant runs at most W samples ahead of what the evaluator has taken.

The evaluator grants by absolute sample index (:class:`CreditGrant`: "samples below ``upto`` may be sent",
``upto`` = its progress + W), as it takes batches in and again on a timer, so a later grant supersedes a lost
one. The plant (:class:`CreditGate`) sends a batch once it lies below the grant. A gate that has waited
``stall_s`` without any new grant goes on by that batch anyway (counted in ``stalls``): a grantor that is gone
or restarting slows the plant, it never hangs it; and the evaluator's progress follows the ground truth instead
of the twin's output while that has been silent for a while (a twin restarting, or stopped by a proxy outage:
:meth:`~twinsync.nodes.EvaluatorNode.credit_progress`). Credit changes the pace only: every service still
takes every sample in order, so the numbers of a run are those of the in-process run whatever W and B are.

Times given to these cores are monotonic seconds; transport-free.
"""

from __future__ import annotations

import math

STALL_S = 1.0  # s: a plant waiting this long with no new grant sends its next batch anyway
REGRANT_S = 0.25  # s: the evaluator repeats its newest grant at least this often


class CreditGate:
    """The plant's side: the samples below ``granted`` may be sent (W of them before any grant)."""

    def __init__(self, window: int, stall_s: float = STALL_S) -> None:
        self.granted = int(window)
        self.stall_s = stall_s
        self.stalls = 0  # batches sent without a grant (none came for stall_s)
        self._waiting_since: float | None = None

    def grant(self, upto: int, now: float) -> None:
        """A grant came: samples below ``upto`` may be sent (an older grant than the newest changes nothing)."""
        if upto > self.granted:
            self.granted = int(upto)
            if self._waiting_since is not None:
                self._waiting_since = now

    def may_send(self, upto: int, now: float) -> bool:
        """Whether the samples below ``upto`` may be sent now: granted, or no new grant for ``stall_s`` while
        waiting for them (then they are, and the wait is counted in ``stalls``)."""
        if upto <= self.granted:
            self._waiting_since = None
            return True
        if self._waiting_since is None:
            self._waiting_since = now
        elif now - self._waiting_since >= self.stall_s:
            self.stalls += 1
            self.granted = int(upto)
            self._waiting_since = None
            return True
        return False


class CreditGrant:
    """The evaluator's side: the grant to publish for a progress (samples taken), when it grows and on a timer."""

    def __init__(self, window: int, regrant_s: float = REGRANT_S) -> None:
        self.window = int(window)
        self.regrant_s = regrant_s
        self.sent = -1  # the newest grant published
        self._sent_at = -math.inf

    def due(self, progress: int, now: float) -> int | None:
        """The grant to publish now for ``progress`` (the samples below it are taken), or None: a grant that grew,
        or the newest one again once ``regrant_s`` has passed since the last."""
        upto = int(progress) + self.window
        if upto > self.sent or now - self._sent_at >= self.regrant_s:
            self.sent = max(self.sent, upto)
            self._sent_at = now
            return self.sent
        return None


__all__ = ["CreditGate", "CreditGrant", "REGRANT_S", "STALL_S"]
