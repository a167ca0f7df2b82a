"""The distributed system (four service processes over Zenoh on loopback) against the in-process run.

a) lockstep: the 50 s paper scenario through plant -> proxy -> twin -> evaluator vs the same twin in process
   (``simulate`` + ``run_twin``), one run each: wall time of the whole distributed run (process start to exit)
   and the data phase (plant's first sample to the evaluator's last message, from the evaluator's MCAP log);
   ``--compare B:W`` adds runs with other lockstep flows (batch B, window W) side by side, and runs with and
   without message authentication (the run's MAC on every message, twinsync.wire.auth; ``--insecure``) alternate,
   their data-phase samples/s side by side (``--repeats`` each); ``--cpu`` each
   service's CPU per sample; the main run's start-up and end as a timeline per service (each one's moments,
   twinsync.diagnostics.startup_trace, with the launcher's spawn and exit: where the time outside the data phase goes).
b) realtime (~10 s at each sample rate of --rates, default 100 Hz): plant -> twin latency minus the
   configured link delay, from the run's log: the proxy path
   (evaluator receipt of the cloud frame carrying packet k - its plant send time - delay) and the twin path
   (send time of the first twin sample with latest_k >= k - plant send time - delay). Next to it, in the same
   script run (before and after the runs), a raw Zenoh ping-pong between two processes (64 B payloads, the
   services' publisher settings).

A script, not a test: no assertions on timing. Shared hosts are noisy; compare figures of the same run only.

    .venv/bin/python bench/bench_services.py [--arch kalman] [--realtime-duration 10] [--json] [--verbose]
"""

from __future__ import annotations

import argparse
import bisect
import contextlib
import json
import os
import shutil
import struct
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from dataclasses import replace
from pathlib import Path

import numpy as np
from benchlib import ChildOutput, close_child, host, progress_for, table

from twinsync.config import RealtimeConfig, RunConfig, load_config
from twinsync.diagnostics.startup_trace import MOMENTS, STARTUP_TRACE_ENV, read_timelines
from twinsync.logs.mcap_log import read_log
from twinsync.logs.run_log import RunMeta
from twinsync.plant.loop import LocalLoop, simulate
from twinsync.plant.scenario import PAPER
from twinsync.services.runtime.launcher import Launcher, service_commands, write_config
from twinsync.studies.experiment import run_twin
from twinsync.studies.identification import identify
from twinsync.transport.scheduling import check as check_scheduling
from twinsync.transport.zenoh_session import SessionSettings, endpoint, free_port, publisher_for, session_scope
from twinsync.twins import resolve

#: the run configuration of a real-time rate that the defaults do not suit (Hz -> file under the project root)
RATE_CONFIGS = {1000: "bench/realtime-1khz.toml"}
#: the file whose ``[realtime]`` section is the scheduling "on" (SCHED_FIFO...) at every rate; "off" is the defaults
SCHEDULED_CONFIG = "bench/realtime-1khz.toml"
ROOT = Path(__file__).resolve().parent.parent
PING_KEY, PONG_KEY = "twinsync-bench/ping", "twinsync-bench/pong"
PAYLOAD_BYTES = 64


progress = progress_for("bench_services")


# -- distributed runs -----------------------------------------------------------------------------------------

def run_distributed(tmp: Path, model_path: Path, *, arch: str, clock: str, duration: float, seed: int,
                    verbose: bool, timeout_s: float, Ts: float = 0.01, env: dict[str, str] | None = None,
                    base: RunConfig | None = None, flow: tuple[int, int] | None = None,
                    fork: bool | None = None, insecure: bool = False) -> dict:
    """Start the four services (evaluator first), wait for the end; exit codes, wall time (and its start as Unix
    ns, ``t0_ns``, to set against the log's times), log path, each process's CPU s. ``flow``: lockstep (batch B,
    window W), else the configuration's defaults. ``fork``: the services forked from the launcher's fork server
    (None: as ``$TWINSYNC_FORK_SERVER`` says, on by default), or each a fresh interpreter (False). ``insecure``: the
    services without message authentication (``--insecure``), else with the run's secret."""
    namespace = f"bench{uuid.uuid4().hex[:10]}"
    log = tmp / f"{arch}-{clock}-{round(1 / Ts)}hz-{uuid.uuid4().hex[:6]}.mcap"
    cfg = replace(base or RunConfig(), seed=seed, clock=clock, namespace=namespace).with_overrides(
        {"twin.arch": arch, "scenario.duration_s": duration, "plant.Ts": Ts,
         **({"lockstep.batch": flow[0], "lockstep.window": flow[1]} if flow else {})})
    commands = service_commands(config=write_config(cfg, tmp), model=model_path, log=log, ready_timeout=30,
                                evaluator_json=True, insecure=insecure)
    with contextlib.redirect_stdout(ChildOutput(verbose)):
        t0, t0_ns = time.perf_counter(), time.time_ns()
        launcher = Launcher(colour=False, fork=fork)  # made inside the redirect: it relays to the sys.stdout it sees
        cpu = CpuSampler(launcher)
        try:
            for name, argv in commands.items():
                launcher.start(name, argv, env)
            codes = launcher.wait(timeout_s)
        except BaseException:
            launcher.stop()
            raise
        finally:
            cpu_s = cpu.stop()
        wall = time.perf_counter() - t0
    spawned = {n: c.spawned_ns for n, c in launcher.children.items()}
    if launcher.fork_servers:
        spawned[FORK_SERVER] = launcher.fork_servers[0].spawned_ns
    return {"codes": codes, "wall_s": wall, "t0_ns": t0_ns, "log": log, "ok": all(c == 0 for c in codes.values()),
            "cpu_s": cpu_s, "spawned_ns": spawned, "exited_ns": {n: c.exited_ns for n, c in launcher.children.items()}}


