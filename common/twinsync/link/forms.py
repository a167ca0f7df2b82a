"""The link's interfaces, which its scalar, batched and fleet forms share.

Per packet, in send order (:class:`Link`): :class:`~twinsync.link.netem.NetemLink` (any profile; the reference) and
:class:`~twinsync.link.impairment.ImpairmentLink` (an impairment of one fate per packet).

On a clock, each delivered copy held until it is due (:class:`HeldLink`): :class:`~twinsync.nodes.ProxyNode` (one
plant's packets through a Link) and :class:`~twinsync.nodes.fleet_proxy_node.FleetLinkNode` (a tick of every plant
of a fleet at once, on the paper's link). Their ``on_uplink`` differs in what it takes: one packet, or a tick's
columns.

A whole run: :func:`~twinsync.link.schedule.schedule` (each packet's fate and the tick each copy is released at, as
ProxyNode releases them in lockstep).

Every form gives each plant the fates of its NetemLink on a ProxyNode, packet for packet
(``test_every_link_form_gives_the_scalar_links_fates`` in tests/test_forms.py).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Protocol, runtime_checkable

if TYPE_CHECKING:
    from twinsync.link.netem import Delivery


@runtime_checkable
class Link(Protocol):
    """What the proxy needs of a link: the deliveries of each packet, in send order."""

    last_loss: str | None  # why the last packet sent was lost (random, burst, outage, queue), None if it was not

    def send(self, k: int, t: float) -> list[Delivery]:
        """Packet k sent at sample time t (s): [] if lost, one delivery, or two for a duplicate."""
        ...


@runtime_checkable
class HeldLink(Protocol):
    """A link on a clock (clock units: lockstep ticks or Unix ns): the copies delivered, held until due."""

    window: int  # samples: an uplink index must be within this of the newest one accepted
    newest: int  # the newest uplink sample index accepted (-1: none yet)
    sent: int  # packets whose fate was drawn
    lost: int  # of them, lost
    delivered: int  # packets released so far

    def release(self, now: int) -> Sequence[object]:
        """What is due at or before ``now``, oldest first."""
        ...

    def next_due(self) -> int | None:
        """The earliest due time held, or None if nothing is held."""
        ...


__all__ = ["HeldLink", "Link"]
