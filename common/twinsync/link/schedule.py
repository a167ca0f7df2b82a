"""Each run's uplink as a delivery schedule: the fates drawn by the scalar link, on the run's own generator.

:func:`schedule` calls :func:`twinsync.link.netem.uplink_link` (a :class:`~twinsync.link.netem.NetemLink` on
``rng_for(seed, "link")``) once per sample in send order, exactly as :class:`~twinsync.nodes.ProxyNode` does in
:func:`~twinsync.studies.experiment.run_twin` (cheap: ~5 us a packet; for the paper's fixed delay with independent
loss, the same uniforms drawn at once: the ``link`` path of :func:`twinsync.fastpath.fast_paths`), and keeps when
each copy is due (the lockstep clock: the delay in whole periods, rounded up). A corrupted copy is dropped by the
twin node (its CRC-32 cannot match a single flipped bit), so it never reaches a twin or the monitor.

The batch twins cover the schedules that are *in order*: the copies that reach the twin, in the order the
proxy releases them (due tick, then k), have strictly increasing sample indices (no duplicate, no reordering).
Then every architecture takes every such packet as it comes (none is stale, too old or a duplicate) and the
Kalman twin never rewinds. A schedule that is not in order runs the scalar twin (:func:`in_order`).

The uniforms drawn at once are for speed only (the Monte Carlo's links), justified by bench/bench_forms.py: 0.06 ms
a 10 s run against 1.60 ms packet by packet (26x).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from twinsync.config import RunConfig
from twinsync.fastpath import fast_paths
from twinsync.link.impairment import delay_ticks
from twinsync.link.netem import NetemLink, NetemProfile, uplink_link
from twinsync.seeds import rng_for


@dataclass(frozen=True)
class Schedule:
    """One run's uplink: ``lost`` (bool per sample: no copy delivered), and the copies that reach the twin
    within the run, in release order: their sample index ``k`` and the tick ``due`` they are released at;
    ``in_order``: ``k`` strictly increasing (module docstring)."""

    lost: np.ndarray
    k: np.ndarray
    due: np.ndarray
    in_order: bool

    def arrival(self, n: int) -> np.ndarray:
        """Per sample, the tick its packet reaches the twin (-1: never within the run); in-order schedules only."""
        out = np.full(n, -1, dtype=np.int64)
        out[self.k] = self.due
        return out


def schedule(cfg: RunConfig, t: np.ndarray, fast: bool = True) -> Schedule:
    """The schedule of ``cfg``'s uplink for the sample times ``t`` (s) of its plant trace: drawn packet by packet
    by the scalar link, or (``fast``, for a link the ``link`` fast path covers) its uniforms drawn at once
    from the same generator (``rng.random(n)`` is n calls of ``rng.random()``; tested against the scalar link)."""
    Ts = cfg.plant.Ts
    n = len(t)
    profile = cfg.network.link()
    if fast and fast_paths(cfg).link is None:
        lost = rng_for(cfg.seed, "link").random(n) < profile.loss
        ks = np.flatnonzero(~lost)
        dues = ks + delay_ticks(profile.delay_s, Ts)
        keep = dues < n
        return Schedule(lost, ks[keep], dues[keep], True)
    return link_schedule(uplink_link(cfg), t, Ts)


def link_schedule(link: NetemLink, t: np.ndarray, Ts: float) -> Schedule:
    """The schedule of ``link`` (a fresh one) for samples sent at the times ``t`` (s), period ``Ts`` (s): packet by
    packet in send order, as the proxy sends them."""
    n = len(t)
    lost = np.zeros(n, bool)
    copies: list[tuple[int, int, int]] = []  # (due, k, seq): the proxy's heap order
    seq = 0
    for k, tk in enumerate(t.tolist()):
        deliveries = link.send(k, tk)
        if not deliveries:
            lost[k] = True
            continue
        for d in deliveries:
            due = k + delay_ticks(d.delay_s, Ts)
            if not d.corrupt and due < n:
                copies.append((due, k, seq))
            seq += 1
    copies.sort()
    ks = np.array([c[1] for c in copies], dtype=np.int64)
    dues = np.array([c[0] for c in copies], dtype=np.int64)
    return Schedule(lost, ks, dues, bool(np.all(np.diff(ks) > 0)))


def arrivals(profile: NetemProfile, n: int, Ts: float, rng: np.random.Generator, patterns: int) -> np.ndarray:
    """``patterns`` independent arrival patterns of ``profile``'s link over ``n`` samples sent every ``Ts`` s:
    (n, patterns) bool, True where an intact copy of the sample reaches the twin within the run (its due tick < n).
    Each pattern is a fresh :class:`~twinsync.link.netem.NetemLink` on its own generator spawned from ``rng``, so
    the loss process is the link's own (Gilbert-Elliott, 4-state, outages, flapping, queue drops, corruption)."""
    t = np.arange(n) * Ts
    out = np.zeros((n, patterns), bool)
    for i, g in enumerate(rng.spawn(patterns)):
        out[link_schedule(NetemLink(profile, g), t, Ts).k, i] = True
    return out


__all__ = ["Schedule", "arrivals", "link_schedule", "schedule"]