FORK_SERVER = "fork_server"  # its name in the timelines and CPU figures (it writes its own start-up timeline)


class CpuSampler:
    """CPU seconds (user + system, from /proc/<pid>/stat) of each child process of a launcher, and of its fork server
    (the imports it shares with the services it forks: a forked service's own CPU counts from its fork), sampled
    every ``period_s`` until :meth:`stop`: the last sample before a process exits is its total (within a period)."""

    def __init__(self, launcher, period_s: float = 0.2) -> None:
        self.launcher, self.period_s = launcher, period_s
        self.cpu_s: dict[str, float] = {}
        self._stop = threading.Event()
        self._tick = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            pids = {name: child.proc.pid for name, child in list(self.launcher.children.items())}
            if self.launcher.fork_servers:
                pids[FORK_SERVER] = self.launcher.fork_servers[0].pid
            for name, pid in pids.items():
                try:
                    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
                except (OSError, IndexError):
                    continue
                self.cpu_s[name] = (int(fields[11]) + int(fields[12])) / self._tick

    def stop(self) -> dict[str, float]:
        self._stop.set()
        self._thread.join()
        return dict(self.cpu_s)


def plant_to_evaluator_phase(log) -> dict:
    """Plant's first sample (its send time) to the evaluator's last data message (receive time), in s."""
    up = log.messages("/plant/uplink")
    truth = log.messages("/plant/truth")
    first = min(o["sent_ns"] for _, _, o in up) if up else min(pt for _, pt, _ in truth)
    # wall-clock receive times: publish_time (in lockstep, log_time is the sample grid)
    last = max(pt for topic in ("/plant/truth", "/twin", "/link", "/cloud") for _, pt, _ in log.messages(topic))
    return {"start_ns": first, "end_ns": last, "seconds": (last - first) / 1e9}


def timeline_ms(run: dict, stamps: dict[str, dict[str, int]], phase: dict) -> dict[str, dict[str, float]]:
    """Each service's start-up and end moments (twinsync.diagnostics.startup_trace), with the launcher's spawn and exit
    and the data phase's first sample and last message, in ms from the run's start (the first spawn)."""
    t0 = run["t0_ns"]
    out: dict[str, dict[str, float]] = {}
    for name, spawned in run["spawned_ns"].items():
        own = {"spawn": spawned, **stamps.get(name, {}), "exit": run["exited_ns"].get(name)}
        if name == "plant":
            own["first sample"] = phase["start_ns"]
        if name == "evaluator":
            own["last message"] = phase["end_ns"]
        out[name] = {m: (ns - t0) / 1e6 for m, ns in sorted(own.items(), key=lambda kv: kv[1] or 0) if ns}
    return out


def lockstep_run(tmp: Path, model_path: Path, args, duration: float, flow: tuple[int, int] | None = None,
                 cpu: bool = False, fork: bool | None = None, insecure: bool = False) -> dict:
    """One lockstep run over Zenoh: wall and data phase (s), samples, the log; ``cpu``: each service's CPU s;
    ``fork``, ``insecure``: :func:`run_distributed`'s."""
    arch = resolve(args.arch)
    label = (("defaults" if flow is None else f"B={flow[0]} W={flow[1]}") + (", fresh" if fork is False else "")
             + (", no MAC" if insecure else ""))
    progress(f"lockstep: {duration:g} s scenario over Zenoh (4 processes), arch {arch}, {label} ...")
    cpu_dir = tempfile.mkdtemp(prefix="cpu-", dir=tmp) if cpu else None
    if cpu_dir:
        os.environ["TWINSYNC_CPU"] = cpu_dir  # the services write their CPU seconds there (twinsync.diagnostics.hooks)
    timeline_dir = tempfile.mkdtemp(prefix="timeline-", dir=tmp)  # each service's start-up and end moments
    os.environ[STARTUP_TRACE_ENV] = timeline_dir  # every service's and the fork server's (the launcher's environment)
    try:
        run = run_distributed(tmp, model_path, arch=arch, clock="lockstep", duration=duration, seed=0,
                              verbose=args.verbose, timeout_s=duration * 2 + 90, flow=flow,
                              fork=fork, insecure=insecure)
    finally:
        os.environ.pop("TWINSYNC_CPU", None)
        os.environ.pop(STARTUP_TRACE_ENV, None)
    if not run["ok"]:
        raise SystemExit(f"bench_services: lockstep run failed ({label}), exit codes {run['codes']}")
    log = read_log(run["log"])
    phase = plant_to_evaluator_phase(log)
    twin_msgs = sorted(log.messages("/twin"), key=lambda m: m[2]["k"])
    progress(f"lockstep done ({label}): wall {run['wall_s']:.2f} s, data phase {phase['seconds']:.2f} s")
    out = {"flow": label, "wall_s": run["wall_s"], "data_phase_s": phase["seconds"], "samples": len(twin_msgs),
           "samples_per_s": len(twin_msgs) / phase["seconds"], "log": log, "twin_msgs": twin_msgs,
           # the whole run in three: the services' start (spawn to the plant's first sample), the data phase, the
           # end (the evaluator's last data message to the last exit: its backlog, scoring, the MCAP, done, exits)
           "startup_s": (phase["start_ns"] - run["t0_ns"]) / 1e9,
           "end_s": run["wall_s"] - (phase["end_ns"] - run["t0_ns"]) / 1e9,
           "process_cpu_s": run["cpu_s"], "timeline_ms": timeline_ms(run, read_timelines(Path(timeline_dir)), phase),
           "timeline_cpu_ms": {name: {m: ns / 1e6 for m, ns in cpu.items()}
                               for name, cpu in read_timelines(Path(timeline_dir), "cpu").items()}}
    if cpu_dir:
        out["cpu_s"] = {p.name.split(".")[0]: json.loads(p.read_text())["cpu_s"] for p in Path(cpu_dir).iterdir()}
    return out


