"""The proxy's link models against the Linux kernel's own, on a real link: two network namespaces joined by a
veth pair, UDP probes sent across (tests/kernel_probe.py, kernel receive timestamps).

- ``tc netem delay 40ms loss 2.5%`` against the proxy's paper profile: delay and loss. Skips where the kernel
  has no netem (this kind of host: "Specified qdisc kind is unknown"), with that reason.
- ``tc tbf`` (a token bucket rate limit) against the netem rate model of :class:`twinsync.link.netem.NetemLink`: a
  burst of packets leaves at the rate, one transmission time apart.
- nftables ``numgen random`` drops (independent loss) against the netem random loss model: loss rate and loss
  bursts.

Statistics are compared within their sampling error; the rate over a whole burst, from kernel timestamps.
Everything is set up and torn down here; each part skips, naming why, where namespaces, tc or nft are missing.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from tests.netns import PORT, _run, skip_unless_tools
from twinsync.link.netem import NetemLink, NetemProfile
from twinsync.seeds import rng_for

UDP_IP_ETH = 8 + 20 + 14  # bytes a UDP payload carries on the veth (what tbf counts)


def _bursts(lost: np.ndarray) -> list[int]:
    """Lengths of the runs of consecutive lost packets."""
    runs, n = [], 0
    for x in lost:
        if x:
            n += 1
        elif n:
            runs.append(n)
            n = 0
    return runs + ([n] if n else [])


def test_kernel_netem_against_the_proxys_paper_profile(pair):
    pair.qdisc("netem", "delay", "40ms", "loss", "2.5%")
    n = 4000
    got = pair.probe(n, 64, 0.001)
    seqs = {s for s, _, _ in got}
    lost = np.array([k not in seqs for k in range(n)])
    delays = np.array([(rx - tx) / 1e9 for _, tx, rx in got])
    p, se = 0.025, math.sqrt(0.025 * 0.975 / n)
    assert abs(lost.mean() - p) < 5 * se
    model = NetemLink(NetemProfile(delay_s=0.040, loss=0.025), rng_for(0, "link"))
    model_lost = np.array([not model.send(k, k * 0.001) for k in range(n)])
    assert abs(lost.mean() - model_lost.mean()) < 5 * math.sqrt(2) * se
    assert abs(float(np.median(delays)) - 0.040) < 0.002  # netem's delay; a few 0.1 ms of stack on top


def test_kernel_tbf_rate_limit_against_the_proxys_rate_model(pair):
    rate_bps, payload, n = 4_000_000, 958, 250
    wire = payload + UDP_IP_ETH  # 1000 bytes on the veth
    pair.qdisc("tbf", "rate", f"{rate_bps}bit", "burst", "1600", "limit", "1000000")
    got = pair.probe(n, payload, 0.0)  # back to back: the queue builds, the bucket sets the pace
    assert [s for s, _, _ in got] == list(range(n))  # a rate limit drops nothing (the limit holds the burst)
    rx = np.array([x for _, _, x in got], dtype=np.int64)
    # the model: the same packets sent at once through the netem rate model leave one transmission time apart
    model = NetemLink(NetemProfile(rate_bps=rate_bps, packet_bytes=wire, limit=n + 1), np.random.default_rng(0))
    departures = np.array([model.send(k, 0.0)[0].delay_s for k in range(n)])
    tx_model = float(np.mean(np.diff(departures)))
    assert tx_model == pytest.approx(wire * 8 / rate_bps)
    # the kernel, over the whole burst from its own receive timestamps (the first packet or two ride the bucket)
    tx_kernel = (rx[-1] - rx[2]) / 1e9 / (n - 3)
    assert tx_kernel == pytest.approx(tx_model, rel=0.10)


def test_kernel_random_drops_against_the_proxys_random_loss(pair):
    skip_unless_tools("nft")
    per_mille = 25
    # on the receiving side's input hook: the link drops, the sender is not told (an output drop would be EPERM)
    cmds = [["nft", "add", "table", "inet", "ts"],
            ["nft", "add", "chain", "inet", "ts", "in", "{ type filter hook input priority 0 ; }"],
            ["nft", "add", "rule", "inet", "ts", "in", "udp", "dport", str(PORT), "numgen", "random", "mod", "1000",
             "<", str(per_mille), "drop"]]
    for c in cmds:
        r = _run("ip", "netns", "exec", pair.b, *c, check=False)
        if r.returncode != 0:
            pytest.skip(f"nftables cannot drop at random here: {' '.join(c[1:4])} says {r.stderr.strip()!r}")
    n = 20000
    got = pair.probe(n, 64, 0.0)
    seqs = {s for s, _, _ in got}
    lost = np.array([k not in seqs for k in range(n)])
    model = NetemLink(NetemProfile(loss=per_mille / 1000), rng_for(0, "link"))
    model_lost = np.array([not model.send(k, 0.0) for k in range(n)])
    p = per_mille / 1000
    se = math.sqrt(p * (1 - p) / n)
    assert abs(lost.mean() - p) < 5 * se and abs(model_lost.mean() - p) < 5 * se
    # independent loss: bursts are geometric, mean 1 / (1 - p); both within sampling error of it
    for runs in (_bursts(lost), _bursts(model_lost)):
        m = len(runs)
        burst_se = math.sqrt(p) / (1 - p) / math.sqrt(m)  # sd of a geometric burst length / sqrt(bursts)
        assert abs(np.mean(runs) - 1 / (1 - p)) < 5 * burst_se
