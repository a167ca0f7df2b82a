"""Fleets in real time at 100 Hz: the largest N at which one plant, one proxy, one twin and one evaluator process
run N plant/twin pairs with < 0.1 % late ticks in every process and every sample logged (issue 10: N >= 200).

For each N of ``--sizes`` (increasing) a fleet run of ``--duration`` s on the paper's scenario and link (the
launcher's loopback mesh, as ``twinsync up --fleet N``); per process, sampled each second from /proc: RSS (VmRSS)
and CPU time (utime + stime), so its CPU share and CPU per tick (the median second's: the data phase; also over the
whole run, start-up and the end's scoring included); from the evaluator's result: each process's late
ticks (plant and twin: their sample/tick times; proxy: its deliveries) and the samples logged per stream against
those published (N x n). What limits N is the busiest process (its CPU per tick against the 10 ms period).
``--soak N`` adds one long run (``--soak-duration``, default 600 s) with RSS sampled every 5 s: per process the
second minute (after start-up) against the last. Also measured: one wire message per plant against one per tick.
A script, not a test (timing): the load average is noted.

``--scheduled``: each run (and the soak) also with SCHED_FIFO (``realtime.priority=80``,
``realtime.evaluator_priority=70``), labelled ``schedule: scheduled`` beside ``default``.

    .venv/bin/python bench/bench_fleet.py [--sizes 1,50,100,200,400,800] [--duration 15] [--soak 200] [--scheduled]
        [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

from benchlib import ChildOutput, host, progress_for, table

from twinsync.config import RunConfig
from twinsync.fleet.spec import fleet_of_size
from twinsync.services.cli.commands.fleet import fleet_commands, log_summary
from twinsync.services.runtime.launcher import Launcher
from twinsync.studies.model_cache import cached_model

progress = progress_for("bench_fleet")
LATE_BAR = 0.001  # < 0.1 % late ticks
PROCESSES = ("plant", "proxy", "twin", "evaluator")
CLK_TCK = os.sysconf("SC_CLK_TCK")


def proc_sample(pid: int) -> tuple[float, float] | None:
    """(RSS MB, CPU s) of a process from /proc, None once it is gone."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    rss_kb = next((int(ln.split()[1]) for ln in status.splitlines() if ln.startswith("VmRSS:")), None)
    if rss_kb is None:  # a zombie: it has ended
        return None
    fields = stat[stat.rindex(")") + 2:].split()
    return rss_kb / 1024, (int(fields[11]) + int(fields[12])) / CLK_TCK


class Sampler(threading.Thread):
    """Samples every child's RSS and CPU every ``every_s`` until stopped."""

    def __init__(self, launcher: Launcher, every_s: float) -> None:
        super().__init__(daemon=True)
        self.launcher, self.every_s = launcher, every_s
        self.samples: dict[str, list[tuple[float, float, float]]] = {p: [] for p in PROCESSES}  # (t, MB, CPU s)
        # (and any other child's: a router)
        self.stop = threading.Event()
        self.t0 = time.monotonic()

    def run(self) -> None:
        while not self.stop.wait(self.every_s):
            for name, child in self.launcher.children.items():
                if (s := proc_sample(child.proc.pid)) is not None:
                    self.samples.setdefault(name, []).append((time.monotonic() - self.t0, *s))


SCHEDULES = {"default": {}, "scheduled": {"realtime.priority": 80, "realtime.evaluator_priority": 70}}