WHOLE = ("wall_s", "startup_s", "data_phase_s", "end_s")


def _whole(run: dict) -> dict:
    """A lockstep run's whole-run figures (s)."""
    return {k: run[k] for k in WHOLE}


def _medians(runs: list[dict]) -> dict:
    """The median of each whole-run figure over ``runs``, and every run's wall time (``wall_s_runs``)."""
    return {**{k: float(np.median([r[k] for r in runs])) for k in WHOLE}, "wall_s_runs": [r["wall_s"] for r in runs]}


def lockstep_bench(tmp: Path, model, model_path: Path, args) -> dict:
    arch = resolve(args.arch)
    duration = args.lockstep_duration
    cfg = RunConfig(seed=0, scenario=PAPER.with_duration(duration))
    main = lockstep_run(tmp, model_path, args, duration, cpu=args.cpu)
    forked, fresh = [_whole(main)], []  # the whole run both ways, alternated (one run's start-up varies by ~30 ms)
    for i in range(max(1, args.repeats) * 2 - 1):
        if i % 2 == 0:
            fresh.append(_whole(lockstep_run(tmp, model_path, args, duration, fork=False)))
        else:
            forked.append(_whole(lockstep_run(tmp, model_path, args, duration)))
    compared = [lockstep_run(tmp, model_path, args, duration, flow=f) for f in args.compare]
    auth = authentication_cost(tmp, model_path, args, duration)
    cpu_per_sample = None
    if args.cpu:  # marginal CPU per sample: against a run a fifth as long (the fixed costs cancel out)
        short = lockstep_run(tmp, model_path, args, duration / 5, cpu=True)
        dn = main["samples"] - short["samples"]
        cpu_per_sample = {name: (main["cpu_s"][name] - short["cpu_s"].get(name, 0.0)) / dn * 1e6
                          for name in sorted(main["cpu_s"])}
    log, samples, twin_msgs = main["log"], main["samples"], main["twin_msgs"]
    whole = _medians(forked)
    run = {**whole, "timeline_ms": main["timeline_ms"], "timeline_cpu_ms": main["timeline_cpu_ms"]}
    phase = {"seconds": whole["data_phase_s"]}
    fresh_whole = _medians(fresh)
    progress("in-process ...")

    t0 = time.perf_counter()
    trace = simulate(LocalLoop.of_run(cfg), cfg.n_samples)
    sim_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    ref = run_twin(cfg, model, trace, arch)
    twin_s = time.perf_counter() - t0
    inproc = sim_s + twin_s
    y_dist = np.array([o["y"] for _, _, o in twin_msgs])
    identical = bool(len(y_dist) == len(ref.y_twin) and np.array_equal(y_dist, ref.y_twin))
    return {
        "arch": arch, "duration_s": duration, "samples": samples, "expected_samples": cfg.n_samples,
        "distributed_wall_s": run["wall_s"], "distributed_data_phase_s": phase["seconds"],
        "distributed_startup_s": run["startup_s"], "distributed_end_s": run["end_s"],
        "distributed_process_cpu_s": main["process_cpu_s"],
        "distributed_timeline_ms": run["timeline_ms"],
        "distributed_timeline_cpu_ms": run["timeline_cpu_ms"],
        "distributed_samples_per_s": samples / phase["seconds"],
        "distributed_wall_s_runs": whole["wall_s_runs"],
        "fresh_interpreters": {**fresh_whole, "ratio_wall_over_in_process": fresh_whole["wall_s"] / inproc},
        "in_process_simulate_s": sim_s, "in_process_twin_s": twin_s, "in_process_total_s": inproc,
        "in_process_samples_per_s": cfg.n_samples / inproc,
        "ratio_data_phase_over_in_process": phase["seconds"] / inproc,
        "ratio_wall_over_in_process": run["wall_s"] / inproc,
        "twin_output_bit_identical": identical,
        "messages_logged": sum(log.counts.values()),
        "flow": {"batch": cfg.lockstep.batch, "window": cfg.lockstep.window},
        "compared": [{k: v for k, v in c.items() if k not in ("log", "twin_msgs")} | {
            "ratio_data_phase_over_in_process": c["data_phase_s"] / inproc,
            "ratio_wall_over_in_process": c["wall_s"] / inproc} for c in compared],
        "cpu_us_per_sample": cpu_per_sample,
        "authentication": auth,
    }


def authentication_cost(tmp: Path, model_path: Path, args, duration: float) -> dict:
    """Lockstep runs with the run's MAC on every message and without (``--insecure``), alternated
    (``--repeats`` each): the median data-phase samples/s of each, and the cost in per cent."""
    runs: dict[str, list[float]] = {"with_mac": [], "without_mac": []}
    for _ in range(max(1, args.repeats)):
        for name, insecure in (("with_mac", False), ("without_mac", True)):
            runs[name].append(lockstep_run(tmp, model_path, args, duration, insecure=insecure)["samples_per_s"])
    med = {name: float(np.median(v)) for name, v in runs.items()}
    return {"with_mac_samples_per_s": med["with_mac"], "without_mac_samples_per_s": med["without_mac"],
            "cost_pct": (1 - med["with_mac"] / med["without_mac"]) * 100, "runs_samples_per_s": runs,
            "best_with_mac_samples_per_s": max(runs["with_mac"]),
            "best_without_mac_samples_per_s": max(runs["without_mac"])}


