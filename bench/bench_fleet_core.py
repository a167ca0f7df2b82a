"""The fleet twin's per-tick cost in process, side by side in one run: the vectorised core (frame check, a frame's
packets, the tick) taking each frame at once (``receive_frame``) against packet by packet (``receive``: a
frame of one, what a frame with a duplicate falls back to), and a cloud frame's decode: per-packet Structs (the
former layout) against columns into numpy; and the fleet evaluator's main thread per tick (decode, check and
record, log: :func:`evaluator_ms`). CPU time (process_time), the best of 3 (cores) or 7 (decodes) repeats; the load
is noted. A script, not a test (timing).

    .venv/bin/python bench/bench_fleet_core.py [--sizes 200,400] [--ticks 1500] [--json]
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Annotated

import msgspec
import numpy as np
from benchlib import host, progress_for, table
from msgspec import Meta

from twinsync.config import RunConfig
from twinsync.fleet.spec import fleet_of_size
from twinsync.monitor.health import SyncMonitor
from twinsync.studies.model_cache import cached_model
from twinsync.twins import TwinContext, twin_class
from twinsync.twins.noise_model import noise_from_model
from twinsync.twins.online import OnlineKalmanFleet
from twinsync.wire.fleet import FleetCloud, decode, encode
from twinsync.wire.messages import Delivered

progress = progress_for("bench_fleet_core")
DELAY_TICKS, LOSS = 10, 0.01


class PacketCloud(msgspec.Struct, frozen=True, forbid_unknown_fields=True, tag_field="type", tag="fleet_cloud",
                  gc=False):
    """The former cloud frame: one Struct per packet."""

    tick: int | None
    plant: tuple[Annotated[int, Meta(ge=0)], ...]
    packets: tuple[Delivered, ...]


def core_ms(n: int, ticks: int, model, at_once: bool) -> float:
    """CPU ms per tick of a fresh core over ``ticks`` ticks of a fixed-delay lossy link."""
    cfgs = fleet_of_size(RunConfig(seed=0), n).configs()
    fit = noise_from_model(model)
    ctxs = [TwinContext.of_run(c, model) for c in cfgs]
    core = OnlineKalmanFleet([twin_class("kalman")(c, noise_fit=fit) for c in ctxs],
                             [SyncMonitor.of_context(c, noise_fit=fit) for c in ctxs])
    lost = np.random.default_rng(0).random((ticks, n)) < LOSS
    every = np.arange(n)
    t0 = time.process_time()
    for k in range(ticks):
        if (s := k - DELAY_TICKS) >= 0:
            pl = every[~lost[s]]
            kk, u, y = np.full(len(pl), s), np.zeros(len(pl)), 0.5 + 0.01 * np.sin(s * 0.01 + pl)
            if (why := core.frame_problem(pl, kk, kk * 0.01, u, y)) is not None:
                raise SystemExit(f"bench_fleet_core: a frame refused: {why}")
            if at_once:
                core.receive_frame(pl, kk, u, y)
            else:
                for i, a, b, c in zip(pl.tolist(), kk.tolist(), u.tolist(), y.tolist(), strict=True):
                    core.receive(i, a, b, c)
        core.tick(k)
    return (time.process_time() - t0) / ticks * 1e3


def decode_us(n: int) -> dict:
    """µs per frame of n packets: decode and the columns as arrays, former layout against columns."""
    rng = np.random.default_rng(0)
    k, sent, arr = 1234, 1_700_000_000_000_000_000, 1_700_000_000_020_000_000
    u, y = rng.uniform(-0.3, 0.3, n).tolist(), rng.uniform(0, 1, n).tolist()
    old = msgspec.json.encode(PacketCloud(k, tuple(range(n)), tuple(Delivered(k, k * 0.01, u[i], y[i], sent, arr)
                                                                     for i in range(n))))
    new = encode(FleetCloud.of(k, range(n), [k] * n, [k * 0.01] * n, u, y, [sent] * n, [arr] * n))
    dec = msgspec.json.Decoder(PacketCloud)

    def former():
        ps = dec.decode(old).packets
        return (np.array([p.k for p in ps]), np.array([p.t for p in ps]), np.array([p.u for p in ps]),
                np.array([p.y for p in ps]))

    def best(f, reps: int = 200) -> float:
        out = []
        for _ in range(7):
            t0 = time.process_time()
            for _ in range(reps):
                f()
            out.append((time.process_time() - t0) / reps * 1e6)
        return min(out)

    return {"bytes": {"packets": len(old), "columns": len(new)},
            "packets_us": best(former), "columns_us": best(lambda: decode(new, FleetCloud, n).arrays())}


def evaluator_ms(n: int, ticks: int) -> dict:
    """The fleet evaluator's main-thread CPU per tick (ms) in process, by part: decoding the tick's five messages
    (uplink, truth, link, cloud, twin: real time, 1 % loss), checking and recording them
    (:class:`~twinsync.nodes.fleet_tally.FleetTally`), logging them and the error sample (the service's MCAP writer:
    lz4 chunks). The messages are encoded before the clock starts; the Zenoh side (receipt, the callback) is not in
    it."""
    import tempfile

    from twinsync.logs.mcap_log import RunLogWriter
    from twinsync.nodes.fleet_tally import FleetTally
    from twinsync.services.fleet.evaluator import CHUNK_BYTES, LOG_COMPRESSION
    from twinsync.wire.fleet import TOPICS, FleetError, FleetLink, FleetTruth, FleetTwin, FleetUplink, schema_for

    rng = np.random.default_rng(0)
    schemas = {c: schema_for(c) for c in TOPICS}
    now = time.time_ns()

    def tick(k: int) -> list[tuple[type, bytes]]:
        col = (lambda: (0.5 + 0.01 * rng.standard_normal(n)).tolist())  # noqa: E731
        lost = rng.random(n) < LOSS
        pl = np.flatnonzero(~lost)
        m = len(pl)
        return [(FleetUplink, encode(FleetUplink(k, k * 0.01, now, col(), col()))),
                (FleetTruth, encode(FleetTruth(k, k * 0.01, col(), col(), col(), col(), col(), [False] * n))),
                (FleetLink, encode(FleetLink(k, k * 0.01, now, lost.tolist(), [0.1] * n, [now] * n, [None] * n,
                                             [1] * n, [0] * n))),
                (FleetCloud, encode(FleetCloud.of(None, pl, np.full(m, k), np.full(m, k * 0.01), rng.random(m),
                                                  rng.random(m), np.full(m, now), np.full(m, now)))),
                (FleetTwin, encode(FleetTwin("kalman", k, k * 0.01, now, col(), [k] * n, [0.5] * n, [0.001] * n,
                                             [False] * n)))]

    msgs = [tick(k) for k in range(ticks)]
    tally = FleetTally(n, 0.01, "realtime")
    tally.start({"n": ticks, "t0_ns": now, "Ts": 0.01}, 0.0)
    parts = {"decode": 0.0, "check_record": 0.0, "log": 0.0}
    clock = time.process_time
    with tempfile.TemporaryDirectory(prefix="bench-fleet-core-") as tmp:
        with RunLogWriter(f"{tmp}/x.mcap", chunk_size=CHUNK_BYTES, compression=LOG_COMPRESSION, metadata={}) as log:
            for k in range(ticks):
                for cls, payload in msgs[k]:
                    t0 = clock()
                    msg = decode(payload, cls, n)
                    t1 = clock()
                    if tally.check(msg) is not None:
                        raise SystemExit(f"bench_fleet_core: a {cls.__name__} refused")
                    err = tally.record(msg, 0.0, now)
                    t2 = clock()
                    log.write_json(TOPICS[cls], *schemas[cls], payload, now, now)
                    if err is not None:
                        log.write_json(TOPICS[FleetError], *schemas[FleetError], encode(err), now, now)
                    t3 = clock()
                    parts["decode"] += t1 - t0
                    parts["check_record"] += t2 - t1
                    parts["log"] += t3 - t2
    tally.close()
    out = {p: 1e3 * v / ticks for p, v in parts.items()}
    out["total"] = sum(out.values())
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="200,400")
    ap.add_argument("--ticks", type=int, default=1500)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    import os

    model = cached_model(RunConfig(seed=0))[0]
    load0 = os.getloadavg()[0]
    out = {}
    for n in (int(s) for s in args.sizes.split(",")):
        progress(f"N = {n}: the core, {args.ticks} ticks, at once and packet by packet ...")
        at_once = min(core_ms(n, args.ticks, model, True) for _ in range(3))
        per_packet = min(core_ms(n, args.ticks, model, False) for _ in range(3))
        out[str(n)] = {"core_ms_per_tick": {"frame_at_once": at_once, "packet_by_packet": per_packet},
                       "cloud_decode": decode_us(n), "evaluator_ms_per_tick": evaluator_ms(n, min(args.ticks, 500))}
    res = {"host": host(), "load_avg": {"before": load0, "after": os.getloadavg()[0]}, "sizes": out}
    if args.json:
        print(json.dumps(res, indent=2))
        return
    rows = [("N", "core ms/tick at once", "packet by packet", "decode µs columns", "per-packet Structs")]
    for n, r in out.items():
        c, d = r["core_ms_per_tick"], r["cloud_decode"]
        rows.append((n, f"{c['frame_at_once']:.3f}", f"{c['packet_by_packet']:.3f}", f"{d['columns_us']:.0f}",
                     f"{d['packets_us']:.0f}"))
    print(table(rows))
    rows = [("N", "evaluator ms/tick: decode", "check + record", "log", "total (main thread)")]
    for n, r in out.items():
        e = r["evaluator_ms_per_tick"]
        rows.append((n, *(f"{e[p]:.3f}" for p in ("decode", "check_record", "log", "total"))))
    print(table(rows))
    print(f"load {load0:.2f} -> {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
