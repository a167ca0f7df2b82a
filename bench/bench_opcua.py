"""The OPC UA edge beside the native uplink, in one run: samples/s through the edge, and the latency it adds.

One process plays the plant: each sample goes out on the native uplink (an UplinkSample put on Zenoh, a loopback
peer pair, scouting off) and, at the same moment, to the simulated plant's OPC UA server (the asyncua server of
``twinsync up --plant-opcua``, :class:`~twinsync.services.edge.plant_server.PlantServer`: u, y and the truth's four
nodes, source timestamps t0 + k Ts). The edge's OPC UA client (:class:`~twinsync.services.edge.opcua.Source`: one
subscription, publishing interval Ts, every node monitored) and its stamper take the samples in. Per sample: the
native latency (put to the Zenoh subscriber) and the edge's (handed to the server to stamped at the edge), ms;
and, with the samples written as fast as the server takes them, the edge's throughput (samples/s, every node of
each). The host is shared: compare figures of the same run only.

    .venv/bin/python bench/bench_opcua.py [--rate 100] [--seconds 5] [--burst 400] [--json]
"""

from __future__ import annotations

import argparse
import json
import queue
import threading
import time

import benchlib
import numpy as np
import zenoh

from twinsync.config import OpcuaEdgeConfig
from twinsync.edge.opcua import SIGNALS, Stamper
from twinsync.services.edge.opcua import Source
from twinsync.services.edge.plant_server import PlantServer
from twinsync.transport.zenoh_session import free_ports, loopback_mesh
from twinsync.wire.messages import TruthSample, UplinkSample, decode, encode

progress = benchlib.progress_for("opcua")
NODES = {s: f"ns=2;s=twinsync.{s}" for s in ("r", "rdot", "setpoint", "off_beam")}


def _stamped(source: Source, st: Stamper, until_k: int, arrivals: dict[int, int], timeout_s: float) -> None:
    """Take the source's values until sample ``until_k`` is stamped; each sample's arrival (ns) in ``arrivals``."""
    deadline = time.monotonic() + timeout_s
    while st.last < until_k and time.monotonic() < deadline:
        try:
            item = source.items.get(timeout=0.1)
        except queue.Empty:
            continue
        now = time.time_ns()
        for s in st.offer(*item):
            arrivals[s.k] = now


def _ms(a: list[float]) -> dict:
    x = np.asarray(a)
    return {"median": float(np.median(x)), "p99": float(np.percentile(x, 99)), "max": float(x.max()), "n": len(x)}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rate", type=float, default=100.0, help="samples/s of the paced part (the plant's 1/Ts)")
    p.add_argument("--seconds", type=float, default=5.0, help="s of the paced part")
    p.add_argument("--burst", type=int, default=400,
                   help="samples written at once for the throughput (within the edge's queue: QUEUE_S of samples)")
    p.add_argument("--json", action="store_true")
    a = p.parse_args()
    Ts, host0 = 1.0 / a.rate, benchlib.host()
    endpoint = f"opc.tcp://127.0.0.1:{free_ports(1)[0]}/twinsync/"
    server = PlantServer(endpoint)
    oc = OpcuaEdgeConfig(endpoint=endpoint, **NODES)
    source = Source(oc, Ts)
    mesh = loopback_mesh(["plant", "proxy"])
    pub_s, sub_s = (zenoh.open(mesh.settings(n).to_config()) for n in ("plant", "proxy"))
    native: dict[int, int] = {}
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        msg = decode(bytes(sample.payload.to_bytes()), UplinkSample)
        with lock:
            native[msg.k] = time.time_ns()

    sub = sub_s.declare_subscriber("bench/opcua/uplink", on_sample)
    pub = pub_s.declare_publisher("bench/opcua/uplink")
    try:
        if not source.subscribed.wait(10):
            raise SystemExit("the edge did not subscribe in 10 s")
        time.sleep(0.5)  # (the Zenoh peers connected)
        n = round(a.seconds * a.rate)
        progress(f"paced: {n} samples at {a.rate:g}/s, native uplink and edge side by side")
        t0 = time.time_ns()
        sent: dict[int, int] = {}
        st, arrivals = Stamper(Ts, tuple(oc.nodes)), {}
        taker = threading.Thread(target=_stamped, args=(source, st, n - 1, arrivals, a.seconds + 20))
        taker.start()
        for k in range(n):
            wait = t0 + round(k * Ts * 1e9) - time.time_ns()
            if wait > 0:
                time.sleep(wait / 1e9)
            s = TruthSample("p0", k, k * Ts, 0.5, 0.0, 0.01 * (k % 7), 0.5 + 1e-3 * k, 0.5, False)
            sent[k] = time.time_ns()
            pub.put(encode(UplinkSample("p0", k, s.t, s.u, s.y, sent[k])))
            server.write([s], t0, Ts)
        taker.join()
        time.sleep(0.2)
        lat_native = [(native[k] - sent[k]) / 1e6 for k in sent if k in native]
        lat_edge = [(arrivals[k] - sent[k]) / 1e6 for k in sent if k in arrivals]
        paced = {"samples": n, "native_received": len(lat_native), "edge_stamped": st.published,
                 "edge_missing": dict(st.counts), "native_latency_ms": _ms(lat_native),
                 "edge_latency_ms": _ms(lat_edge),
                 "edge_added_latency_ms_median": float(np.median(lat_edge) - np.median(lat_native))}
        progress(f"burst: {a.burst} samples written at once")
        st2, arr2 = Stamper(Ts, tuple(oc.nodes), window=10**9), {}
        st2.t0_ns = t0  # (the burst's samples after the paced ones, on the same grid)
        st2.last = n + 99
        start = time.perf_counter()
        server.write([TruthSample("p0", n + 100 + i, 0.0, 0.5, 0.0, 0.1, 0.2, 0.5, False) for i in range(a.burst)],
                     t0, Ts)
        _stamped(source, st2, n + 99 + a.burst, arr2, 60)
        wall = time.perf_counter() - start
        burst = {"samples": a.burst, "stamped": st2.published, "wall_s": wall, "samples_per_s": st2.published / wall,
                 "values_per_s": st2.published * len(SIGNALS) / wall}
    finally:
        sub.undeclare()
        pub_s.close(), sub_s.close()
        source.close()
        server.stop()
    out = {"host": host0, "rate_hz": a.rate, "paced": paced, "burst": burst, "host_after": benchlib.host()}
    if a.json:
        print(json.dumps(out, indent=2))
    else:
        ln, le = paced["native_latency_ms"], paced["edge_latency_ms"]
        print(benchlib.table([
            ("path", "samples", "median ms", "p99 ms", "max ms"),
            ("native uplink (Zenoh)", f"{ln['n']}/{n}", f"{ln['median']:.2f}", f"{ln['p99']:.2f}", f"{ln['max']:.2f}"),
            ("OPC UA edge", f"{le['n']}/{n}", f"{le['median']:.2f}", f"{le['p99']:.2f}", f"{le['max']:.2f}")]))
        print(f"edge throughput: {burst['samples_per_s']:.0f} samples/s ({burst['values_per_s']:.0f} values/s, "
              f"{burst['stamped']}/{a.burst} samples); missing in the paced part: {paced['edge_missing'] or 'none'}; "
              f"load {host0['loadavg_1m']:.2f} -> {out['host_after']['loadavg_1m']:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