def percentiles(xs: list[float]) -> dict:
    if not xs:
        return {"n": 0, "median": None, "p99": None, "min": None, "max": None}
    a = np.asarray(xs, float)
    return {"n": int(len(a)), "median": float(np.median(a)), "p99": float(np.percentile(a, 99)),
            "min": float(a.min()), "max": float(a.max())}


def realtime_latencies(log, delay_s: float, Ts: float) -> dict:
    """Per delivered packet: proxy-path and twin-path latency minus the configured delay (ms)."""
    delay_ns = round(delay_s * 1e9)
    delivered: dict[int, tuple[int, int]] = {}  # k -> (plant sent_ns, evaluator receipt of its cloud frame)
    for log_ns, _, frame in log.messages("/cloud"):
        for p in frame["packets"]:
            delivered.setdefault(p["k"], (p["sent_ns"], log_ns))
    twin = sorted((o["k"], o["latest_k"] if o["latest_k"] is not None else -1, o["sent_ns"])
                  for _, _, o in log.messages("/twin"))
    twin_k = [t[0] for t in twin]
    latest = np.maximum.accumulate([t[1] for t in twin]).tolist() if twin else []  # non-decreasing by design
    proxy_ms, twin_ms, missed_tick = [], [], 0
    intended = round(delay_s / Ts)  # the tick (after k) a packet is meant to count at
    for k, (sent_ns, recv_ns) in sorted(delivered.items()):
        proxy_ms.append((recv_ns - sent_ns - delay_ns) / 1e6)
        i = bisect.bisect_left(latest, k)
        if i < len(twin):
            twin_ms.append((twin[i][2] - sent_ns - delay_ns) / 1e6)
            missed_tick += twin_k[i] > k + intended
    lost = sum(1 for _, _, o in log.messages("/link") if o["lost"])
    # the plant's own lateness against its schedule t0 + k Ts: host scheduling noise seen by every process
    starts = [o["body"] for _, _, o in log.messages("/control") if o["kind"] == "start"]
    plant_late_ms = []
    if starts:
        t0_ns = int(starts[0]["t0_ns"])
        plant_late_ms = [(o["sent_ns"] - t0_ns - round(o["k"] * Ts * 1e9)) / 1e6
                         for _, _, o in log.messages("/plant/uplink")]
    return {"delivered": len(delivered), "lost": lost, "proxy_path_ms": percentiles(proxy_ms),
            "twin_path_ms": percentiles(twin_ms), "plant_send_lateness_ms": percentiles(plant_late_ms),
            "packets_late_for_their_tick": missed_tick, "twin_tick_phase_ms": 0.5 * Ts * 1e3}


def stage_summary(folder: Path, delay_s: float) -> dict:
    """Where a packet's time goes (ms, median/p99 over packets), from the services' stage traces
    (twinsync.diagnostics.stage_trace): plant put -> proxy callback -> its main thread -> due -> wake -> put ->
    evaluator callback -> its main thread; and the twin's tick wake-up lateness."""
    from twinsync.diagnostics.stage_trace import read_traces

    tr = read_traces(folder)
    ev = {r["k"]: r for r in tr.get("evaluator", [])}
    delay_ns = round(delay_s * 1e9)
    spans: dict[str, list[float]] = {}

    def add(name: str, a: int | None, b: int | None, minus: int = 0) -> None:
        if a is not None and b is not None:
            spans.setdefault(name, []).append((b - a - minus) / 1e6)

    seen: set[int] = set()
    for r in tr.get("proxy", []):
        if r["k"] in seen:  # a duplicate's second copy
            continue
        seen.add(r["k"])
        add("1 uplink hop: plant put -> proxy callback", r["sent"], r["cb"])
        add("2 proxy queue hop: callback -> main thread", r["cb"], r["pickup"])
        add("3 hold beyond the delay: due - plant put - delay", r["sent"], r["due"], delay_ns)
        add("4 release wake-up: wake - due", r["due"], r["wake"])
        add("5 wake -> cloud put", r["wake"], r["put"])
        add("6 cloud put (Zenoh put call)", r["put"], r["put_done"])
        e = ev.get(r["k"])
        if e is not None:
            add("7 cloud hop: proxy put -> evaluator callback", r["put"], e["cb"])
            add("8 evaluator queue hop: callback -> main thread", e["cb"], e["pickup"])
            add("= plant put -> evaluator callback - delay", r["sent"], e["cb"], delay_ns)
    rx: dict[int, int] = {}
    for r in tr.get("twin-rx", []):
        rx.setdefault(r["k"], r["cb"])
    for r in tr.get("proxy", []):
        if (cb := rx.pop(r["k"], None)) is not None:  # the first copy's
            add("7' cloud hop: proxy put -> twin callback", r["put"], cb)
            add("=' plant put -> twin callback - delay", r["sent"], cb, delay_ns)
    for r in tr.get("twin", []):
        add("twin tick wake-up: wake - due", r["due"], r["wake"])
        add("twin tick: wake -> output put", r["wake"], r["done"])
    return {name: percentiles(v) for name, v in sorted(spans.items())}


OWN_RECEIVE = "on-own-receive"  # the scheduled run with the evaluator's receive threads at its own priority


def scheduling_of(label: str) -> RealtimeConfig:
    """The ``[realtime]`` of a run labelled ``off`` (the defaults: time-shared), ``on`` (SCHEDULED_CONFIG's) or
    ``on-own-receive`` (SCHEDULED_CONFIG's without ``evaluator_receive_priority``: the peer of ``on`` at 100 Hz)."""
    if label == "off":
        return RealtimeConfig()
    rt = load_config(ROOT / SCHEDULED_CONFIG).realtime
    return replace(rt, evaluator_receive_priority=0) if label == OWN_RECEIVE else rt


