"""The link's and the twins' numbers, pinned bit for bit: every packet's fate and release under each impairment
mechanism of :mod:`twinsync.link.netem` (through :class:`~twinsync.nodes.ProxyNode` on both clocks), and every twin's
output, health, sync estimate, alarm and loss marks per sample for each architecture of the registry, on three
links and two seeds -- as SHA-256 digests of their exact bytes (``repr`` of every float, float64 arrays), stored
in ``tests/data/link_twin_pin.json``. The digests were written by the code before the per-sample cost was cut
(issue 10): a speed-up must leave every one of them unchanged.

    .venv/bin/python tests/test_link_twin_pin.py --write    # rewrite the digests (only for a deliberate change)
"""

from __future__ import annotations

import hashlib
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from twinsync.config import RunConfig
from twinsync.link.impairment import Packet
from twinsync.link.netem import NetemLink, NetemProfile
from twinsync.nodes import LockstepClock, ProxyNode, RealtimeClock, Rejected
from twinsync.plant.loop import LocalLoop, simulate
from twinsync.seeds import rng_for
from twinsync.studies.experiment import run_twin
from twinsync.twins import ARCHITECTURES

DATA = Path(__file__).resolve().parent / "data" / "link_twin_pin.json"
SEEDS = (0, 1)
N_PACKETS = 1000
#: One profile per mechanism (and a few together), each a departure from a 40 ms link.
PROFILES: dict[str, dict] = {
    "delay": {"delay_s": 0.04},
    "bernoulli": {"delay_s": 0.04, "loss": 0.025},
    "loss-correlated": {"delay_s": 0.04, "loss": 0.1, "loss_correlation": 0.5},
    "gemodel": {"delay_s": 0.04, "loss_model": "gemodel", "gemodel_p": 0.02, "gemodel_r": 0.25,
                "gemodel_one_minus_h": 0.9, "gemodel_one_minus_k": 0.01},
    "state": {"delay_s": 0.04, "loss_model": "state", "p13": 0.02, "p31": 0.6, "p32": 0.2, "p23": 0.3, "p14": 0.01},
    "jitter-uniform": {"delay_s": 0.04, "jitter_s": 0.02},
    "jitter-normal-correlated": {"delay_s": 0.04, "jitter_s": 0.01, "distribution": "normal",
                                 "delay_correlation": 0.3},
    "jitter-pareto": {"delay_s": 0.04, "jitter_s": 0.02, "distribution": "pareto"},
    "jitter-paretonormal": {"delay_s": 0.05, "jitter_s": 0.02, "distribution": "paretonormal"},
    "duplicate": {"delay_s": 0.04, "jitter_s": 0.01, "duplicate": 0.1, "duplicate_correlation": 0.2},
    "corrupt": {"delay_s": 0.04, "corrupt": 0.1, "corrupt_correlation": 0.2, "duplicate": 0.05},
    "reorder": {"delay_s": 0.04, "reorder": 0.2, "reorder_gap": 3, "reorder_correlation": 0.1},
    "rate-limit": {"delay_s": 0.02, "rate_bps": 80000.0, "limit": 50},
    "rate-cells": {"delay_s": 0.02, "rate_bps": 100000.0, "cell_size": 48, "cell_overhead": 5, "packet_overhead": 4,
                   "duplicate": 0.1},
    "outage-flap": {"delay_s": 0.04, "loss": 0.01, "outages": ((3.0, 4.0),), "flap_period_s": 2.0,
                    "flap_down_s": 0.4, "flap_start_s": 6.0},
    "everything": {"delay_s": 0.03, "jitter_s": 0.015, "distribution": "paretonormal", "loss_model": "gemodel",
                   "gemodel_p": 0.01, "gemodel_r": 0.3, "duplicate": 0.05, "corrupt": 0.03, "reorder": 0.02,
                   "rate_bps": 200000.0, "limit": 30, "outages": ((7.0, 8.0),)},
}
#: The twins' links: the paper's, a reordering one (late packets: re-filtering) and a duplicating, corrupting one.
NETWORKS = {"paper": None, "cellular": "cellular",
            "bursty-dup-corrupt": ("wifi-bursty", {"network.netem.duplicate": 0.1, "network.netem.corrupt": 0.05,
                                                   "network.netem.jitter_s": 0.02})}
TWIN_SECONDS = 8.0


