"""The fleet proxy's vectorised core, for the paper's link on every plant: a fixed delay with independent loss, the
same delay for every plant (the ``link`` path of :func:`twinsync.fastpath.fast_paths`). Then each plant's link draws
one uniform per packet from its own generator (lost if below its loss rate), so the fates of a whole tick are one
comparison of a (N,) array of uniforms drawn ahead in chunks (``rng.random(a)`` then ``rng.random(b)`` is
``rng.random(a + b)``, draw for draw) -- the same fates, packet for packet, as one
:class:`~twinsync.nodes.ProxyNode` per plant on :func:`twinsync.link.netem.uplink_link` (tested), and every
plant's packet of tick k is due at the same time. Any other fleet runs one ProxyNode per plant.

Without corruption no CRC is computed: the twin's CRC check is for corrupted copies, which this link never makes.

A form for speed only (the fleet proxy process), justified by bench/bench_forms.py: a fleet of 200 in 0.009 ms a
tick against 0.798 ms on a ProxyNode per plant (87x).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from twinsync.config import RunConfig, TwinConfig
from twinsync.draws import ChunkedDraws
from twinsync.fastpath import fast_paths
from twinsync.nodes.clock import Clock, Rejected  # noqa: F401 (Rejected: part of the API)
from twinsync.seeds import rng_for

CHUNK = 1000  # uniforms drawn ahead per plant


@dataclass(frozen=True)
class TickFates:
    """Every plant's fate of one uplink tick: lost (bool, (N,)), the delay (s) and when its copy is due."""

    k: int
    lost: np.ndarray
    delay_s: float
    due: int
    arrival_ns: int | None


@dataclass(frozen=True)
class HeldTick:
    """A tick's delivered packets in flight: their plants (fleet indices), the sample and when it is due."""

    due: int
    k: int
    t: float
    plants: np.ndarray
    u: np.ndarray
    y: np.ndarray
    sent_ns: int


class FleetLinkNode:
    """N paper links on a clock (module docstring), a :class:`~twinsync.link.forms.HeldLink`: ``on_uplink`` per
    tick, ``release(now)`` the ticks due."""

    def __init__(self, cfgs: list[RunConfig], clock: Clock, window: int = TwinConfig.window) -> None:
        if (why := fast_paths(cfgs).link) is not None:
            raise ValueError(f"not a fleet of fixed-delay, independent-loss links with one delay: {why}")
        self.N = len(cfgs)
        self.clock = clock
        self.window = window
        self.delay_s = cfgs[0].network.link().delay_s
        self.loss = np.array([c.network.link().loss for c in cfgs])
        self._draws = ChunkedDraws([rng_for(c.seed, "link") for c in cfgs], CHUNK, np.random.Generator.random)
        self._queue: deque[HeldTick] = deque()  # one delay for all: due times increase with k
        self.newest = -1
        self.sent = self.lost = self.delivered = 0
        self.missed = 0  # real time: ticks that never reached the proxy (skipped: _missed_before)

    def _uniforms(self) -> np.ndarray:
        """The next uniform of every plant's link (each its own generator, in the scalar order)."""
        return self._draws.next()

    def on_uplink(self, k: int, t: float, u: np.ndarray, y: np.ndarray, sent_ns: int, now: int
                  ) -> TickFates | Rejected:
        """Tick k's packets (every plant's u, y) sent at ``now`` (clock units): their fates, the delivered held."""
        if k != self.newest + 1:  # the fleet's plant sends every tick once, in order: anything else shifts the draws
            if not self._missed_before(k, now):
                return Rejected(f"uplink tick k={k} out of order (expected {self.newest + 1})")
            for _ in range(k - self.newest - 1):  # their draws, unused: tick k's fates are those the run draws for it
                self._uniforms()
            self.missed += k - self.newest - 1
        self.newest = k
        lost = self._uniforms() < self.loss
        due = self.clock.after(now, self.delay_s)
        keep = np.flatnonzero(~lost)
        self.sent += self.N
        self.lost += self.N - len(keep)
        if len(keep):
            self._queue.append(HeldTick(due, k, t, keep, u[keep], y[keep], sent_ns))
        return TickFates(k, lost, self.delay_s, due, self.clock.arrival_ns(due, k, sent_ns))

    def _missed_before(self, k: int, now: int) -> bool:
        """Real time: ticks newest+1 .. k-1 never came (lost before the proxy, e.g. a link that broke across a
        long stall) and k is one the plant has sent by ``now`` (one sample's slack for the hosts' clocks): go on
        from k. Never in lockstep (the plant's ticks all come, in order), nor a k from the future."""
        return self.clock.realtime and self.newest + 1 < k <= self.clock.sample_at(now) + 1

    def release(self, now: int) -> list[HeldTick]:
        """The held ticks due at or before ``now``, oldest first."""
        out = []
        q = self._queue
        while q and q[0].due <= now:
            out.append(q.popleft())
        self.delivered += sum(len(h.plants) for h in out)
        return out

    def next_due(self) -> int | None:
        return self._queue[0].due if self._queue else None


__all__ = ["CHUNK", "FleetLinkNode", "HeldTick", "Rejected", "TickFates"]