def realtime_bench(tmp: Path, args, rate_hz: float, scheduling: str | None = None) -> dict:
    """One real-time run at ``rate_hz``; ``scheduling``: ``off`` or ``on`` (:func:`scheduling_of`), None: as the
    rate's configuration says."""
    from twinsync.studies.model_cache import cached_model

    arch = resolve(args.arch)
    duration = args.realtime_duration
    Ts = 1.0 / rate_hz
    progress(f"realtime at {rate_hz:g} Hz: the model for Ts {Ts * 1e3:g} ms (cached after the first time) ...")
    base = load_config(ROOT / RATE_CONFIGS[round(rate_hz)]) if round(rate_hz) in RATE_CONFIGS else RunConfig()
    if args.delay is not None:
        base = base.with_overrides({"network.delay_s": args.delay})
    if scheduling is not None:
        base = replace(base, realtime=scheduling_of(scheduling))
    sched = scheduling or ("off" if base.realtime == RealtimeConfig() else "on")
    model, _, _ = cached_model(base.with_overrides({"plant.Ts": Ts}))
    model_path = tmp / f"model-{rate_hz:g}hz.json"
    model.save(model_path)
    progress(f"realtime: {duration:g} s at {rate_hz:g} Hz over Zenoh (4 processes), arch {arch}, scheduling {sched} "
             f"...")
    trace_dir = tmp / f"trace-{rate_hz:g}hz-{sched}"
    env = {"TWINSYNC_TRACE": str(trace_dir)} if args.trace else None
    run = run_distributed(tmp, model_path, arch=arch, clock="realtime", duration=duration, seed=0,
                          verbose=args.verbose, timeout_s=duration + 90, Ts=Ts, env=env, base=base)
    if not run["ok"]:
        raise SystemExit(f"bench_services: realtime run failed, exit codes {run['codes']}")
    log = read_log(run["log"])
    run_cfg = RunMeta.from_record(log.metadata.get("run", {})).config
    delay_s, Ts = run_cfg.network.delay_s, run_cfg.plant.Ts
    lat = realtime_latencies(log, delay_s, Ts)
    summary = json.loads(log.metadata.get("summary", {}).get("json", "{}"))
    lat["lateness"] = summary.get("lateness")  # the evaluator's, per node: late ticks (> half a period late)
    lat["late_tick_fraction"] = {name: v["late_fraction"] for name, v in (summary.get("lateness") or {}).items()}
    lat["config"] = RATE_CONFIGS.get(round(rate_hz), "defaults")
    lat["cpu_s"] = run["cpu_s"]  # per service, the whole process (start-up, the run, the end)
    if args.trace:
        lat["stages_ms"] = stage_summary(trace_dir, delay_s)
    progress(f"realtime done: wall {run['wall_s']:.2f} s")
    return {"arch": arch, "duration_s": duration, "delay_s": delay_s, "Ts": Ts, "rate_hz": rate_hz,
            "wall_s": run["wall_s"], "scheduling": sched, "scheduling_settings": _plain_realtime(base.realtime),
            **lat}


def _plain_realtime(rt: RealtimeConfig) -> dict:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in vars(rt).items()}



# -- raw Zenoh ping-pong --------------------------------------------------------------------------------------

def echo_main(listen: str) -> int:
    """Child process: echo every ping back as a pong until stdin closes."""
    with session_scope(SessionSettings(listen=[listen])) as session:
        pub = publisher_for(session, PONG_KEY, lossless=True)
        sub = session.declare_subscriber(PING_KEY, lambda sample: pub.put(sample.payload))
        try:
            print("ready", flush=True)
            sys.stdin.read()
        finally:
            sub.undeclare()
    return 0


def ping_pong(n: int, warmup: int) -> dict:
    """Round trips of 64 B payloads to an echo process (peers on 127.0.0.1, scouting off), in µs."""
    ep = endpoint(free_port())
    child = subprocess.Popen([sys.executable, os.path.abspath(__file__), "--echo", ep], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True)
    # a pong that never comes would block recv() forever: give up on the whole script instead
    watchdog = threading.Timer(60.0, lambda: (progress("ping-pong stuck; aborting"), child.kill(), os._exit(3)))
    watchdog.daemon = True
    try:
        line = child.stdout.readline() if child.stdout else ""
        if line.strip() != "ready":
            raise SystemExit(f"bench_services: echo process did not start (got {line!r})")
        watchdog.start()
        with session_scope(SessionSettings(connect=[ep])) as session:
            pub = publisher_for(session, PING_KEY, lossless=True)
            sub = session.declare_subscriber(PONG_KEY)  # FIFO channel, recv() in this thread
            try:
                deadline = time.monotonic() + 10.0
                while True:  # until the link is up both ways
                    pub.put(bytes(PAYLOAD_BYTES))
                    time.sleep(0.02)
                    if sub.try_recv() is not None:
                        break
                    if time.monotonic() > deadline:
                        raise SystemExit("bench_services: no pong from the echo process within 10 s")
                time.sleep(0.05)
                while sub.try_recv() is not None:
                    pass
                pad = bytes(PAYLOAD_BYTES - 8)
                rtt_ns = []
                for i in range(warmup + n):
                    payload = struct.pack("<q", i) + pad
                    t0 = time.perf_counter_ns()
                    pub.put(payload)
                    reply = sub.recv()
                    t1 = time.perf_counter_ns()
                    if struct.unpack_from("<q", reply.payload.to_bytes())[0] != i:
                        raise SystemExit("bench_services: ping-pong out of order")
                    if i >= warmup:
                        rtt_ns.append(t1 - t0)
            finally:
                sub.undeclare()
    finally:
        watchdog.cancel()
        close_child(child)
    rtt_us = [x / 1e3 for x in rtt_ns]
    rtt = percentiles(rtt_us)
    one_way = percentiles([x / 2 for x in rtt_us])
    return {"payload_bytes": PAYLOAD_BYTES, "round_trips": n, "warmup": warmup, "rtt_us": rtt, "one_way_us": one_way}


