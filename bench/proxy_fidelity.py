"""The real proxy service in real time against its link model: what ``--packets`` uplink samples at ``--rate`` Hz
go through, per profile.

This script stands in for the plant (it publishes the uplink on the wall clock, t0 + k Ts, each put with the run's
MAC) and for the twin and the evaluator (their liveliness tokens; it subscribes to the cloud and link keys); the proxy
is the real
service, a separate process over Zenoh on loopback, on the run seed's link stream. Beside it, the same packets
through the pure model (twinsync.link.netem.NetemLink, same seed): the fates must be the same (loss, duplicates,
corruption), and each delivered packet's measured one-way time (receipt here - the plant's send time) is the
model's delay plus what the proxy and Zenoh add; that addition is reported (median, p99, max), and the
measured statistics (delay quantiles, loss, mean burst, out-of-order, duplicates, corrupt copies caught by the
CRC) beside the model's.

A script, not a test: it asserts nothing. The load is printed; a busy host adds to the latency, not to fates.

    .venv/bin/python bench/proxy_fidelity.py [--profiles paper,wifi-bursty] [--packets 100000] [--rate 1000]
"""

from __future__ import annotations

import argparse
import json
import queue
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np
from benchlib import host, progress_for, table

from twinsync.config import RunConfig
from twinsync.link.netem import NetemLink, sample_crc
from twinsync.seeds import rng_for
from twinsync.services.runtime.launcher import run_secret, write_config
from twinsync.transport.zenoh_session import (
    SessionSettings,
    announce,
    endpoint,
    free_ports,
    publisher_for,
    session_scope,
)
from twinsync.wire.auth import RunAuth
from twinsync.wire.messages import CloudFrame, Control, Keys, LinkEvent, UplinkSample, decode, encode

progress = progress_for("proxy_fidelity")


def model_fates(cfg: RunConfig, n: int) -> list[list]:
    link = NetemLink(cfg.network.link(), rng_for(cfg.seed, "link"))
    return [link.send(k, k * cfg.plant.Ts) for k in range(n)]