def _digest(obj) -> str:
    h = hashlib.sha256()
    for part in obj:
        h.update(part.tobytes() if isinstance(part, np.ndarray) else repr(part).encode())
        h.update(b"|")
    return h.hexdigest()[:32]


def _sample(k: int) -> Packet:
    return Packet(k, k * 0.01, 0.3 * np.sin(0.01 * k), 0.2 + 0.1 * np.cos(0.013 * k))


def link_digests() -> dict[str, str]:
    """Per profile and seed: the link's deliveries and loss causes, the lockstep proxy's releases (tick, values,
    CRC) and the realtime proxy's due times (from an origin before ``now``), with a change of profile half-way."""
    out = {}
    for name, fields in PROFILES.items():
        profile = NetemProfile(**fields)
        for seed in SEEDS:
            link = NetemLink(profile, rng_for(seed, "link"))
            fates = []
            for k in range(N_PACKETS):
                fates.append((link.send(k, k * 0.01), link.last_loss))
            fates.append(sorted(link.stats().items()))
            out[f"link/{name}/{seed}"] = _digest(fates)

            node = ProxyNode(NetemLink(profile, rng_for(seed, "link")), LockstepClock(0.01))
            rows = []
            for k in range(N_PACKETS):
                if k == N_PACKETS // 2:
                    node.reconfigure(profile.replace(loss=0.05) if profile.loss_model == "random" else profile)
                sent = node.on_uplink(_sample(k), k)
                assert not isinstance(sent, Rejected)
                rows.append((sent.fate, sent.due, sent.cause, sent.corrupted, sent.copies))
                rows.append([(h.k, h.t, h.u, h.y, h.due, h.crc) for h in node.release(k)])
            rows.append((node.sent, node.lost, node.delivered, len(node)))
            out[f"proxy-lockstep/{name}/{seed}"] = _digest(rows)

            node = ProxyNode(NetemLink(profile, rng_for(seed, "link")), RealtimeClock(10**12, 0.01))
            rows = []
            for k in range(N_PACKETS):
                now = 10**12 + k * 10**7 + 300_000 + (k % 7) * 10_000
                sent = node.on_uplink(_sample(k), now, now - 200_000 - (k % 5) * 50_000)
                rows.append((sent.fate, sent.due, sent.copies))
                rows.append([(h.k, h.due, h.arrival_ns, h.u, h.y) for h in node.release(now)])
            out[f"proxy-realtime/{name}/{seed}"] = _digest(rows)
    return out


def _net_cfg(cfg: RunConfig, net) -> RunConfig:
    if net is None:
        return cfg
    if isinstance(net, str):
        return cfg.with_network_profile(net)
    name, over = net
    return cfg.with_network_profile(name).with_overrides(over)


def twin_digests(model) -> dict[str, str]:
    """Per architecture, link and seed: y', loss marks, health, sync estimate and alarm of every sample; and the
    plant trace they were fed (so that a change of the plant is told apart from one of the link or twins)."""
    out = {}
    for seed in SEEDS:
        base = RunConfig(seed=seed).with_overrides({"scenario.duration_s": TWIN_SECONDS})
        trace = simulate(LocalLoop.of_run(base), base.n_samples)
        out[f"trace/{seed}"] = _digest([trace.t, trace.u, trace.y])
        for net_name, net in NETWORKS.items():
            cfg = _net_cfg(base, net)
            for arch in ARCHITECTURES:
                run = run_twin(cfg, model, trace, arch)
                out[f"twin/{arch}/{net_name}/{seed}"] = _digest([run.y_twin, run.lost, run.health, run.sync_est,
                                                                 run.alarm])
        oracle = _net_cfg(base, NETWORKS["cellular"]).with_overrides({"twin.knowledge": "oracle"})
        for arch in ("kalman", "ukf"):
            run = run_twin(oracle, model, trace, arch)
            out[f"twin-oracle/{arch}/{seed}"] = _digest([run.y_twin, run.lost, run.health, run.sync_est, run.alarm])
    return out


# ---- the Riccati solver of the honest twins' noise fit: today's against a frozen copy of the code before ---------
_Mat = tuple[tuple[float, float], tuple[float, float]]


