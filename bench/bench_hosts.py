"""A fleet past one machine: the plant's host and the cloud's host as two network namespaces joined by a veth pair,
a Zenoh router on each (the routers connected over the veth), every service a client of its host's router -- beside
the same fleet on one host (the launcher's loopback mesh of peers), in one run.

For each N of ``--sizes``: a real-time fleet run at 100 Hz of ``--duration`` s on both layouts
(bench_fleet.fleet_run): late ticks per process (< 0.1 % in each and every sample logged: ``ok``), each process's
CPU per tick and each router's (what the routers cost), and the proxy's delivery lateness (its p99 against the one
host's: the plant's samples now cross both routers before the proxy takes them). And raw Zenoh across the hosts:
a ping-pong of 64 B payloads between a client on each host (through both routers) against two peers on one host's
loopback, median and p99 of the one-way time (rtt / 2).

Both "hosts" share this machine's CPUs: the plants a host serves are bounded here by the two cores the four
services and the two routers share, not by a host's own; the routers' CPU per tick says what a real split adds on
each side. A script, not a test (timing); needs root (ip netns) -- the load average is noted.

    .venv/bin/python bench/bench_hosts.py [--sizes 50,200,400] [--duration 15] [--pings 2000] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import bench_fleet
from benchlib import ChildOutput, close_child, host, progress_for, table

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # the repository: tests.netns's namespaces

from tests.netns import Pair  # noqa: E402
from twinsync.config import RunConfig  # noqa: E402
from twinsync.studies.model_cache import cached_model  # noqa: E402

progress = progress_for("bench_hosts")
PORT = 7447
PAYLOAD_BYTES = 64
PING_KEY, PONG_KEY = "twinsync-bench/hosts/ping", "twinsync-bench/hosts/pong"
PLANT_HOST = ("plant",)  # the services on the plant's host (namespace a); the rest on the cloud's (b)


def _scouting_off() -> dict:
    return {"multicast": {"enabled": False}, "gossip": {"enabled": False}}


class TwoHosts:
    """The two-host layout of a fleet run (bench_fleet.fleet_run's ``hosts``): namespaces a (the plant) and b (the
    cloud), a router on each (b's connects to a's over the veth), each service a client of its own host's."""

    def __init__(self, pair: Pair) -> None:
        self.pair = pair
        self.router_ep = {"a": f"tcp/{pair.ip_a}:{PORT}", "b": f"tcp/{pair.ip_b}:{PORT}"}

    def ns(self, side: str) -> str:
        return self.pair.a if side == "a" else self.pair.b

    def side_of(self, name: str) -> str:
        return "a" if name in PLANT_HOST else "b"

    def start_routers(self, launcher, folder: Path) -> None:
        """Router a, then router b connected to it; each up ("router: up") before the services start."""
        for side in ("a", "b"):
            conf = {"mode": "router", "listen": {"endpoints": [self.router_ep[side]]},
                    "connect": {"endpoints": [self.router_ep["a"]] if side == "b" else []}, "scouting": _scouting_off()}
            path = folder / f"router-{side}.json5"
            path.write_text(json.dumps(conf))
            name = f"router-{side}"
            launcher.start(name, ["ip", "netns", "exec", self.ns(side), sys.executable, "-m",
                                  "twinsync.services.runtime.router", "--zenoh-config", str(path)])
            deadline = time.monotonic() + 30
            while not any("router: up" in line for line in launcher.children[name].lines):
                if time.monotonic() > deadline or launcher.children[name].proc.poll() is not None:
                    raise SystemExit(f"bench_hosts: {name} did not start: {''.join(launcher.children[name].lines)}")
                time.sleep(0.05)

    def client_config(self, side: str, folder: Path) -> Path:
        path = folder / f"client-{side}.json5"
        path.write_text(json.dumps({"mode": "client", "connect": {"endpoints": [self.router_ep[side]]},
                                    "scouting": _scouting_off()}))
        return path

    def mesh(self, names, folder: Path) -> dict[str, list[str]]:
        """Each service's Zenoh flags: its host's client configuration."""
        return {n: ["--zenoh-config", str(self.client_config(self.side_of(n), folder))] for n in names}

    def on_host_of(self, name: str, argv: list[str]) -> list[str]:
        return ["ip", "netns", "exec", self.ns(self.side_of(name)), *argv]

    def wait(self, launcher, names, timeout_s: float) -> dict[str, int | None]:
        """The services' exit codes (None: still running at the deadline, then stopped); the routers stopped."""
        deadline = time.monotonic() + timeout_s
        codes: dict[str, int | None] = {}
        for n in names:
            try:
                codes[n] = launcher.children[n].proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                codes[n] = None
        launcher.stop()
        return codes


