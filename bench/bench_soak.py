"""Soak: a real ``twinsync up --clock realtime`` run at 100 Hz (the default configuration, Ts = 0.01 s, with
``--duration``), the resident memory (VmRSS from /proc/<pid>/status) of every service process sampled every
``--interval`` s; per process the RSS at the start (the first sample after ``--warmup`` s), at the end and its
maximum, and the slope (least squares, MB/min, after the warm-up); the run's counts (the evaluator's summary);
and from the MCAP log, that every plant sample k in 0..n-1 is logged exactly once on truth and on uplink.

A script, not a test: no thresholds. Load is noted; compare figures of the same run only.

    .venv/bin/python bench/bench_soak.py [--duration 600] [--interval 5] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
from benchlib import host, progress_for, table

from twinsync.logs.mcap_log import read_log

SERVICES = ("plant", "proxy", "twin", "evaluator")
progress = progress_for("bench_soak")


def rss_mb(pid: int) -> float | None:
    """VmRSS of a process in MB (None once it is gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        return None
    return None


def services_of(parent: int) -> dict[str, int]:
    """The service processes started by the ``up`` process ``parent`` (by their module name), pid each: its
    children, or the children of its fork server (``twinsync.services.runtime.fork_server``; a forked service's command
    line is its own argv, set by setproctitle, one string)."""
    procs: dict[int, tuple[int, list[bytes]]] = {}  # pid -> (ppid, command-line words)
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ").split()
        except (OSError, ValueError, IndexError):
            continue
        procs[int(entry.name)] = (ppid, cmd)
    parents = {parent} | {pid for pid, (ppid, cmd) in procs.items()
                          if ppid == parent and b"twinsync.services.runtime.fork_server" in cmd}
    out = {}
    for pid, (ppid, cmd) in procs.items():
        if ppid in parents:
            for name in SERVICES:
                if f"twinsync.services.single.{name}".encode() in cmd:
                    out[name] = pid
    return out


def sample_rss(parent: int, interval: float, stop: threading.Event, samples: dict[str, list], t0: float) -> None:
    """Every ``interval`` s until ``stop``: (s since the monotonic time ``t0``, MB) per service process of
    ``parent``."""
    pids: dict[str, int] = {}
    while not stop.is_set():
        if len(pids) < len(SERVICES):
            pids.update(services_of(parent))
        now = time.monotonic() - t0
        for name, pid in pids.items():
            if (mb := rss_mb(pid)) is not None:
                samples.setdefault(name, []).append((now, mb))
        stop.wait(interval)


def summarise(series: list[tuple[float, float]], warmup_s: float, data_end_s: float) -> dict:
    """RSS over the data phase, MB: start (the first sample after the warm-up), end (the last before the plant's
    last sample reached the evaluator: scoring and the final report come after it), max, and the slope between
    them (least squares, MB/min); ``final``, the last sample of all."""
    t = np.array([s[0] for s in series])
    mb = np.array([s[1] for s in series])
    phase = (t >= min(warmup_s, t[-1])) & (t <= max(data_end_s, t[0]))
    if not phase.any():
        phase = t >= t[0]
    ta, ma = t[phase], mb[phase]
    slope = float(np.polyfit(ta / 60.0, ma, 1)[0]) if len(ta) >= 3 and np.ptp(ta) > 0 else None
    return {"first": float(mb[0]), "start": float(ma[0]), "end": float(ma[-1]), "max": float(ma.max()),
            "final": float(mb[-1]), "slope_mb_per_min": slope, "samples": int(len(ta)),
            "span_s": float(ta[-1] - ta[0])}


def exactly_once(log, topic: str, n: int) -> dict:
    """Each k in 0..n-1 on ``topic``: how many are missing, duplicated, or outside the run."""
    counts = Counter(o["k"] for _, _, o in log.messages(topic))
    return {"logged": sum(counts.values()), "missing": sum(1 for k in range(n) if k not in counts),
            "duplicated": sum(1 for c in counts.values() if c > 1),
            "outside": sum(1 for k in counts if not 0 <= k < n),
            "ok": len(counts) == n and all(counts.get(k) == 1 for k in range(n))}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--duration", type=float, default=600.0, help="s of the run (default 600)")
    p.add_argument("--interval", type=float, default=5.0, help="s between RSS samples (default 5)")
    p.add_argument("--warmup", type=float, default=20.0, help="s before the RSS start and the slope (default 20)")
    p.add_argument("--arch", default="kalman")
    p.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    args = p.parse_args(argv)
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="twinsync-soak-") as tmp:
        log_path = Path(tmp) / "soak.mcap"
        cmd = [sys.executable, "-m", "twinsync.services.cli.main", "up", "--clock", "realtime", "--duration",
               str(args.duration), "--arch", args.arch, "--log", str(log_path), "--json"]
        progress(f"twinsync up --clock realtime --duration {args.duration:g} (100 Hz), RSS every "
                 f"{args.interval:g} s ...")
        t0, t0_wall_ns = time.monotonic(), time.time_ns()
        up = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        samples: dict[str, list] = {}
        stop = threading.Event()
        sampler = threading.Thread(target=sample_rss, args=(up.pid, args.interval, stop, samples, t0),
                                   daemon=True)
        sampler.start()
        try:
            out, err = up.communicate(timeout=args.duration * 2 + 300)
        except BaseException:
            up.terminate()
            up.wait(30)
            raise
        finally:
            stop.set()
            sampler.join()
        wall = time.monotonic() - t0
        if up.returncode != 0:
            raise SystemExit(f"bench_soak: twinsync up exited {up.returncode}:\n{err[-3000:]}")
        result = json.loads(out)
        progress(f"run done in {wall:.0f} s; checking the log ...")
        log = read_log(str(log_path))
        n = result["samples_expected"]
        once = {topic: exactly_once(log, topic, n) for topic in ("/plant/truth", "/plant/uplink")}
        data_end_s = (max(lt for lt, _, _ in log.messages("/plant/truth")) - t0_wall_ns) / 1e9  # realtime: arrival
    rss = {name: summarise(s, args.warmup, data_end_s) for name, s in samples.items() if s}
    series = {name: [[round(t, 1), round(mb, 2)] for t, mb in s] for name, s in samples.items()}
    (metrics,) = result["architectures"].values()
    figures = {"duration_s": args.duration, "rate_hz": 100, "arch": args.arch, "wall_s": wall,
               "data_phase_s": [args.warmup, data_end_s], "rss_mb": rss,
               "counts": result.get("counts"), "lateness": result.get("lateness"), "exactly_once": once,
               "samples": result["samples"], "complete": result["complete"],
               "mean_abs_error_true": metrics["mean_abs_error_true"], "rss_series": series,
               "load_avg": {"before": load_before, "after": os.getloadavg()[0]}, "host": host()}
    if args.json:
        print(json.dumps(figures, indent=2))
        return 0
    rows = [("process", "RSS first MB", f"start ({args.warmup:g} s)", f"end ({data_end_s:.0f} s)", "max",
             "slope MB/min", "final")]
    for name in SERVICES:
        if name in rss:
            r = rss[name]
            slope = "n/a" if r["slope_mb_per_min"] is None else f"{r['slope_mb_per_min']:+.3f}"
            rows.append((name, f"{r['first']:.1f}", f"{r['start']:.1f}", f"{r['end']:.1f}", f"{r['max']:.1f}", slope,
                         f"{r['final']:.1f}"))
    print(table(rows))
    print(f"counts: {json.dumps(figures['counts'])}")
    for topic, o in once.items():
        print(f"{topic}: {o['logged']} logged of {n}; missing {o['missing']}, duplicated {o['duplicated']}, "
              f"outside {o['outside']}: {'every k exactly once' if o['ok'] else 'NOT exactly once'}")
    print(f"load average {figures['load_avg']['before']:.2f} before, {figures['load_avg']['after']:.2f} after; "
          f"{host()['cpus']} CPUs; wall {wall:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
