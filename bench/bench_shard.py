"""Sharding a fleet over twin processes (twinsync.fleet.shard) in real time: a fleet of N plants in G buckets served by
two twin processes (t0, t1); a third (j0) started mid-run joins and takes the buckets it wins by hand-over; later t1 is
killed (SIGKILL) and t0 takes its buckets afresh; two seconds later j0 hangs (SIGSTOP: silent, its links open) and
t0 takes its buckets once the lease (1 s) ends.

Figures: the hand-over time per bucket (the newcomer's request to the owner's state, ms) and whether anything was
lost or served twice across it (the evaluator's sequence numbers per bucket); after the kill, the time until its
token's loss was seen (from the kill, ms: one monotonic clock on this host), until each bucket was served again
(from the loss, ms), and the bucket ticks nobody served (the gap). Real time on a shared host: the load is noted.

    .venv/bin/python bench/bench_shard.py [--plants 20] [--buckets 8] [--duration 16] [--json]

A bucket costs a cloud frame per tick, a worker one twin part per tick for all its buckets (each a message the
evaluator takes and logs); the late fraction per process and the twin parts logged are printed too.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import statistics
import sys
import tempfile
import time
import uuid
from pathlib import Path

from benchlib import ChildOutput, host, progress_for

from twinsync.config import RunConfig
from twinsync.fleet.spec import fleet_of_size
from twinsync.services.cli.commands.fleet import fleet_commands, log_summary
from twinsync.services.fleet.twin import SHARD_LEASE_MS
from twinsync.services.runtime.launcher import Launcher
from twinsync.studies.identification import identify

progress = progress_for("shard")
HANDOVER = re.compile(r"took bucket (\d+) from (\S+) after its tick (\d+) \(hand-over (\d+) ms\)")
TAKEOVER = re.compile(r"took over bucket (\d+) at tick (\d+), serving (\d+) ms after .* monotonic ([\d.]+) s\)")


def _stats(xs: list[float]) -> dict | None:
    if not xs:
        return None
    return {"median": statistics.median(xs), "max": max(xs), "n": len(xs)}


def _count_parts(log: Path) -> int | None:
    """The twin parts the evaluator logged (per bucket and tick, or per worker and tick)."""
    from twinsync.logs.mcap_log import read_log

    try:
        return sum(1 for _ in read_log(log).messages("/fleet/twin_part"))
    except Exception:  # noqa: BLE001 - a figure, not a check
        return None


def measure(plants: int, buckets: int, duration: float, join_s: float, kill_s: float, verbose: bool,
            hang_after_s: float = 2.0) -> dict:
    base = RunConfig(seed=1, clock="realtime", namespace=f"b{uuid.uuid4().hex[:10]}").with_overrides(
        {"scenario.duration_s": duration})
    fleet = fleet_of_size(base, plants).sharded(buckets, 2)
    model, _ = identify()
    load = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="twinsync-bench-shard-") as tmp:
        mp = Path(tmp) / "model.json"
        model.save(mp)
        log = Path(tmp) / "fleet.mcap"
        cmds = fleet_commands(fleet=fleet, folder=Path(tmp), model=mp, log=log, ready_timeout=60,
                              join_after=(None,), stall_timeout=5)
        joiner = cmds.pop("twin-j0")
        launcher = Launcher(colour=False, out=ChildOutput(verbose))
        for name, argv in cmds.items():
            launcher.start(name, argv)
        plant = launcher.children["plant"]
        while not any(ln.startswith("plant: fleet of") for ln in plant.lines):
            if plant.proc.poll() is not None:
                raise SystemExit("shard: the plant ended before the run started")
            time.sleep(0.05)
        started = time.monotonic()
        progress(f"run started; j0 joins at +{join_s:g} s, t1 killed at +{kill_s:g} s")
        time.sleep(max(0.0, started + join_s - time.monotonic()))
        j0 = launcher.start("twin-j0", joiner)
        while not any("sharded fleet of" in ln for ln in j0.lines) and j0.proc.poll() is None:
            time.sleep(0.05)  # joined (its start-up is seconds on a busy host): then the kill, a second later at least
        joined_s = time.monotonic() - started
        time.sleep(max(0.0, started + max(kill_s, joined_s + 1.0) - time.monotonic()))
        t1 = launcher.children.pop("twin-t1")
        killed_at = time.monotonic()
        os.killpg(t1.proc.pid, signal.SIGKILL)
        time.sleep(max(0.0, killed_at + hang_after_s - time.monotonic()))
        j0 = launcher.children.pop("twin-j0")
        hung_at = time.monotonic()
        os.killpg(j0.proc.pid, signal.SIGSTOP)  # a hung process: silent, its links open until the lease ends
        codes = launcher.wait(duration + 120)
        os.killpg(j0.proc.pid, signal.SIGKILL)
        summary = log_summary(log)
        parts = _count_parts(log)
        lines = {n: "".join(c.lines) for n, c in {**launcher.children, "twin-j0": j0, "twin-t1": t1}.items()}
    hand = [m.groups() for m in HANDOVER.finditer(lines.get("twin-j0", ""))]
    takes = [m.groups() for m in TAKEOVER.finditer(lines.get("twin-t0", ""))]
    take = [t for t in takes if float(t[3]) < hung_at]
    hung = [t for t in takes if float(t[3]) >= hung_at]
    shard = (summary or {}).get("shard") or {}
    per = shard.get("per_bucket", {})
    handed = {b for b, _, _, _ in hand}
    def seamless(b: str) -> bool:  # j0's first tick right after its owner's last one
        iv = per[b]["served"]
        return any(z[0] == "j0" and a[0] != "j0" and z[1] == a[2] + 1 for a, z in zip(iv[:-1], iv[1:], strict=True))

    lossless = all(seamless(b) for b in handed) if per else None
    gap_ticks = [sum(g[1] - g[0] + 1 for g in per[b]["gaps"]) for b, _, _, _ in take if b in per]
    return {
        "plants": plants, "buckets": buckets, "duration_s": duration, "load_avg_before": load,
        "joined_at_s": joined_s, "killed_at_s": killed_at - started,
        "load_avg_after": os.getloadavg()[0], "exit_codes": codes,
        "handover": {"buckets": len(hand), "of": len(per), "ms": _stats([float(h[3]) for h in hand]),
                     "lossless": lossless, "duplicates": shard.get("duplicates")},
        "takeover": {"buckets": len(take),
                     "token_lost_after_kill_ms": _stats([(float(t[3]) - killed_at) * 1e3 for t in take]),
                     "served_after_loss_ms": _stats([float(t[2]) for t in take]),
                     "gap_s": _stats([g * base.plant.Ts for g in gap_ticks])},
        "hung": {"buckets": len(hung), "token_lost_after_stop_ms": _stats([(float(t[3]) - hung_at) * 1e3
                                                                             for t in hung]),
                 "served_after_loss_ms": _stats([float(t[2]) for t in hung])},
        "served": {b: r["served"] for b, r in per.items()},
        "late_fraction": {p: s["late_fraction"] for p, s in ((summary or {}).get("lateness") or {}).items()},
        "twin_parts_logged": parts,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--plants", type=int, default=20)
    p.add_argument("--buckets", type=int, default=8)
    p.add_argument("--duration", type=float, default=16.0, help="s of the run (real time)")
    p.add_argument("--join-at", type=float, default=1.0, help="s into the run the newcomer is started")
    p.add_argument("--kill-at", type=float, default=8.0,
                   help="s into the run t1 is killed (a second after the newcomer joined at the earliest)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--verbose", action="store_true")
    args = p.parse_args(argv)
    r = measure(args.plants, args.buckets, args.duration, args.join_at, args.kill_at, args.verbose)
    out = {"host": host(), **r}
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    h, t = r["handover"], r["takeover"]
    print(f"fleet of {r['plants']} in {r['buckets']} buckets, real time, {r['duration_s']:g} s; load "
          f"{r['load_avg_before']:.2f} -> {r['load_avg_after']:.2f}")
    print(f"hand-over to a newcomer: {h['buckets']} of {h['of']} buckets, {json.dumps(h['ms'])} ms, lossless "
          f"{h['lossless']}, duplicates {h['duplicates']}")
    print(f"takeover after a kill: {t['buckets']} buckets; token lost {json.dumps(t['token_lost_after_kill_ms'])} ms "
          f"after the kill; served again {json.dumps(t['served_after_loss_ms'])} ms after the loss; gap "
          f"{json.dumps(t['gap_s'])} s")
    late = ", ".join(f"{p} {100 * v:.2f} %" for p, v in r["late_fraction"].items())
    print(f"late ticks: {late}; twin parts logged {r['twin_parts_logged']}")
    g = r["hung"]
    print(f"takeover after a hang (SIGSTOP): {g['buckets']} buckets; token lost "
          f"{json.dumps(g['token_lost_after_stop_ms'])} ms after the stop (lease {SHARD_LEASE_MS} ms); served again "
          f"{json.dumps(g['served_after_loss_ms'])} ms after the loss")
    return 0


if __name__ == "__main__":
    sys.exit(main())
