"""Node cores: the algorithms of the proxy, the twin and the evaluator as pure, transport-free classes
driven by a :class:`~twinsync.nodes.clock.Clock`. A service is a thin shell that moves bytes between Zenoh
and its core; the in-process experiment runs the same cores.

The per-sample contract (lockstep, and the in-process experiment), at tick k:

1. the plant emits sample k (uplink (k, u_k, y_k), and the ground truth);
2. the proxy node takes it (``ProxyNode.on_uplink(sample, k)``: one fate draw, in send order; a delivered
   packet is held until tick k + ceil(delay / Ts)) and releases what is due at tick <= k
   (``ProxyNode.release(k)``, in (due, k) order): the one cloud frame of tick k, possibly empty;
3. the twin node receives that frame's packets and steps to k (``TwinNode.on_frame(k, packets)``),
   giving y'_k;
4. the evaluator node scores k once it has both the truth and y'_k (``EvaluatorNode.record``).

Realtime replaces ticks by Unix ns: the proxy holds each packet for its delay in wall time from the plant's send
time (``RealtimeClock.after``; never released before it arrived; a send time that is no transport time counts
from the arrival), the twin steps tick k at t0 + (k + 1/2) period with whatever has arrived by then
(``TwinNode.due``/``tick(now)``) and records how late it ran (:class:`~twinsync.nodes.clock.Lateness`).

Inputs a core refuses (a duplicate uplink k, a cloud frame for a past tick) come back as
:class:`~twinsync.nodes.clock.Rejected` with a one-line reason instead of an exception.
"""

import importlib
from typing import TYPE_CHECKING

#: each name of this package and the module (in it) that defines it: imported when first used (PEP 562), so a
#: service imports only the cores it runs (the plant and the twin never import the evaluator's scoring)
_WHERE = {"TICK_PHASE": "clock", "Clock": "clock", "Lateness": "clock", "LockstepClock": "clock",
          "RealtimeClock": "clock", "Rejected": "clock", "fell_behind": "clock",
          "EvaluatorNode": "evaluator_node", "Live": "evaluator_node",
          "Held": "proxy_node", "ProxyNode": "proxy_node", "Sent": "proxy_node", "link_event": "proxy_node",
          "TwinNode": "twin_node", "TwinTick": "twin_node"}

if TYPE_CHECKING:
    from twinsync.nodes.clock import (
        TICK_PHASE,
        Clock,
        Lateness,
        LockstepClock,
        RealtimeClock,
        Rejected,
        fell_behind,
    )
    from twinsync.nodes.evaluator_node import EvaluatorNode, Live
    from twinsync.nodes.proxy_node import Held, ProxyNode, Sent, link_event
    from twinsync.nodes.twin_node import TwinNode, TwinTick


def __getattr__(name: str):
    if name not in _WHERE:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{_WHERE[name]}"), name)
    globals()[name] = value  # once: the next lookup is the module's own
    return value


__all__ = [
    "TICK_PHASE",
    "Clock",
    "EvaluatorNode",
    "Held",
    "Lateness",
    "Live",
    "LockstepClock",
    "ProxyNode",
    "RealtimeClock",
    "Rejected",
    "Sent",
    "TwinNode",
    "TwinTick",
    "fell_behind",
    "link_event",
]