def fleet_run(n_plants: int, duration: float, model_path: Path, every_s: float, verbose: bool,
              keep_samples: bool = False, schedule: str = "default", hosts=None) -> dict:
    """One fleet run; ``schedule``: a :data:`SCHEDULES` entry (scheduled: SCHED_FIFO control path and evaluator).
    ``hosts``: where the services run (bench_hosts.TwoHosts: each in a network namespace, Zenoh through a router
    each; its routers started first and sampled too); None: one host, the launcher's loopback mesh."""
    base = RunConfig(clock="realtime", namespace=f"bench{os.getpid()}n{n_plants}").with_overrides(
        {"scenario.duration_s": duration, **SCHEDULES[schedule]})
    fleet = fleet_of_size(base, n_plants)
    with tempfile.TemporaryDirectory(prefix="bench-fleet-") as tmp:
        log = Path(tmp) / "fleet.mcap"
        launcher = Launcher(colour=False, out=ChildOutput(verbose))
        mesh = None
        if hosts is not None:
            hosts.start_routers(launcher, Path(tmp))
            mesh = hosts.mesh(PROCESSES, Path(tmp))
        for name, argv in fleet_commands(fleet=fleet, folder=Path(tmp), model=model_path, log=log, mesh=mesh).items():
            launcher.start(name, argv if hosts is None else hosts.on_host_of(name, argv))
        sampler = Sampler(launcher, every_s)
        sampler.start()
        t0 = time.monotonic()
        codes = launcher.wait(duration + 120) if hosts is None else hosts.wait(launcher, PROCESSES, duration + 120)
        wall = time.monotonic() - t0
        sampler.stop.set()
        sampler.join()
        result = log_summary(log) if log.exists() else None
        log_mb = log.stat().st_size / 1e6 if log.exists() else None
    n = base.n_samples
    out: dict = {"plants": n_plants, "schedule": schedule, "duration_s": duration, "ticks": n, "codes": codes,
                 "wall_s": wall, "log_mb": log_mb}
    if result is None:
        out["ok"] = False
        return out
    f = result["fleet"]
    lat = result.get("lateness") or {}
    out["late_fraction"] = {p: s["late_fraction"] for p, s in lat.items()}
    out["late_ticks"] = {p: s["late_ticks"] for p, s in lat.items()}
    out["lateness_p99_ms"] = {p: s["p99_ms"] for p, s in lat.items()}
    out["samples"] = f["samples"]
    expected = n * n_plants
    logged = all(f["samples"].get(s) == expected for s in ("uplink", "truth", "link", "twin"))
    out["every_sample_logged"] = logged and f["complete"]
    per: dict = {}
    for p, rows in sampler.samples.items():
        if len(rows) < 2:
            continue
        cpu = rows[-1][2] - rows[0][2]
        span = rows[-1][0] - rows[0][0]
        rates = sorted((b[2] - a[2]) / (b[0] - a[0]) for a, b in zip(rows, rows[1:], strict=False) if b[0] > a[0])
        steady = rates[len(rates) // 2]  # the median sampling interval's: the data phase (not start-up, the end)
        per[p] = {"rss_mb_first": rows[0][1], "rss_mb_last": rows[-1][1], "rss_mb_max": max(r[1] for r in rows),
                  "cpu_share": steady, "cpu_ms_per_tick": 1000 * steady * base.plant.Ts,
                  "cpu_ms_per_tick_whole_run": 1000 * cpu / span * base.plant.Ts if span else None}
    out["process"] = per
    if keep_samples:
        out["rss_samples"] = sampler.samples
    shares = {p: v["cpu_share"] for p, v in per.items() if v["cpu_share"] is not None}
    out["busiest"] = max(shares, key=shares.get) if shares else None
    out["ok"] = (set(codes.values()) == {0} and out["every_sample_logged"]
                 and all(v < LATE_BAR for v in out["late_fraction"].values()))
    return out


def late_cell(run: dict) -> str:
    """A run's late-tick fractions in a table cell: plant/proxy/twin, %."""
    lf = run.get("late_fraction") or {}
    return "/".join(f"{100 * lf[k]:.2f}" for k in ("plant", "proxy", "twin") if k in lf)


def cpu_cell(run: dict, names) -> str:
    """A run's CPU per tick of the processes ``names`` in a table cell (ms, /-separated; - if none was sampled)."""
    cp = run.get("process") or {}
    return "/".join(f"{cp[k]['cpu_ms_per_tick']:.2f}" for k in names if k in cp) or "-"


def message_cost(n_plants: int, ticks: int) -> dict:
    """One wire message per plant against one per tick for the fleet: the CPU (both ends, one process, two Zenoh
    sessions on loopback) of publishing ``ticks`` ticks of N uplink samples and decoding them at a subscriber,
    per tick (ms)."""
    import threading as th

    import numpy as np

    from twinsync.transport.zenoh_session import SessionSettings, endpoint, free_port, publisher_for, session_scope
    from twinsync.wire.fleet import FleetUplink, decode, encode
    from twinsync.wire.messages import UplinkSample
    from twinsync.wire.messages import decode as wire_decode
    from twinsync.wire.messages import encode as wire_encode

    ep = endpoint(free_port())
    u = np.random.default_rng(0).normal(size=n_plants)
    out = {}
    with session_scope(SessionSettings(listen=[ep])) as sub_s, session_scope(SessionSettings(connect=[ep])) as pub_s:
        time.sleep(0.5)
        for how in ("per_plant", "per_tick"):
            want = ticks * (n_plants if how == "per_plant" else 1)
            got, done = [0], th.Event()

            def on(sample, how=how, got=got, done=done, want=want):
                b = sample.payload.to_bytes()
                decode(b, FleetUplink, n_plants) if how == "per_tick" else wire_decode(b, UplinkSample)
                got[0] += 1
                if got[0] >= want:
                    done.set()

            key = f"benchfleet/{how}"
            sub = sub_s.declare_subscriber(key, on)
            pub = publisher_for(pub_s, key, lossless=True, express=True)
            time.sleep(0.3)
            c0, w0 = time.process_time(), time.perf_counter()
            ul, yl = u.tolist(), u.tolist()
            for k in range(ticks):
                if how == "per_tick":
                    pub.put(encode(FleetUplink(k, k * 0.01, 1, ul, yl)))
                else:
                    for i in range(n_plants):
                        pub.put(wire_encode(UplinkSample(f"p{i}", k, k * 0.01, ul[i], yl[i], 1)))
            done.wait(60)
            cpu, wall = time.process_time() - c0, time.perf_counter() - w0
            out[how] = {"cpu_ms_per_tick": 1000 * cpu / ticks, "wall_ms_per_tick": 1000 * wall / ticks,
                        "received": got[0], "expected": want}
            sub.undeclare()
            pub.undeclare()
    out["ratio"] = out["per_plant"]["cpu_ms_per_tick"] / out["per_tick"]["cpu_ms_per_tick"]
    return out


def soak(n_plants: int, duration: float, model_path: Path, verbose: bool, schedule: str = "default") -> dict:
    """One long run; per process the RSS (MB, mean) over the second minute (after start-up) and the last minute of
    the data phase (``duration`` - 60 s to ``duration`` s after the launch: start-up takes seconds, so the window
    ends before the evaluator's scoring at the end, which reads the columns back and peaks: ``end_peak_mb``), the
    growth between them per minute, and every sample (5 s apart)."""
    r = fleet_run(n_plants, duration, model_path, 5.0, verbose, keep_samples=True, schedule=schedule)
    rss = {}
    for p, rows in r.pop("rss_samples", {}).items():
        if rows:
            early = [mb for t, mb, _ in rows if 60.0 <= t < 120.0] or [rows[0][1]]
            late = [mb for t, mb, _ in rows if duration - 60.0 <= t < duration] or [rows[-1][1]]
            a, b = sum(early) / len(early), sum(late) / len(late)
            rss[p] = {"second_minute_mb": a, "last_minute_mb": b,
                      "growth_mb_per_min": (b - a) / max(1.0, (duration - 90.0) / 60),
                      "end_peak_mb": max((mb for t, mb, _ in rows if t >= duration), default=None),
                      "every_5s_mb": [round(mb, 1) for _, mb, _ in rows]}
    r["rss"] = rss
    return r


def _scheduling_problem() -> str | None:
    """Why this host would refuse the scheduled variant (one line), None if it permits it."""
    from twinsync.transport.scheduling import HostGrants, plan_for, problem

    cfg = RunConfig(clock="realtime").with_overrides(SCHEDULES["scheduled"])
    grants = HostGrants.of_this_process()
    for role in ("plant", "evaluator"):
        if (why := problem(plan_for(role, cfg.realtime), grants)) is not None:
            return why
    return None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", default="1,50,100,200,400,800",
                   help="fleet sizes to run, increasing (comma-separated; 1: the host's baseline lateness, one pair)")
    p.add_argument("--duration", type=float, default=15.0, help="s of each run")
    p.add_argument("--soak", type=int, default=0, metavar="N", help="one long run of N plants (0: none)")
    p.add_argument("--soak-duration", type=float, default=600.0)
    p.add_argument("--scheduled", action="store_true",
                   help="each run also with real-time scheduling (realtime.priority=80, evaluator_priority=70), "
                        "labelled, right after the default one")
    p.add_argument("--scheduled-soak", action="store_true",
                   help="with --scheduled: the soak too (another --soak-duration)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--verbose", action="store_true", help="every line of the services on stderr")
    args = p.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",") if s.strip()]
    schedules = ("default", "scheduled") if args.scheduled else ("default",)
    if args.scheduled and (why := _scheduling_problem()) is not None:
        print(f"bench_fleet: error: --scheduled: {why}", file=sys.stderr)
        return 2
    cfg = RunConfig()
    model, _, _ = cached_model(cfg, lambda: progress("identifying the model once (cached)..."))
    load_before = os.getloadavg()[0]
    runs = []
    with tempfile.TemporaryDirectory(prefix="bench-fleet-model-") as tmp:
        model_path = Path(tmp) / "model.json"
        model.save(model_path)
        for n in sizes:
            for sched in schedules:
                progress(f"fleet of {n} ({sched}), {args.duration:g} s in real time at 100 Hz "
                         f"(load {os.getloadavg()[0]:.2f}) ...")
                r = fleet_run(n, args.duration, model_path, 1.0, args.verbose, schedule=sched)
                r["load_avg"] = os.getloadavg()[0]
                runs.append(r)
                progress(f"fleet of {n} ({sched}): ok {r['ok']}, late {r.get('late_fraction')}, "
                         f"busiest {r.get('busiest')}")
        progress("one message per plant against one per tick (N = 200, 300 ticks) ...")
        cost = message_cost(200, 300)
        soaks = []
        for sched in (schedules if args.scheduled_soak else ("default",)) if args.soak else ():
            progress(f"soak: fleet of {args.soak} ({sched}) for {args.soak_duration:g} s "
                     f"(load {os.getloadavg()[0]:.2f}) ...")
            soak_run = soak(args.soak, args.soak_duration, model_path, args.verbose, schedule=sched)
            soak_run["load_avg"] = os.getloadavg()[0]
            soaks.append(soak_run)
            progress(f"soak ({sched}): ok {soak_run['ok']}, late ticks {soak_run.get('late_ticks')}")
        soak_run = soaks[0] if soaks else None
    ok = [r["plants"] for r in runs if r["ok"] and r["schedule"] == "default"]
    ok_sched = [r["plants"] for r in runs if r["ok"] and r["schedule"] == "scheduled"]
    result = {"host": host(), "load_avg": {"before": load_before, "after": os.getloadavg()[0]}, "runs": runs,
              "fleet_max_n_100hz": max(ok) if ok else None, "bar": 200, "message_cost_n200": cost, "soak": soak_run,
              "fleet_max_n_100hz_scheduled": (max(ok_sched) if ok_sched else None) if args.scheduled else None,
              "soak_scheduled": soaks[1] if len(soaks) > 1 else None}
    if args.json:
        print(json.dumps(result, indent=2, default=str))
        return 0
    rows = [("N", "schedule", "ok", "late plant/proxy/twin %", "logged", "CPU ms/tick plant/proxy/twin/eval",
             "RSS MB max", "load")]
    for r in runs:
        cp = r.get("process") or {}
        rows.append((str(r["plants"]), r["schedule"], "yes" if r["ok"] else "no", late_cell(r),
                     "yes" if r.get("every_sample_logged") else "no", cpu_cell(r, PROCESSES),
                     "/".join(f"{cp[k]['rss_mb_max']:.0f}" for k in PROCESSES if k in cp), f"{r['load_avg']:.2f}"))
    print(table(rows))
    print(f"uplink of 200 plants, CPU per tick (both ends): one message per plant "
          f"{cost['per_plant']['cpu_ms_per_tick']:.2f} ms, one per tick {cost['per_tick']['cpu_ms_per_tick']:.2f} ms "
          f"({cost['ratio']:.0f}x)")
    print(f"largest N with < 0.1 % late ticks and every sample logged: {result['fleet_max_n_100hz']} (bar 200)")
    if args.scheduled:
        print(f"with real-time scheduling: {result['fleet_max_n_100hz_scheduled']}")
    for soak_run in soaks:
        print(f"soak of {soak_run['plants']} ({soak_run['schedule']}, {soak_run['duration_s']:g} s): "
              f"ok {soak_run['ok']}, late ticks {soak_run.get('late_ticks')} of {soak_run['ticks']}")
        rss = soak_run.get("rss", {})
        print("soak RSS MB second -> last minute of the data phase (MB/min): " + ", ".join(
            f"{k} {v['second_minute_mb']:.1f} -> {v['last_minute_mb']:.1f} ({v['growth_mb_per_min']:+.2f})"
            for k, v in rss.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
