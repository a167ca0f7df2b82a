"""Network impairment between plant and cloud (pure: no transport, no clock).

A link decides each packet's fate from a seeded generator, one packet at a time in send order: ``send(k, t)``
returns its deliveries (none if lost, two for a duplicate, each with its delay and whether it arrives
corrupted; :class:`twinsync.link.netem.NetemLink`). The proxy applies them on its clock (wall time, or sample ticks
in lockstep) through :class:`twinsync.nodes.ProxyNode`.

The run's ``network.model`` is picked by name from :data:`IMPAIRMENTS`, each a way to describe the link as a
:class:`~twinsync.link.netem.NetemProfile`: ``bernoulli`` (the paper's fixed delay and independent loss: exactly
the fates of the reference ``FixedDelayBernoulli`` of tests/reference_links.py on the same generator) and
``netem`` (the whole profile of ``[network.netem]``). An :class:`Impairment` draws one fate per packet; the proxy
node takes it as a :class:`~twinsync.link.forms.Link` (:func:`as_link`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple, Protocol

from twinsync.link.forms import Link
from twinsync.link.netem import Delivery, NetemProfile


class Packet(NamedTuple):
    """One plant sample (k, u_k, y_k) as it travels to the cloud (immutable; a named tuple: cheap to make, one
    per sample on the hot path)."""

    k: int  # sample index
    t: float  # sample time, s since run start
    u: float  # gear command, rad
    y: float  # measured ball position, m


class Fate(NamedTuple):
    """A packet's fate: lost, or delivered after ``delay_s``."""

    lost: bool
    delay_s: float  # one-way delay if delivered, s


class Impairment(Protocol):
    def fate(self, k: int) -> Fate:
        """Fate of the next packet (sample index ``k``), drawn in send order."""
        ...


def _bernoulli_profile(net) -> NetemProfile:
    return NetemProfile(delay_s=net.delay_s, loss=net.loss)


def _netem_profile(net) -> NetemProfile:
    return net.netem


#: ``network.model`` -> the link it describes, as a netem profile of the ``[network]`` section.
IMPAIRMENTS: dict[str, Callable[..., NetemProfile]] = {"bernoulli": _bernoulli_profile, "netem": _netem_profile}


class ImpairmentLink:
    """An :class:`Impairment` (one fate per packet) as a :class:`~twinsync.link.forms.Link`: no delivery if lost,
    else one."""

    def __init__(self, impairment: Impairment) -> None:
        self.impairment = impairment
        self.last_loss: str | None = None

    def send(self, k: int, t: float) -> list[Delivery]:
        fate = self.impairment.fate(k)
        self.last_loss = "random" if fate.lost else None
        return [] if fate.lost else [Delivery(fate.delay_s)]


def as_link(x: Link | Impairment) -> Link:
    """A link as it is, an impairment wrapped (:class:`ImpairmentLink`)."""
    return x if hasattr(x, "send") else ImpairmentLink(x)  # type: ignore[return-value]


def delay_ticks(delay_s: float, Ts: float) -> int:
    """A delay in whole sample periods (rounded up; 40 ms at 10 ms -> 4)."""
    return max(0, math.ceil(delay_s / Ts - 1e-9))


__all__ = ["Fate", "IMPAIRMENTS", "Impairment", "ImpairmentLink", "Link", "Packet", "as_link", "delay_ticks"]