# -- raw Zenoh ping-pong across the routers ----------------------------------------------------------------------

def echo_main(conf: str) -> int:
    """Child: echo every ping as a pong until stdin closes."""
    import zenoh

    with zenoh.open(zenoh.Config.from_file(conf)) as session:
        pub = session.declare_publisher(PONG_KEY, congestion_control=zenoh.CongestionControl.BLOCK, express=True)
        sub = session.declare_subscriber(PING_KEY, lambda sample: pub.put(sample.payload))
        print("ready", flush=True)
        sys.stdin.read()
        sub.undeclare()
    return 0


def ping_main(conf: str, n: int, warmup: int) -> int:
    """Child: ``n`` round trips (after ``warmup``) to the echo; their times (µs) as one JSON line."""
    import zenoh

    with zenoh.open(zenoh.Config.from_file(conf)) as session:
        pub = session.declare_publisher(PING_KEY, congestion_control=zenoh.CongestionControl.BLOCK, express=True)
        sub = session.declare_subscriber(PONG_KEY)
        deadline = time.monotonic() + 20
        while sub.try_recv() is None:  # until the path through the routers is up both ways
            if time.monotonic() > deadline:
                print(json.dumps({"error": "no pong within 20 s"}), flush=True)
                return 1
            pub.put(bytes(PAYLOAD_BYTES))
            time.sleep(0.02)
        time.sleep(0.1)
        while sub.try_recv() is not None:
            pass
        pad, rtt = bytes(PAYLOAD_BYTES - 8), []
        for i in range(warmup + n):
            t0 = time.perf_counter_ns()
            pub.put(struct.pack("<q", i) + pad)
            while True:  # (a late pong of an earlier warm-up ping is skipped)
                reply = sub.recv()
                if struct.unpack_from("<q", reply.payload.to_bytes())[0] == i:
                    break
            if i >= warmup:
                rtt.append((time.perf_counter_ns() - t0) / 1e3)
        sub.undeclare()
    print(json.dumps({"rtt_us": rtt}), flush=True)
    return 0


