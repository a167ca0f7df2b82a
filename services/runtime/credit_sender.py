"""The sending side of lockstep credit flow control, wired to a service's shell: the plant and a replay in its
place send their samples in batches, each once the evaluator's credit covers it.

The decisions are the pure :class:`~twinsync.nodes.credit.CreditGate`'s; this module only takes the grants off
the credit key (a bad or foreign one counted) and waits for them, never while the evaluator is gone.
"""

from __future__ import annotations

import time

from twinsync.limits import Refusal
from twinsync.nodes.credit import CreditGate
from twinsync.services.runtime.shell import PeerWatch, Shell, get, get_nowait
from twinsync.wire.messages import WireError, decode_credit


class CreditSender:
    """Waits until the samples below an index may be sent (``wait_for_credit``), from the grants on the
    credit key. Subscribe before announcing: build it before ``Shell.announce``."""

    def __init__(self, sh: Shell, evaluator: PeerWatch) -> None:
        self._sh = sh
        self._plant = sh.keys.plant
        self._evaluator = evaluator
        self._credit = sh.subscribe(sh.keys.credit)
        self.gate = CreditGate(sh.cfg.lockstep.window)

    def _take(self, item) -> None:
        """One grant off the credit key (a bad one counted)."""
        try:
            c = decode_credit(item[1])
        except WireError as exc:
            self._sh.count_bad(item[0], Refusal("malformed", str(exc)))
            return
        if c.plant != self._plant:
            self._sh.count_bad(item[0], Refusal("other-plant", f"credit for another plant, not {self._plant!r}"))
            return
        self.gate.grant(c.upto, time.monotonic())

    def wait_for_credit(self, upto: int) -> None:
        """Return once the samples below ``upto`` may be sent: granted, the gate's stall passed, or the evaluator
        gone (then the reliable publishers' backpressure paces the sender)."""
        credit, gate, evaluator = self._credit, self.gate, self._evaluator
        while (item := get_nowait(credit)) is not None:  # every grant queued (the newest counts)
            self._take(item)
        while not gate.may_send(upto, time.monotonic()) and evaluator.gone_for() is None:
            if (item := get(credit, 0.05)) is not None:
                self._take(item)

    def stall_note(self, who: str) -> str | None:
        """One line on the batches sent without credit, or None if there were none."""
        gate = self.gate
        if not gate.stalls:
            return None
        return f"{who}: {gate.stalls} batches sent without credit (no grant for {gate.stall_s:g} s)"