def _mul(a: _Mat, b: _Mat) -> _Mat:
    return ((a[0][0] * b[0][0] + a[0][1] * b[1][0], a[0][0] * b[0][1] + a[0][1] * b[1][1]),
            (a[1][0] * b[0][0] + a[1][1] * b[1][0], a[1][0] * b[0][1] + a[1][1] * b[1][1]))


def _t(a: _Mat) -> _Mat:
    return ((a[0][0], a[1][0]), (a[0][1], a[1][1]))


def _add(a: _Mat, b: _Mat) -> _Mat:
    return ((a[0][0] + b[0][0], a[0][1] + b[0][1]), (a[1][0] + b[1][0], a[1][1] + b[1][1]))


def _inv_i_plus(a: _Mat) -> _Mat:
    p, q, r, s = 1.0 + a[0][0], a[0][1], a[1][0], 1.0 + a[1][1]
    det = p * s - q * r
    return ((s / det, -q / det), (-r / det, p / det))


def _old_dare_filter(A, C, q, r, tol=1e-14):
    F = ((float(A[0, 0]), float(A[1, 0])), (float(A[0, 1]), float(A[1, 1])))
    c0, c1 = float(C[0, 0]), float(C[0, 1])
    G = ((c0 * c0 / r, c0 * c1 / r), (c1 * c0 / r, c1 * c1 / r))
    H = ((0.0, 0.0), (0.0, float(q)))
    for _ in range(100):
        M = _inv_i_plus(_mul(G, H))
        FM = _mul(F, M)
        Ft = _t(F)
        H_new = _add(H, _mul(_mul(Ft, H), _mul(M, F)))
        G = _add(G, _mul(_mul(FM, G), Ft))
        F = _mul(FM, F)
        change = max(abs(H_new[i][j] - H[i][j]) for i in range(2) for j in range(2))
        size = max(abs(H_new[i][j]) for i in range(2) for j in range(2))
        H = H_new
        if not math.isfinite(size):
            break
        if change <= tol * size:
            return np.array(H)
    raise ValueError("no stabilising solution")


def test_the_riccati_solver_gives_the_numbers_of_the_code_before(model_seed0):
    from twinsync.twins.noise_model import dare_filter

    A, _, C = model_seed0.physical()
    rng = np.random.default_rng(3)
    cases = [(A, C, 10.0**e, 1.0) for e in np.arange(-14.0, 4.01, 0.25)]
    cases += [(A + 0.05 * rng.standard_normal((2, 2)), C + 0.1 * rng.standard_normal((1, 2)),
               10.0 ** rng.uniform(-8, 2), 10.0 ** rng.uniform(-4, 1)) for _ in range(300)]
    converged = 0
    for a, c, q, r in cases:
        try:
            old = _old_dare_filter(a, c, q, r)
        except ValueError:
            with pytest.raises(ValueError):
                dare_filter(a, c, q, r)
            continue
        converged += 1
        assert np.array_equal(dare_filter(a, c, q, r), old), (a, c, q, r)
    assert converged > 100


def _stored() -> dict[str, str]:
    return json.loads(DATA.read_text())


def _compare(now: dict[str, str], prefix: tuple[str, ...]) -> None:
    stored = {k: v for k, v in _stored().items() if k.startswith(prefix)}
    assert set(now) <= set(stored) | {k for k in now if k.startswith("trace/")}, "digests missing from the pin"
    changed = sorted(k for k in now if now[k] != stored.get(k))
    assert not changed, f"changed: {changed}"
    assert len(now) == len(stored)


def test_every_packets_fate_and_release_is_unchanged():
    _compare(link_digests(), ("link/", "proxy-"))


def test_every_twins_output_per_sample_is_unchanged(model_seed0):
    now = twin_digests(model_seed0)
    trace_changed = [k for k in now if k.startswith("trace/") and now[k] != _stored()[k]]
    if trace_changed:
        pytest.fail(f"the plant's trace changed ({trace_changed}): not the link's or the twins' doing")
    _compare(now, ("twin", "trace/"))


if __name__ == "__main__":
    if sys.argv[1:] != ["--write"]:
        sys.exit("usage: python tests/test_link_twin_pin.py --write")
    from twinsync.studies.identification import identify

    digests = link_digests() | twin_digests(identify()[0])
    DATA.parent.mkdir(exist_ok=True)
    DATA.write_text(json.dumps(digests, indent=1, sort_keys=True) + "\n")
    print(f"wrote {len(digests)} digests to {DATA}")
