"""Fidelity of the netem-style link models: what each built-in profile (configs/net/*.toml) does to packets,
measured on the pure model (twinsync.link.netem.NetemLink, no Zenoh, no clock), against what the profile configures.

For each profile, ``--packets`` packets (default 100,000: 1000 s at 100 Hz, t = k * Ts) go through a fresh link on
the run seed's ``link`` stream. Measured: one-way delay quantiles p5 / p50 / p95 of the delivered packets (first
copies), loss rate (lost / sent, every cause), mean loss burst (mean length of the runs of consecutive lost
packets), netem reorder (first copies sent at once by ``reorder``), out-of-order arrivals (packets arriving
after a later-sent one, the receiver ordering by due time: netem reorder and jitter together), duplicate rate
(packets delivered twice / delivered) and corrupt rate (corrupted copies / copies). "configured" is the value
that follows from the profile: the quantiles of the delay distribution (mixed with the reorder fraction at
delay 0), the stationary loss of the loss model plus the down time of outages and flapping, the loss model's mean
burst; for a rate-limited link whose offered load exceeds the rate, the saturated queue: loss 1 - rate / load
and delay about (limit - 1/2) transmission times. "—" where the profile alone does not give a value.

A script, not a test: it asserts nothing.

    .venv/bin/python bench/netem_fidelity.py [--packets 100000] [--seed 0] [--Ts 0.01] [--json]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from benchlib import host, progress_for, table

from twinsync.link.netem import (
    NetemLink,
    NetemProfile,
    expected_delay_quantile,
    expected_loss_rate,
    expected_mean_burst,
    load_profile,
    profile_names,
)
from twinsync.seeds import rng_for

ORDER = ["paper", "wifi-bursty", "cellular", "congested", "outage", "flapping"]


def down_fraction(p: NetemProfile, duration: float) -> float:
    """Fraction of [0, duration) the link is down (outages and flapping)."""
    t = np.arange(0.0, duration, 1e-3)
    return float(np.mean([p.is_down(x) for x in t])) if (p.outages or p.flap_period_s) else 0.0


def configured(p: NetemProfile, n: int, Ts: float) -> dict:
    duration = n * Ts
    out: dict = {"p5": expected_delay_quantile(p, 0.05), "p50": expected_delay_quantile(p, 0.5),
                 "p95": expected_delay_quantile(p, 0.95)}
    down = down_fraction(p, duration)
    loss = expected_loss_rate(p)
    out["loss"] = loss + (1 - loss) * down
    plain = not (p.outages or p.flap_period_s or p.rate_bps or p.loss_correlation)
    out["burst"] = expected_mean_burst(p) if plain and loss > 0 else None
    offered = p.packet_bytes * 8 / Ts
    if p.rate_bps and offered > p.rate_bps:  # a saturated queue: what exceeds the rate is dropped
        out["loss"] = 1 - p.rate_bps / offered
        out["p50"] = (p.limit - 0.5) * p.tx_time_s
        out["p5"] = out["p95"] = None
    out["reorder"] = p.reorder if p.reorder_gap == 1 else None
    out["out_of_order"] = 0.0 if (p.jitter_s == 0 and p.reorder == 0) else None
    out["duplicate"] = p.duplicate
    out["corrupt"] = p.corrupt
    return out


def measure(p: NetemProfile, n: int, Ts: float, seed: int) -> dict:
    link = NetemLink(p, rng_for(seed, "link"))
    t0 = time.perf_counter()
    fates = [link.send(k, k * Ts) for k in range(n)]
    wall = time.perf_counter() - t0
    s = link.stats()
    lost = np.array([not f for f in fates])
    delays = np.array([f[0].delay_s for f in fates if f])
    padded = np.concatenate([[0], lost.astype(int), [0]])
    starts, ends = np.flatnonzero(np.diff(padded) == 1), np.flatnonzero(np.diff(padded) == -1)
    arrivals = sorted((k * Ts + f[0].delay_s, k) for k, f in enumerate(fates) if f)
    top, late = -1, 0
    for _, k in arrivals:
        late += k < top
        top = max(top, k)
    copies = [d for f in fates for d in f]
    q5, q50, q95 = np.quantile(delays, [0.05, 0.5, 0.95])
    return {"p5": float(q5), "p50": float(q50), "p95": float(q95), "loss": float(lost.mean()),
            "burst": float((ends - starts).mean()) if len(starts) else 0.0,
            "reorder": s["reordered"] / len(delays),
            "out_of_order": late / len(arrivals), "duplicate": s["duplicated"] / len(delays),
            "corrupt": s["corrupted"] / len(copies), "us_per_packet": wall / n * 1e6, "stats": s}


ROWS = [("delay p5", "p5", "ms"), ("delay p50", "p50", "ms"), ("delay p95", "p95", "ms"),
        ("loss rate", "loss", "%"), ("mean loss burst", "burst", "pkt"), ("netem reorder", "reorder", "%"),
        ("out-of-order arrivals", "out_of_order", "%"), ("duplicate rate", "duplicate", "%"),
        ("corrupt rate", "corrupt", "%")]


def fmt(v, unit: str) -> str:
    if v is None:
        return "—"
    if unit == "ms":
        return f"{v * 1000:.2f} ms"
    if unit == "%":
        return f"{v * 100:.3f} %"
    return f"{v:.2f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--packets", type=int, default=100_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--Ts", type=float, default=0.01, help="sample period, s (default 0.01: 100 Hz)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    progress = progress_for("netem_fidelity")
    names = [n for n in ORDER if n in profile_names()] + [n for n in profile_names() if n not in ORDER]
    results = {}
    for name in names:
        p = load_profile(name)
        progress(f"{name}: {args.packets} packets ({p.to_netem()})")
        results[name] = {"netem": p.to_netem(), "configured": configured(p, args.packets, args.Ts),
                         "measured": measure(p, args.packets, args.Ts, args.seed)}
    if args.json:
        print(json.dumps({"host": host(), "packets": args.packets, "seed": args.seed, "Ts": args.Ts,
                          "profiles": results}, indent=2))
        return 0
    print(f"netem fidelity: {args.packets} packets per profile at {1 / args.Ts:g} Hz, seed {args.seed} "
          f"(pure model, no transport)\n")
    for name, r in results.items():
        print(f"{name}  (tc netem {r['netem']})")
        rows = [("", "configured", "measured")]
        rows += [(f"  {label}", fmt(r["configured"][key], unit), fmt(r["measured"][key], unit))
                 for label, key, unit in ROWS]
        s = r["measured"]["stats"]
        rows.append(("  lost: random / burst / outage / queue", "",
                     f"{s['lost_random']} / {s['lost_burst']} / {s['lost_outage']} / {s['lost_queue']}"))
        rows.append(("  model speed", "", f"{r['measured']['us_per_packet']:.1f} us/packet"))
        print(table(rows))
        print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