# -- output ---------------------------------------------------------------------------------------------------

def _ms(v: float | None) -> str:
    return "-" if v is None else f"{v:.2f}"


TIMELINE_ROWS = ("spawn", *MOMENTS[:MOMENTS.index("start") + 1], "first sample", "last message",
                 *MOMENTS[MOMENTS.index("start") + 1:], "exit")


def print_timeline(tl: dict[str, dict[str, float]], cpu: dict[str, dict[str, float]]) -> None:
    """The start-up and end of the main lockstep run: each service's moments, ms from the first spawn; and its
    process's CPU ms by its start and by its close."""
    names = [n for n in ("plant", "proxy", "twin", "evaluator") if n in tl] + sorted(set(tl) - {
        "plant", "proxy", "twin", "evaluator"})
    rows = [("start-up and end, ms from the first spawn", *names)]
    for m in TIMELINE_ROWS:
        if any(m in tl[n] for n in names):
            rows.append((m, *(f"{tl[n][m]:.0f}" if m in tl[n] else "" for n in names)))
    for m in ("start", "closed"):
        if any(m in cpu.get(n, {}) for n in names):
            rows.append((f"(CPU ms by {m})", *(f"{cpu[n][m]:.0f}" if m in cpu.get(n, {}) else "" for n in names)))
    print(table(rows))


def _label(rt: dict) -> str:
    """A real-time run's row prefix: its rate and scheduling."""
    s = rt.get("scheduling_settings") or {}
    on = "time-shared" if rt.get("scheduling") == "off" else f"SCHED_FIFO {s.get('priority')}"
    if rt.get("scheduling") != "off":
        on += (f" (evaluator receive {r})" if (r := s.get("evaluator_receive_priority")) else
               f" (evaluator receive {s.get('evaluator_priority')}, its own)")
    return f"{rt['rate_hz']:g} Hz, {on}: "