def run_proxy(cfg: RunConfig, n: int, tmp: Path) -> dict:
    """Drive the real proxy in real time; every cloud packet and link event, with their receipt times."""
    ports = free_ports(2)
    me, proxy_ep = endpoint(ports[0]), endpoint(ports[1])
    cfg_path, secret = write_config(cfg, tmp), run_secret(tmp)
    auth = RunAuth.from_file(secret)
    proc = subprocess.Popen([sys.executable, "-m", "twinsync.services.single.proxy", "--config", str(cfg_path),
                             "--secret", str(secret), "--listen", proxy_ep, "--connect", me, "--ready-timeout", "30"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    keys = Keys(cfg.namespace, cfg.plant_id)
    got: queue.Queue = queue.Queue()
    try:
        with session_scope(SessionSettings(listen=[me], connect=[proxy_ep])) as s:
            subs = [s.declare_subscriber(key, lambda smp: got.put((str(smp.key_expr), smp.payload.to_bytes(),
                                                                  time.time_ns())))
                    for key in (keys.cloud, keys.link)]
            tokens = [announce(s, keys, name) for name in ("twin", "evaluator", "plant")]
            up = publisher_for(s, keys.uplink, lossless=True)
            ctl = publisher_for(s, keys.control("start"), lossless=True)
            deadline = time.monotonic() + 30
            while not list(s.liveliness().get(keys.alive("proxy"), timeout=1.0)):
                if time.monotonic() > deadline or proc.poll() is not None:
                    raise SystemExit(f"proxy did not come up: {proc.stderr.read() if proc.stderr else ''}")
            time.sleep(0.5)
            Ts = cfg.plant.Ts
            t0 = time.time_ns() + 500_000_000
            body = {"t0_ns": t0, "n": n, "Ts": Ts, "clock": "realtime", "seed": cfg.seed,
                    "scenario": cfg.scenario.name, "config": cfg.to_dict()}
            start = encode(Control(keys.plant, "start", body))
            ctl.put(start, attachment=auth.tag(keys.control("start"), start))
            sign = auth.signer(keys.uplink)
            for k in range(n):
                wait = t0 + round(k * Ts * 1e9) - time.time_ns()
                if wait > 0:
                    time.sleep(wait / 1e9)
                sample = encode(UplinkSample(keys.plant, k, k * Ts, 0.001 * (k % 97), 0.5 + 1e-5 * k, time.time_ns()))
                up.put(sample, attachment=sign(sample))
                if k % 10000 == 0 and k:
                    progress(f"  {k}/{n} packets sent")
            time.sleep(2.0 + cfg.network.link().delay_s * 4)
            done = encode(Control(keys.plant, "done", {}))
            publisher_for(s, keys.control("done"), lossless=True).put(done, attachment=auth.tag(keys.control("done"),
                                                                                               done))
            time.sleep(0.3)
            for sub in subs:
                sub.undeclare()
            del tokens
    finally:
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
    cloud, links = [], {}
    while not got.empty():
        key, payload, rx = got.get()
        if key == keys.cloud:
            frame = decode(payload, CloudFrame)
            cloud += [(p, rx) for p in frame.packets]
        else:
            ev = decode(payload, LinkEvent)
            links[ev.k] = ev
    return {"cloud": cloud, "links": links}


def stats(cfg: RunConfig, n: int, fates: list[list], real: dict) -> dict:
    Ts = cfg.plant.Ts
    lost_model = np.array([not f for f in fates])
    links = real["links"]
    lost_real = np.array([links[k].lost if k in links else True for k in range(n)])
    model_delay = {k: f[0].delay_s for k, f in enumerate(fates) if f}
    firsts: dict[int, tuple] = {}
    dups = corrupt = 0
    order: list[int] = []
    for p, rx in real["cloud"]:
        if sample_crc(p.k, p.t, p.u, p.y) != p.crc:
            corrupt += 1
            continue
        if p.k in firsts:
            dups += 1
            continue
        firsts[p.k] = (p, rx)
        order.append(p.k)
    measured = np.array([(rx - p.sent_ns) / 1e9 for p, rx in firsts.values()])
    added = np.array([(rx - p.sent_ns) / 1e9 - model_delay[p.k] for p, rx in firsts.values() if p.k in model_delay])
    top, late = -1, 0
    for k in order:
        late += k < top
        top = max(top, k)

    def bursts(lost: np.ndarray) -> float:
        padded = np.concatenate([[0], lost.astype(int), [0]])
        s, e = np.flatnonzero(np.diff(padded) == 1), np.flatnonzero(np.diff(padded) == -1)
        return float((e - s).mean()) if len(s) else 0.0

    model_delays = np.array(list(model_delay.values()))
    copies_model = sum(len(f) for f in fates)
    return {
        "same_fates": bool(np.array_equal(lost_model, lost_real)),
        "loss": (float(lost_model.mean()), float(lost_real.mean())),
        "burst": (bursts(lost_model), bursts(lost_real)),
        "p50": (float(np.median(model_delays)), float(np.median(measured))),
        "p95": (float(np.quantile(model_delays, 0.95)), float(np.quantile(measured, 0.95))),
        "duplicates": (sum(len(f) == 2 for f in fates), dups),
        "corrupt": (sum(d.corrupt for f in fates for d in f), corrupt),
        "out_of_order": late / max(1, len(order)),
        "added_ms": {"median": float(np.median(added)) * 1e3, "p99": float(np.quantile(added, 0.99)) * 1e3,
                     "max": float(added.max()) * 1e3},
        "copies_model": copies_model, "packets": n, "rate_hz": 1 / Ts,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--profiles", default="paper,wifi-bursty")
    ap.add_argument("--packets", type=int, default=100_000)
    ap.add_argument("--rate", type=float, default=1000.0, help="uplink samples per s (default 1000)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    from bench_services import ping_pong

    out = {}
    progress("raw Zenoh ping-pong (two processes, 64 B), for comparison in this run ...")
    pong = ping_pong(2000, warmup=200)
    with tempfile.TemporaryDirectory(prefix="twinsync-fidelity-") as tmp:
        for name in args.profiles.split(","):
            cfg = RunConfig(seed=args.seed, clock="realtime", namespace=f"fid{uuid.uuid4().hex[:8]}")
            cfg = cfg.with_overrides({"plant.Ts": 1.0 / args.rate, "scenario.duration_s": args.packets / args.rate})
            cfg = cfg.with_network_profile(name)
            progress(f"{name}: {args.packets} packets at {args.rate:g} Hz through the real proxy "
                     f"(~{args.packets / args.rate:.0f} s) ...")
            real = run_proxy(cfg, args.packets, Path(tmp))
            out[name] = stats(cfg, args.packets, model_fates(cfg, args.packets), real)
    h = host()
    if args.json:
        print(json.dumps({"host": h, "profiles": out, "ping_pong": pong}, indent=2))
        return 0
    for name, s in out.items():
        print(f"{name}: {s['packets']} packets at {s['rate_hz']:g} Hz, real proxy vs its model (same seed); "
              f"fates identical: {'yes' if s['same_fates'] else 'NO'}")
        pct = lambda v: f"{v * 100:.3f} %"  # noqa: E731
        ms = lambda v: f"{v * 1e3:.2f} ms"  # noqa: E731
        rows = [("", "model", "real proxy"), ("loss rate", *map(pct, s["loss"])),
                ("mean loss burst", *(f"{v:.2f}" for v in s["burst"])),
                ("one-way delay p50", *map(ms, s["p50"])), ("one-way delay p95", *map(ms, s["p95"])),
                ("packets duplicated", *map(str, s["duplicates"])),
                ("copies corrupted (dropped by the CRC)", *map(str, s["corrupt"])),
                ("out-of-order arrivals", "", pct(s["out_of_order"]))]
        print(table(rows))
        a = s["added_ms"]
        print(f"latency the proxy and Zenoh add beyond the model's delay: median {a['median']:.2f} ms, "
              f"p99 {a['p99']:.2f} ms, max {a['max']:.2f} ms\n")
    ow = pong["one_way_us"]
    print(f"raw Zenoh ping-pong in the same run, one way (rtt/2): median {ow['median'] / 1e3:.3f} ms, "
          f"p99 {ow['p99'] / 1e3:.3f} ms")
    print(f"host: {h['cpus']} CPUs, load {h['loadavg_1m']:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
