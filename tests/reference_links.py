"""The reference links the node cores are tested against: a fixed one-way delay with independent loss
(:class:`FixedDelayBernoulli`, the fates ``network.model = "bernoulli"`` gives on the same generator) and the lockstep
link's semantics in a dozen lines (:class:`LockstepLink`). Test code: runs use
:class:`twinsync.link.netem.NetemLink` on :class:`twinsync.nodes.ProxyNode`."""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, field

import numpy as np

from twinsync.config import NetworkConfig
from twinsync.link.impairment import Fate, Impairment, Packet, delay_ticks


@dataclass
class FixedDelayBernoulli:
    """Fixed one-way delay (s) and independent (Bernoulli) loss with probability ``loss`` (the defaults: the
    configuration's ``[network]``)."""

    rng: np.random.Generator
    delay_s: float = NetworkConfig.delay_s
    loss: float = NetworkConfig.loss

    def __post_init__(self) -> None:
        if not (math.isfinite(self.delay_s) and self.delay_s >= 0):
            raise ValueError(f"delay must be >= 0 s (got {self.delay_s})")
        if not 0.0 <= self.loss < 1.0:
            raise ValueError(f"loss must be in [0, 1) (got {self.loss})")

    def fate(self, k: int) -> Fate:
        # one uniform draw per packet, always, so the stream does not depend on the loss value
        return Fate(lost=bool(self.rng.random() < self.loss), delay_s=self.delay_s)


def make_impairment(name: str, rng: np.random.Generator, **params) -> Impairment:
    """The reference model by name (``bernoulli``: :class:`FixedDelayBernoulli`)."""
    if name != "bernoulli":
        raise ValueError(f"unknown reference impairment {name!r} (known: bernoulli)")
    return FixedDelayBernoulli(rng=rng, **params)


@dataclass
class LockstepLink:
    """Tick-based shell around an impairment: ``send`` at the sample's tick, ``deliver(k)`` at tick k -- the
    lockstep link's semantics in a dozen lines (runs use :class:`twinsync.nodes.ProxyNode` on a lockstep clock)."""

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