def print_report(res: dict) -> None:
    ls = res.get("lockstep")
    if ls:
        print(f"a) lockstep, {ls['duration_s']:g} s paper scenario, arch {ls['arch']}: {ls['samples']} samples "
              f"(of {ls['expected_samples']}), one run each")
        rows = [("run", "seconds", "samples/s", "x in-process")]
        rows.append(("in process: simulate + run_twin", f"{ls['in_process_total_s']:.3f}",
                     f"{ls['in_process_samples_per_s']:,.0f}", "1.0"))
        rows.append(("  simulate", f"{ls['in_process_simulate_s']:.3f}", "", ""))
        rows.append(("  run_twin", f"{ls['in_process_twin_s']:.3f}", "", ""))
        rows.append(("over Zenoh, data phase", f"{ls['distributed_data_phase_s']:.3f}",
                     f"{ls['distributed_samples_per_s']:,.0f}", f"{ls['ratio_data_phase_over_in_process']:.1f}"))
        n = len(ls.get("distributed_wall_s_runs") or [1])
        rows.append((f"over Zenoh, whole run (start..exit; median of {n})", f"{ls['distributed_wall_s']:.3f}",
                     f"{ls['samples'] / ls['distributed_wall_s']:,.0f}", f"{ls['ratio_wall_over_in_process']:.2f}"))
        if ls.get("distributed_startup_s") is not None:
            rows.append(("  start-up (spawn..first sample)", f"{ls['distributed_startup_s']:.3f}", "", ""))
            rows.append(("  end (last message..last exit)", f"{ls['distributed_end_s']:.3f}", "", ""))
        if fr := ls.get("fresh_interpreters"):
            rows.append((f"  each service a fresh interpreter (no fork server; median of {len(fr['wall_s_runs'])})",
                         f"{fr['wall_s']:.3f}", f"{ls['samples'] / fr['wall_s']:,.0f}",
                         f"{fr['ratio_wall_over_in_process']:.2f}"))
            rows.append(("    its start-up, end", f"{fr['startup_s']:.3f}, {fr['end_s']:.3f}", "", ""))
        for c in ls.get("compared") or []:
            rows.append((f"  {c['flow']}: data phase", f"{c['data_phase_s']:.3f}", f"{c['samples_per_s']:,.0f}",
                         f"{c['ratio_data_phase_over_in_process']:.1f}"))
            rows.append((f"  {c['flow']}: whole run", f"{c['wall_s']:.3f}", f"{c['samples'] / c['wall_s']:,.0f}",
                         f"{c['ratio_wall_over_in_process']:.1f}"))
        if a := ls.get("authentication"):
            n = len(a["runs_samples_per_s"]["with_mac"])
            rows.append((f"  data phase, every message with the run's MAC (median of {n}; best)", "",
                         f"{a['with_mac_samples_per_s']:,.0f}; {a['best_with_mac_samples_per_s']:,.0f}", ""))
            rows.append((f"  data phase, without (--insecure; median of {n}; best): MAC cost {a['cost_pct']:.1f} %",
                         "", f"{a['without_mac_samples_per_s']:,.0f}; {a['best_without_mac_samples_per_s']:,.0f}",
                         ""))
        print(table(rows))
        f = ls.get("flow") or {}
        print(f"twin output bit-identical to the in-process run: {'yes' if ls['twin_output_bit_identical'] else 'NO'}"
              f"; {ls['messages_logged']} messages logged; over Zenoh with lockstep.batch {f.get('batch')}, "
              f"lockstep.window {f.get('window')} (the defaults) unless named")
        if ls.get("distributed_timeline_ms"):
            print_timeline(ls["distributed_timeline_ms"], ls.get("distributed_timeline_cpu_ms") or {})
        if ls.get("distributed_process_cpu_s"):
            print("CPU seconds per process over the whole run (start-up, data, end; sampled every 0.2 s): "
                  + ", ".join(f"{name} {s:.2f}" for name, s in sorted(ls["distributed_process_cpu_s"].items())))
        if ls.get("cpu_us_per_sample"):
            print("CPU per sample (user + system, every thread; marginal: against a run a fifth as long): "
                  + ", ".join(f"{name} {us:.0f} us" for name, us in ls["cpu_us_per_sample"].items()))
        print()
    rts = res.get("realtime") or []
    if rts or res.get("ping_pong_before") or res.get("ping_pong_after"):
        print("b) realtime latency beyond the configured delay, and raw Zenoh ping-pong (same script run)")
        rows = [("path", "n", "median", "p99", "max", "unit")]
        for rt in rts:
            hz = _label(rt)
            for key, label in (("proxy_path_ms", "plant -> proxy -> evaluator (cloud frame) - delay"),
                               ("twin_path_ms", "plant -> twin publishes a y' using k - delay"),
                               ("plant_send_lateness_ms", "(plant's own send lateness vs t0 + k Ts)")):
                s = rt[key]
                rows.append((hz + label, str(s["n"]), _ms(s["median"]), _ms(s["p99"]), _ms(s["max"]), "ms"))
        for when, pp in (("before", res.get("ping_pong_before")), ("after", res.get("ping_pong_after"))):
            if not pp:
                continue
            for key, label in (("rtt_us", f"ping-pong round trip, {pp['payload_bytes']} B, {when} runs"),
                               ("one_way_us", f"ping-pong one way (rtt/2), {when} runs")):
                s = pp[key]
                rows.append((label, str(s["n"]), f"{s['median']:.1f}", f"{s['p99']:.1f}", f"{s['max']:.1f}", "us"))
        print(table(rows))
        for rt in rts:
            print(f"realtime run at {_label(rt)}{rt['duration_s']:g} s, arch {rt['arch']}, "
                  f"delay {rt['delay_s'] * 1e3:g} ms, "
                  f"{rt['delivered']} packets delivered, {rt['lost']} lost, wall {rt['wall_s']:.1f} s; twin path "
                  f"includes the twin's tick phase (ticks at t0 + (k + 1/2) Ts, ~{rt['twin_tick_phase_ms']:g} ms "
                  f"by design); {rt['packets_late_for_their_tick']} packets missed their intended twin tick")
    for rt in rts:
        for name, v in (rt.get("lateness") or {}).items():
            print(f"{_label(rt)}{name} late ticks {v['late_ticks']} of {v['ticks']} "
                  f"({v['late_fraction']:.3%}; late = more than {v['tolerance_ms']:g} ms after due), lateness median "
                  f"{_ms(v['median_ms'])} p99 {_ms(v['p99_ms'])} max {_ms(v['max_ms'])} ms")
    for rt in rts:
        if rt.get("cpu_s"):
            print(f"{_label(rt)}CPU seconds per process over the whole run ({rt['duration_s']:g} s of "
                  f"samples, wall {rt['wall_s']:.1f} s): " + ", ".join(f"{name} {v:.2f}" for name, v in
                                                                     sorted(rt["cpu_s"].items())))
    for rt in rts:
        if rt.get("stages_ms"):
            print(f"\nstages at {_label(rt)}(--trace), ms")
            rows = [("stage", "n", "median", "p99", "max")]
            rows += [(name, str(s["n"]), _ms(s["median"]), _ms(s["p99"]), _ms(s["max"]))
                     for name, s in rt["stages_ms"].items()]
            print(table(rows))
    h = res["host"]
    print(f"host: {h['cpus']} CPUs, load {h['loadavg_1m']:.2f} at the end, Python {h['python']}; a shared, "
          "virtualised host (steal up to ~36 % seen): absolute figures are noisy, compare within one run")


def headline(res: dict) -> dict:
    """The figures issue 10 asks for, side by side: proxy-added latency (ms) at 100 Hz and 1 kHz, the raw Zenoh
    one way (ms) measured in the same run, and each process's late-tick fraction at 1 kHz."""
    runs = res.get("realtime") or []
    # the headline: with the real-time scheduling on where it was measured (as an operator runs it), else off
    rt = {round(r["rate_hz"]): r for r in sorted(runs, key=lambda r: r.get("scheduling") == "on")}
    off = {round(r["rate_hz"]): r for r in runs if r.get("scheduling") == "off"}
    own = {round(r["rate_hz"]): r for r in runs if r.get("scheduling") == OWN_RECEIVE}
    pp = res.get("ping_pong_before")

    def lat(runs: dict, rate: int) -> dict | None:
        s = runs.get(rate, {}).get("proxy_path_ms")
        return None if not s or s["median"] is None else {"median": s["median"], "p99": s["p99"]}

    def at_twin(runs: dict, rate: int) -> dict | None:
        """--trace: the same path measured at the twin's receipt (its Zenoh callback), the proxy's consumer on the
        control path, where the evaluator's (the logger's) own receive delay is not in it."""
        s = (runs.get(rate, {}).get("stages_ms") or {}).get("=' plant put -> twin callback - delay")
        return None if not s or s.get("median") is None else {"median": s["median"], "p99": s["p99"]}

    return {"proxy_added_latency_ms": lat(rt, 100), "proxy_added_latency_ms_1khz": lat(rt, 1000),
            "proxy_added_latency_ms_at_twin": at_twin(rt, 100),
            "proxy_added_latency_ms_unscheduled": lat(off, 100),
            # the same scheduling, the evaluator's receive threads at its own priority (below the control path's)
            "proxy_added_latency_ms_evaluator_own_receive": lat(own, 100),
            "proxy_added_latency_ms_at_twin_evaluator_own_receive": at_twin(own, 100),
            "raw_zenoh_one_way_ms": None if not pp else {"median": pp["one_way_us"]["median"] / 1e3,
                                                         "p99": pp["one_way_us"]["p99"] / 1e3},
            "late_tick_fraction_1khz": rt.get(1000, {}).get("late_tick_fraction"),
            "late_tick_fraction_1khz_unscheduled": off.get(1000, {}).get("late_tick_fraction"),
            "scheduling": {f"{rate}hz": r.get("scheduling") for rate, r in sorted(rt.items())}}


