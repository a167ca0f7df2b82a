"""Network impairment between plant and cloud (pure: no transport, no clock).

A link decides each packet's fate from a seeded generator, one packet at a time in send order: ``send(k, t)``
returns its deliveries (none if lost, two for a duplicate, each with its delay and whether it arrives
corrupted; :class:`twinsync.link.netem.NetemLink`). The proxy applies them on its clock (wall time, or sample ticks
in lockstep) through :class:`twinsync.nodes.ProxyNode`.

The run's ``network.model`` is picked by name from :data:`IMPAIRMENTS`, each a way to describe the link as a
:class:`~twinsync.link.netem.NetemProfile`: ``bernoulli`` (the paper's fixed delay and independent loss: exactly
the fates of :class:`FixedDelayBernoulli` on the same generator) and ``netem`` (the whole profile of
``[network.netem]``). :class:`FixedDelayBernoulli` and :class:`LockstepLink` stay as the small reference
implementations the node cores are tested against.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, NamedTuple, Protocol

from twinsync.link.netem import Delivery, NetemProfile

if TYPE_CHECKING:
    import numpy as np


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


@dataclass
class FixedDelayBernoulli:
    """Fixed one-way delay (s) and independent (Bernoulli) loss with probability ``loss``."""

    rng: np.random.Generator
    delay_s: float = 0.040
    loss: float = 0.025

    def __post_init__(self) -> None:
        if not (math.isfinite(self.delay_s) and self.delay_s >= 0):
            raise ValueError(f"delay must be >= 0 s (got {self.delay_s})")
        if not 0.0 <= self.loss < 1.0:
            raise ValueError(f"loss must be in [0, 1) (got {self.loss})")

    def fate(self, k: int) -> Fate:
        # one uniform draw per packet, always, so the stream does not depend on the loss value
        return Fate(lost=bool(self.rng.random() < self.loss), delay_s=self.delay_s)


def _bernoulli_profile(net) -> NetemProfile:
    return NetemProfile(delay_s=net.delay_s, loss=net.loss)


def _netem_profile(net) -> NetemProfile:
    return net.netem


#: ``network.model`` -> the link it describes, as a netem profile of the ``[network]`` section.
IMPAIRMENTS: dict[str, Callable[..., NetemProfile]] = {"bernoulli": _bernoulli_profile, "netem": _netem_profile}


def make_impairment(name: str, rng: np.random.Generator, **params) -> Impairment:
    """The reference model by name (``bernoulli``: :class:`FixedDelayBernoulli`), for tests and studies."""
    if name != "bernoulli":
        raise ValueError(f"unknown reference impairment {name!r} (known: bernoulli)")
    return FixedDelayBernoulli(rng=rng, **params)


class Link(Protocol):
    """What the proxy needs of a link: the deliveries of each packet, in send order."""

    last_loss: str | None  # why the last packet sent was lost (random, burst, outage, queue), None if it was not

    def send(self, k: int, t: float) -> list[Delivery]:
        ...


class ImpairmentLink:
    """An :class:`Impairment` (one fate per packet) as a :class:`Link`: no delivery if lost, else one."""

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


@dataclass
class LockstepLink:
    """Tick-based shell around an impairment: ``send`` at the sample's tick, ``deliver(k)`` at tick k -- the
    lockstep link's semantics in a dozen lines, kept as the reference the node cores are tested against (runs
    use :class:`twinsync.nodes.ProxyNode` on a lockstep clock)."""

    impairment: Impairment
    Ts: float
    _queue: list[tuple[int, int, Packet]] = field(default_factory=list)
    sent: int = 0
    lost: int = 0

    def send(self, pkt: Packet) -> tuple[Fate, int | None]:
        """Push a packet; returns its fate and arrival tick (None if lost)."""
        fate = self.impairment.fate(pkt.k)
        self.sent += 1
        if fate.lost:
            self.lost += 1
            return fate, None
        arrival = pkt.k + delay_ticks(fate.delay_s, self.Ts)
        heapq.heappush(self._queue, (arrival, pkt.k, pkt))
        return fate, arrival

    def deliver(self, tick: int) -> list[Packet]:
        """Packets whose arrival tick is <= ``tick``, in arrival then sample order."""
        out = []
        while self._queue and self._queue[0][0] <= tick:
            out.append(heapq.heappop(self._queue)[2])
        return out


__all__ = ["Fate", "FixedDelayBernoulli", "IMPAIRMENTS", "Impairment", "ImpairmentLink", "Link", "LockstepLink",
           "Packet", "as_link", "delay_ticks", "make_impairment"]