def ping_pong(ping_prefix: list[str], echo_prefix: list[str], ping_conf: Path, echo_conf: Path, n: int) -> dict:
    """One-way times (rtt / 2, µs: median, p99) between an echo child and a ping child (each under its prefix)."""
    me = [sys.executable, os.path.abspath(__file__)]
    echo = subprocess.Popen([*echo_prefix, *me, "--echo", str(echo_conf)], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    try:
        if (echo.stdout.readline() if echo.stdout else "").strip() != "ready":
            raise SystemExit("bench_hosts: the echo child did not start")
        r = subprocess.run([*ping_prefix, *me, "--ping", str(ping_conf), str(n)], capture_output=True, text=True,
                           timeout=120)
        got = json.loads(r.stdout.strip().splitlines()[-1]) if r.stdout.strip() else {"error": r.stderr[-500:]}
    finally:
        close_child(echo)
    if "error" in got:
        raise SystemExit(f"bench_hosts: ping-pong failed: {got['error']}")
    one_way = sorted(x / 2 for x in got["rtt_us"])
    return {"round_trips": len(one_way), "one_way_median_us": statistics.median(one_way),
            "one_way_p99_us": one_way[min(len(one_way) - 1, int(0.99 * len(one_way)))]}


def latency(pair: Pair, hosts: TwoHosts, n: int) -> dict:
    """Raw Zenoh one way: across the hosts through both routers, and two peers on one host's loopback."""
    from twinsync.transport.zenoh_session import free_port

    with tempfile.TemporaryDirectory(prefix="bench-hosts-") as tmp:
        folder = Path(tmp)
        from twinsync.services.runtime.launcher import Launcher

        launcher = Launcher(colour=False, out=ChildOutput(False))
        try:
            hosts.start_routers(launcher, folder)
            across = ping_pong(["ip", "netns", "exec", pair.a], ["ip", "netns", "exec", pair.b],
                               hosts.client_config("a", folder), hosts.client_config("b", folder), n)
        finally:
            launcher.stop()
        ep = f"tcp/127.0.0.1:{free_port()}"
        listen, connect = folder / "peer-listen.json5", folder / "peer-connect.json5"
        listen.write_text(json.dumps({"mode": "peer", "listen": {"endpoints": [ep]}, "scouting": _scouting_off()}))
        connect.write_text(json.dumps({"mode": "peer", "connect": {"endpoints": [ep]}, "scouting": _scouting_off()}))
        one = ping_pong([], [], connect, listen, n)
    return {"across_routers": across, "one_host_peers": one,
            "ratio_median": across["one_way_median_us"] / one["one_way_median_us"]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", default="50,200,400", help="fleet sizes (comma-separated)")
    p.add_argument("--duration", type=float, default=15.0, help="s of each run")
    p.add_argument("--pings", type=int, default=2000, help="ping-pong round trips of each path")
    p.add_argument("--json", action="store_true")
    p.add_argument("--verbose", action="store_true", help="every line of the services on stderr")
    p.add_argument("--echo", help=argparse.SUPPRESS)  # internal: the ping-pong's children
    p.add_argument("--ping", nargs=2, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.echo:
        return echo_main(args.echo)
    if args.ping:
        return ping_main(args.ping[0], int(args.ping[1]), warmup=200)
    try:
        sizes = [int(s) for s in args.sizes.split(",") if s.strip()]
    except ValueError:
        p.error(f"--sizes: cannot read {args.sizes!r} (e.g. 50,200,400)")
    if os.geteuid() != 0 or shutil.which("ip") is None:
        print("bench_hosts: error: needs root and ip (iproute2) for network namespaces", file=sys.stderr)
        return 2
    model, _, _ = cached_model(RunConfig(), lambda: progress("identifying the model once (cached)..."))
    pair = Pair()
    pair.up()
    hosts = TwoHosts(pair)
    load_before = os.getloadavg()[0]
    runs = []
    try:
        progress(f"raw Zenoh ping-pong, {args.pings} round trips a path ...")
        lat = latency(pair, hosts, args.pings)
        with tempfile.TemporaryDirectory(prefix="bench-hosts-model-") as tmp:
            model_path = Path(tmp) / "model.json"
            model.save(model_path)
            for n in sizes:
                for layout, where in (("one host", None), ("two hosts", hosts)):
                    progress(f"fleet of {n}, {layout}, {args.duration:g} s (load {os.getloadavg()[0]:.2f}) ...")
                    r = bench_fleet.fleet_run(n, args.duration, model_path, 1.0, args.verbose, hosts=where)
                    r["layout"], r["load_avg"] = layout, os.getloadavg()[0]
                    runs.append(r)
                    progress(f"fleet of {n}, {layout}: ok {r['ok']}, late {r.get('late_fraction')}")
    finally:
        pair.down()
    best = {lay: max((r["plants"] for r in runs if r["ok"] and r["layout"] == lay), default=None)
            for lay in ("one host", "two hosts")}
    result = {"host": host(), "load_avg": {"before": load_before, "after": os.getloadavg()[0]}, "latency": lat,
              "runs": runs, "fleet_max_n_100hz": best}
    if args.json:
        print(json.dumps(result, indent=2, default=str))
        return 0
    rows = [("N", "layout", "ok", "late plant/proxy/twin %", "proxy p99 ms", "CPU ms/tick services",
             "routers a/b", "load")]
    for r in runs:
        p99 = r.get("lateness_p99_ms") or {}
        rows.append((str(r["plants"]), r["layout"], "yes" if r["ok"] else "no", bench_fleet.late_cell(r),
                     "-" if p99.get("proxy") is None else f"{p99['proxy']:.2f}",
                     bench_fleet.cpu_cell(r, bench_fleet.PROCESSES), bench_fleet.cpu_cell(r, ("router-a", "router-b")),
                     f"{r['load_avg']:.2f}"))
    print(table(rows))
    a, o = lat["across_routers"], lat["one_host_peers"]
    print(f"raw Zenoh one way, 64 B: across the hosts through both routers median {a['one_way_median_us']:.0f} us, "
          f"p99 {a['one_way_p99_us']:.0f} us; two peers on one host {o['one_way_median_us']:.0f} / "
          f"{o['one_way_p99_us']:.0f} us ({lat['ratio_median']:.1f}x)")
    print(f"largest N with < 0.1 % late ticks and every sample logged: one host {best['one host']}, two hosts "
          f"{best['two hosts']} (both share this machine's {os.cpu_count()} CPUs)")
    print(f"host: {result['host']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