def _flow(text: str) -> tuple[int, int]:
    """``B:W`` as (batch, window), checked as the configuration checks them."""
    try:
        b, w = (int(x) for x in text.split(":"))
        RunConfig().with_overrides({"lockstep.batch": b, "lockstep.window": w})
    except Exception as exc:  # noqa: BLE001 - argparse turns it into one line, exit 2
        raise argparse.ArgumentTypeError(f"{text!r} is not B:W with 1 <= B <= W ({exc})") from None
    return b, w


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--arch", default="kalman", help="twin architecture for both runs (default kalman)")
    p.add_argument("--lockstep-duration", type=float, default=50.0, help="lockstep scenario length, s (default 50)")
    p.add_argument("--realtime-duration", type=float, default=10.0, help="realtime run length, s (default 10)")
    p.add_argument("--rates", default="100,1000", help="realtime sample rates, Hz, comma-separated (default 100,1000;"
                                                       " 1 kHz runs bench/realtime-1khz.toml, its model identified "
                                                       "at 1 kHz: the defaults' process noise throws the ball off the "
                                                       "beam there)")
    p.add_argument("--delay", type=float, default=None, metavar="S",
                   help="realtime: the link's delay, s (default the configuration's, 0.04: a whole number of periods, "
                        "so a packet's release coincides with the plant's next sample)")
    p.add_argument("--pings", type=int, default=3000, help="ping-pong round trips measured (default 3000)")
    p.add_argument("--skip", action="append", default=[], choices=["lockstep", "realtime", "ping"],
                   help="leave a part out (repeatable)")
    p.add_argument("--schedule", choices=["both", "off", "on", "config"], default="both",
                   help="realtime: each rate time-shared (off: the [realtime] defaults) and with the real-time "
                        f"scheduling of {SCHEDULED_CONFIG}'s [realtime] (on: SCHED_FIFO...), side by side (both, the "
                        "default; at 100 Hz also on with the evaluator's receive threads at its own priority), one "
                        "of them, or as the rate's configuration says (config)")
    p.add_argument("--trace", action="store_true", help="realtime: the services stamp each stage of a packet "
                                                        "($TWINSYNC_TRACE); print where the latency goes")
    p.add_argument("--compare", action="append", default=[], metavar="B:W", type=_flow,
                   help="lockstep: also run with lockstep.batch B and lockstep.window W, e.g. 1:1 (a round trip "
                        "per sample); repeatable")
    p.add_argument("--repeats", type=int, default=3,
                   help="lockstep: runs of the whole scenario each way -- forked from the fork server (the default) "
                        "and each service a fresh interpreter -- alternated; the whole-run figures are their medians "
                        "(default 3)")
    p.add_argument("--cpu", action="store_true",
                   help="lockstep: each service's CPU per sample (one more run, a fifth as long, to subtract)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the tables")
    p.add_argument("--verbose", action="store_true", help="relay all service output to stderr")
    p.add_argument("--keep", action="store_true", help="keep the temporary directory with the logs")
    p.add_argument("--echo", metavar="ENDPOINT", help=argparse.SUPPRESS)  # internal: the ping-pong echo child
    args = p.parse_args(argv)
    if args.echo:
        return echo_main(args.echo)

    res: dict = {"benchmark": "services_vs_in_process"}
    tmp = Path(tempfile.mkdtemp(prefix="twinsync-bench-"))
    try:
        if "ping" not in args.skip:
            progress(f"ping-pong: {args.pings} round trips of {PAYLOAD_BYTES} B to an echo process ...")
            res["ping_pong_before"] = ping_pong(args.pings, warmup=300)
        if {"lockstep", "realtime"} - set(args.skip):
            progress("identifying the model (seed 0) ...")
            model, _ = identify()
            model_path = tmp / "model.json"
            model.save(model_path)
            if "lockstep" not in args.skip:
                res["lockstep"] = lockstep_bench(tmp, model, model_path, args)
            if "realtime" not in args.skip:
                modes = {"both": ("off", "on"), "off": ("off",), "on": ("on",), "config": (None,)}[args.schedule]
                on = RunConfig(clock="realtime", realtime=scheduling_of("on"))
                if "on" in modes and (why := check_scheduling(on)) is not None:  # not root, no CAP_SYS_NICE...
                    if args.schedule == "on":
                        raise SystemExit(f"bench_services: {why}")
                    progress(f"the scheduled runs are left out: {why}")
                    res["scheduling_left_out"] = why
                    modes = tuple(m for m in modes if m != "on")
                res["realtime"] = [realtime_bench(tmp, args, float(r), m) for r in args.rates.split(",")
                                   for m in modes + ((OWN_RECEIVE,) if "on" in modes and round(float(r)) == 100
                                                     and scheduling_of("on").evaluator_receive_priority else ())]
            if "ping" not in args.skip:
                progress("ping-pong again, after the runs ...")
                res["ping_pong_after"] = ping_pong(args.pings, warmup=300)
    finally:
        if args.keep:
            progress(f"logs kept in {tmp}")
        else:
            shutil.rmtree(tmp, ignore_errors=True)
    res.update(headline(res))
    res["host"] = host()
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        print_report(res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
