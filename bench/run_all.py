"""``make bench``: every benchmark of bench/ in one run, one table of each figure beside its peer, and
``bench/results.json`` with the headline figures under fixed keys (issue 10's list).

Each script runs as its own process with ``--json`` (so each starts clean); their full outputs are kept in the
results file under ``runs``. Figures a benchmark did not measure are ``null`` and say so. The load
average is noted before and after; on a shared host, compare figures of the same run only.

    .venv/bin/python bench/run_all.py [--out bench/results.json] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from benchlib import host, progress_for, table

HERE = Path(__file__).resolve().parent
progress = progress_for("bench")

#: script -> extra arguments (quick: shorter runs for a smoke test of the whole chain)
SCRIPTS = {
    "bench_experiment.py": ([], ["--repeat", "1"]),
    "bench_services.py": (["--trace"], ["--lockstep-duration", "10", "--realtime-duration", "3", "--rates", "100",
                               "--pings", "300", "--repeats", "1"]),
    "bench_replay.py": ([], ["--duration", "10", "--report-duration", "60", "--repeat", "1"]),
    "bench_wire.py": ([], []),
    "bench_plant.py": ([], ["--repeat", "1", "--samples", "1000"]),
    "bench_twins.py": ([], ["--repeat", "1"]),
    "bench_link.py": ([], ["--repeat", "2"]),
    "proxy_fidelity.py": (["--profiles", "paper", "--packets", "30000"], ["--profiles", "paper", "--packets", "3000"]),
    "bench_montecarlo.py": (["--runs", "1000", "--serial-runs", "60"], ["--runs", "150", "--serial-runs", "9",
                                                                        "--seeds", "2", "--pool-runs", "300",
                                                                        "--dask-runs", "150", "--dask-workers", "1,2"]),
    "bench_forms.py": ([], ["--runs", "16", "--scalar-runs", "4", "--fleet", "50", "--ticks", "100", "--repeat", "1"]),
    "bench_restart.py": ([], ["--duration", "25"]),
    "bench_soak.py": (["--duration", "600"], ["--duration", "60"]),
    "bench_fleet.py": (["--sizes", "1,50,100,200,400,800,1000", "--duration", "15", "--soak", "200", "--scheduled"],
                       ["--sizes", "1,50", "--duration", "5"]),
    "bench_shard.py": ([], ["--plants", "10", "--buckets", "4", "--duration", "12"]),
    "bench_opcua.py": ([], ["--seconds", "2"]),
    "bench_hosts.py": ([], ["--sizes", "50", "--duration", "5", "--pings", "300"]),
}


def run_script(name: str, extra: list[str]) -> dict:
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, str(HERE / name), "--json", *extra], capture_output=True, text=True,
                       timeout=3600)
    if r.returncode != 0:
        raise RuntimeError(f"{name} failed ({r.returncode}): {r.stderr.strip()[-3000:]}")
    out = json.loads(r.stdout)
    out["_wall_s"] = time.perf_counter() - t0
    return out


def dig(d, *path):
    """d[path[0]][path[1]]..., None where anything is missing."""
    for p in path:
        if not isinstance(d, dict | list):
            return None
        try:
            d = d[p]
        except (KeyError, IndexError, TypeError):
            return None
    return d


def headline(runs: dict) -> dict:
    s, rp, w = runs.get("bench_services.py", {}), runs.get("bench_replay.py", {}), runs.get("bench_wire.py", {})
    ls = dig(s, "lockstep") or {}
    rt = {round(x["rate_hz"]): x for x in (dig(s, "realtime") or [])}
    pp = dig(s, "ping_pong_before") or {}
    decode_rows = [r for r in (dig(w, "rows") or []) if "decode_old_us" in r and "decode_new_us" in r]
    uplink_row = next((r for r in decode_rows if str(r.get("case", "")).startswith("uplink")), None)
    replay_rates = [v for v in (dig(rp, "replay", "replays", k, "replayed_messages_per_s") for k in ("cloud", "uplink"))
                    if v is not None]
    republish_rates = [v for v in (dig(rp, "republish", "streams", k, "counted_messages_per_s")
                                   for k in ("cloud", "uplink")) if v is not None]

    def lat(rate: int, key: str) -> dict | None:
        x = dig(rt.get(rate, {}), key)
        return None if not x else {"median": x["median"], "p99": x["p99"]}

    return {
        "lockstep_vs_inprocess": (1 / ls["ratio_data_phase_over_in_process"]
                                  if ls.get("ratio_data_phase_over_in_process") else None),
        "lockstep_samples_per_s": ls.get("distributed_samples_per_s"),
        "lockstep_samples_per_s_without_mac": dig(ls, "authentication", "without_mac_samples_per_s"),
        "mac_us_per_message": _mac_cost(w),
        "lockstep_whole_run_x_inprocess": ls.get("ratio_wall_over_in_process"),
        "lockstep_whole_run_x_inprocess_fresh": (ls.get("fresh_interpreters") or {}).get("ratio_wall_over_in_process"),
        "lockstep_bit_identical": ls.get("twin_output_bit_identical"),
        # bench_services' own headline: each rate's scheduled run (the last run of a rate may be another variant)
        "proxy_added_latency_ms": dig(s, "proxy_added_latency_ms") or lat(100, "proxy_path_ms"),
        "proxy_added_latency_ms_1khz": (dig(s, "proxy_added_latency_ms_1khz") or lat(1000, "proxy_path_ms")
                                        or _fidelity_latency(runs)),
        "late_tick_fraction_1khz": dig(s, "late_tick_fraction_1khz"),
        "late_tick_fraction_1khz_unscheduled": dig(s, "late_tick_fraction_1khz_unscheduled"),
        "proxy_added_latency_ms_unscheduled": dig(s, "proxy_added_latency_ms_unscheduled"),
        "proxy_added_latency_ms_at_twin": dig(s, "proxy_added_latency_ms_at_twin"),
        "proxy_added_latency_ms_evaluator_own_receive": dig(s, "proxy_added_latency_ms_evaluator_own_receive"),
        "proxy_added_latency_ms_at_twin_evaluator_own_receive": dig(
            s, "proxy_added_latency_ms_at_twin_evaluator_own_receive"),
        "raw_zenoh_one_way_ms": (None if not pp else {"median": pp["one_way_us"]["median"] / 1e3,
                                                      "p99": pp["one_way_us"]["p99"] / 1e3}),
        "replay_msgs_per_s": max(republish_rates) if republish_rates else None,
        "replay_into_twin_msgs_per_s": max(replay_rates) if replay_rates else None,
        "plain_mcap_read_msgs_per_s": dig(rp, "republish", "plain_reads", "mcap_raw", "messages_per_s"),
        "report_60k_s": dig(rp, "report", "in_process_total_s"),
        "report_60k_command_s": dig(rp, "report", "command_wall_s"),
        "identify_from_60k_s": dig(rp, "report", "identify_in_process_total_s"),
        "fleet_max_n_100hz": dig(runs.get("bench_fleet.py", {}), "fleet_max_n_100hz"),
        "fleet_max_n_100hz_scheduled": dig(runs.get("bench_fleet.py", {}), "fleet_max_n_100hz_scheduled"),
        "fleet_late_fraction_by_n": _fleet_lateness(runs),
        "fleet_soak_rss_mb": _fleet_soak(runs),
        "monte_carlo_runs_per_s": _monte_carlo(runs),
        "plant_us_per_sample": dig(runs.get("bench_plant.py", {}), "plant_us_per_sample"),
        "lockstep_plant_us_per_sample": dig(runs.get("bench_plant.py", {}), "lockstep_plant_us_per_sample"),
        "wire_decode_us": (None if uplink_row is None else {"old": uplink_row["decode_old_us"],
                                                            "new": uplink_row["decode_new_us"]}),
        "run_twin_cpu_us_per_sample": dig(runs.get("bench_link.py", {}), "us_per_sample", "this"),
        "twin_step_p99_us": {a: v["p99_us"] for a, v in (dig(runs.get("bench_twins.py", {}), "twins") or {}).items()},
        "restart": _restart(runs.get("bench_restart.py", {})),
        "fleet_shard": _shard(runs.get("bench_shard.py", {})),
        "soak": _soak(runs.get("bench_soak.py", {})),
        "opcua_edge": _opcua(runs.get("bench_opcua.py", {})),
        "fleet_two_hosts": _hosts(runs.get("bench_hosts.py", {})),
    }


def _hosts(r: dict) -> dict | None:
    """A fleet split over two hosts (bench_hosts: namespaces, a router each) beside one host: the largest N of each
    layout (0: none on time), the raw one-way time across both routers and on one host (median, us), the routers'
    CPU per tick (ms, both, at the largest N run)."""
    if not r or "runs" not in r:
        return None
    split = [x for x in r["runs"] if x.get("layout") == "two hosts" and x.get("process")]
    routers = (sum(dig(split[-1], "process", k, "cpu_ms_per_tick") or 0.0 for k in ("router-a", "router-b"))
               if split else None)
    def max_n(layout: str) -> int | None:  # 0: every size run was late somewhere (None: none run)
        ran = any(x.get("layout") == layout for x in r["runs"])
        return dig(r, "fleet_max_n_100hz", layout) or (0 if ran else None)

    return {"max_n_one_host": max_n("one host"), "max_n_two_hosts": max_n("two hosts"),
            "one_way_us_across_routers": dig(r, "latency", "across_routers", "one_way_median_us"),
            "one_way_us_one_host": dig(r, "latency", "one_host_peers", "one_way_median_us"),
            "routers_cpu_ms_per_tick": routers}


def _opcua(r: dict) -> dict | None:
    """The OPC UA edge beside the native uplink (bench_opcua): latency medians (ms), the edge's samples/s."""
    if not r:
        return None
    return {"native_latency_ms": dig(r, "paced", "native_latency_ms", "median"),
            "edge_latency_ms": dig(r, "paced", "edge_latency_ms", "median"),
            "edge_latency_p99_ms": dig(r, "paced", "edge_latency_ms", "p99"),
            "edge_samples_per_s": dig(r, "burst", "samples_per_s")}


def _mac_cost(w: dict) -> dict | None:
    """bench_wire's message authentication: us to tag and to check one uplink message, and per sample of a lockstep
    batch (one MAC a batch)."""
    rows = {r["case"].split(" ")[0] + (" batch" if "batch" in r["case"] else ""): r for r in (dig(w, "auth") or [])}
    one, batch = rows.get("uplink"), rows.get("uplink batch")
    if one is None or batch is None:
        return None
    return {"tag": one["tag_us"], "check": one["check_us"],
            "per_batch_sample": (batch["tag_us"] + batch["check_us"]) / batch["samples"]}


def _restart(r: dict) -> dict | None:
    """Re-sync per restarted cloud service in a real-time run (bench_restart): twin gap and re-sync (s), proxy
    outage and the twin's re-sync after it (s), the evaluator's gap between log segments (s)."""
    if not r:
        return None
    return {"twin_gap_s": dig(r, "twin", "gap_s"), "twin_resync_s": dig(r, "twin", "resync_true_s"),
            "twin_resync_own_health_s": dig(r, "twin", "resync_own_health_s"),
            "proxy_outage_s": dig(r, "proxy", "outage_s"), "twin_resync_after_outage_s": dig(r, "proxy",
                                                                                             "twin_resync_after_s"),
            "evaluator_segments": dig(r, "evaluator", "segments"), "evaluator_gap_s": dig(r, "evaluator", "gap_s")}


def _shard(r: dict) -> dict | None:
    """A sharded fleet in real time (bench_shard): the hand-over to a newcomer (ms per bucket, median; lossless:
    its first tick right after the owner's last), and after a kill -9 the token's loss (ms after the kill), the
    buckets served again (ms after the loss) and the gap (s), medians."""
    if not r:
        return None
    return {"handover_ms": dig(r, "handover", "ms", "median"), "handover_lossless": dig(r, "handover", "lossless"),
            "handover_duplicates": dig(r, "handover", "duplicates"),
            "token_lost_after_kill_ms": dig(r, "takeover", "token_lost_after_kill_ms", "median"),
            "served_after_loss_ms": dig(r, "takeover", "served_after_loss_ms", "median"),
            "takeover_gap_s": dig(r, "takeover", "gap_s", "median"),
            "hung_token_lost_after_stop_ms": dig(r, "hung", "token_lost_after_stop_ms", "median")}


def _soak(soak: dict) -> dict | None:
    """The realtime soak: RSS start/end/slope per process (MB, MB/min) and the run's counts."""
    if not soak:
        return None
    return {"duration_s": soak.get("duration_s"),
            "rss_mb": {name: {"start": r["start"], "end": r["end"], "slope_mb_per_min": r["slope_mb_per_min"]}
                       for name, r in (soak.get("rss_mb") or {}).items()},
            "counts": soak.get("counts"),
            "exactly_once": {topic: o["ok"] for topic, o in (soak.get("exactly_once") or {}).items()}}


def _fidelity_latency(runs: dict) -> dict | None:
    """The real proxy at 1 kHz beyond its model's delay (proxy_fidelity, paper profile), ms."""
    a = dig(runs.get("proxy_fidelity.py", {}), "profiles", "paper", "added_ms")
    return None if not a else {"median": a["median"], "p99": a["p99"]}


def _monte_carlo(runs: dict) -> dict | None:
    """Runs (seed x grid point x architecture) of the 50 s paper scenario per second, serially and vectorised
    (bench_montecarlo, side by side in one process), and the ratio; in the same run on all cores (a process pool:
    ``pool``, its seconds per 10,000 runs) and on Dask LocalClusters (``dask``: runs/s by workers)."""
    mc = runs.get("bench_montecarlo.py", {})
    serial, vector = dig(mc, "serial", "runs_per_s"), dig(mc, "vectorised", "runs_per_s")
    if serial is None or vector is None:
        return None
    pool = mc.get("pool") or {}
    return {"serial": serial, "vectorised": vector, "ratio": vector / serial, "pool": pool.get("runs_per_s"),
            "pool_workers": pool.get("workers"), "pool_s_per_10000": 1e4 / pool["runs_per_s"] if pool else None,
            "dask": {w: d["runs_per_s"] for w, d in (mc.get("dask") or {}).items()} or None}


def _fleet_lateness(runs: dict) -> dict | None:
    """Per fleet size: the largest late-tick fraction of its processes (bench_fleet; N = 1 is the host's baseline)."""
    rows = dig(runs.get("bench_fleet.py", {}), "runs") or []
    return {f"{r['plants']}{'' if r.get('schedule', 'default') == 'default' else ' ' + r['schedule']}":
            max((r.get("late_fraction") or {"?": None}).values(), key=lambda v: v or 0) for r in rows} or None


def _fleet_soak(runs: dict) -> dict | None:
    """The soak's RSS per process, second (after start-up) and last minute (MB)."""
    rss = dig(runs.get("bench_fleet.py", {}), "soak", "rss")
    if not rss:
        return None
    return {p: {"second_minute": v["second_minute_mb"], "last_minute": v["last_minute_mb"]} for p, v in rss.items()}


def _fmt(v) -> str:
    if v is None:
        return "not measured"
    if isinstance(v, bool):
        return "yes" if v else "NO"
    if isinstance(v, dict):
        return ", ".join(f"{k} {_fmt(x)}" for k, x in v.items())
    return f"{v:,.3g}" if abs(v) < 1000 else f"{v:,.0f}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=HERE / "results.json")
    p.add_argument("--quick", action="store_true", help="shorter runs (a smoke test of the chain)")
    p.add_argument("--only", action="append", default=[], metavar="SCRIPT",
                   help="run only this benchmark (repeatable), e.g. bench_fleet.py")
    args = p.parse_args(argv)
    load_before = os.getloadavg()
    if unknown := [n for n in args.only if n not in SCRIPTS]:
        p.error(f"--only: no benchmark {unknown[0]!r} (one of {', '.join(SCRIPTS)})")
    runs, failed = {}, []

    def save() -> dict:  # after every script: a run cut short keeps what it measured
        head = headline(runs)
        head["load_avg"] = {"before": load_before[0], "after": os.getloadavg()[0]}
        args.out.write_text(json.dumps({"host": host(), "quick": args.quick, "failed": failed, **head,
                                        "runs": runs}, indent=2, default=str) + "\n")
        return head

    for name, (full, quick) in SCRIPTS.items():
        if args.only and name not in args.only:
            continue
        progress(f"{name} ...")
        try:
            runs[name] = run_script(name, quick if args.quick else full)
        except (RuntimeError, ValueError, subprocess.TimeoutExpired) as exc:  # the others still run
            failed.append(name)
            runs[name] = {"error": str(exc)}
            progress(f"{name} FAILED: {str(exc)[-500:]}")
        save()
    head = save()
    rows = [("figure", "value", "its peer in the same run")]
    peers = {
        "lockstep_vs_inprocess": "in-process = 1 (data phase over Zenoh / in process, inverted)",
        "lockstep_samples_per_s": "with the run's MAC on every message; without (--insecure): "
                                  + _fmt(head["lockstep_samples_per_s_without_mac"]) + " (target >= 25,000)",
        "mac_us_per_message": "keyed BLAKE2b-128 (twinsync.wire.auth); the strict decode of an uplink: "
                              + _fmt((head["wire_decode_us"] or {}).get("new")) + " us",
        "lockstep_whole_run_x_inprocess": "whole run over Zenoh (start-up included; median of 3) / in process "
                                          "(target <= 3); each service a fresh interpreter (no fork server): "
                                          + _fmt(head["lockstep_whole_run_x_inprocess_fresh"]),
        "proxy_added_latency_ms": "raw_zenoh_one_way_ms: " + _fmt(head["raw_zenoh_one_way_ms"]),
        "proxy_added_latency_ms_1khz": "raw_zenoh_one_way_ms: " + _fmt(head["raw_zenoh_one_way_ms"]),
        "late_tick_fraction_1khz": "bar < 0.001 each (bench/realtime-1khz.toml, its model identified at 1 kHz, "
                                   "its [realtime]: SCHED_FIFO; time-shared: "
                                   + _fmt(head["late_tick_fraction_1khz_unscheduled"]) + ")",
        "proxy_added_latency_ms_unscheduled": "the same path time-shared (the [realtime] defaults)",
        "proxy_added_latency_ms_at_twin": "the same path to the twin's receipt (--trace; the proxy's consumer on the "
                                          "control path; above: to the evaluator's)",
        "proxy_added_latency_ms_evaluator_own_receive": "the same scheduling, the evaluator's receive threads at its "
                                                        "own priority (70, below the control path's 80)",
        "proxy_added_latency_ms_at_twin_evaluator_own_receive": "... and in that run to the twin's receipt",
        "replay_msgs_per_s": "plain_mcap_read_msgs_per_s: " + _fmt(head["plain_mcap_read_msgs_per_s"]),
        "replay_into_twin_msgs_per_s": "end to end into the twin and evaluator (they set the pace)",
        "report_60k_s": "twinsync report command: " + _fmt(head["report_60k_command_s"]) + " s",
        "identify_from_60k_s": "in process, the read and the fit of the same log",
        "wire_decode_us": "old = the hand-written codec",
        "monte_carlo_runs_per_s": "serial = one run_experiment per point (the scalar core), same runs; pool = all "
                                  "cores (run_points_pool); dask = LocalCluster runs/s by workers",
        "fleet_max_n_100hz": "bar 200; worst late fraction by N (N = 1: the host): "
                             + _fmt(head["fleet_late_fraction_by_n"]),
        "fleet_max_n_100hz_scheduled": "the same sizes with SCHED_FIFO (realtime.priority 80, evaluator 70)",
        "fleet_soak_rss_mb": "per process, second -> last minute of the soak",
        "restart": "kill -9 each cloud service once in a real-time run",
        "fleet_shard": "hand-over to a newcomer vs takeover after a kill -9, one real-time sharded run",
        "soak": "",
        "fleet_two_hosts": "one host beside two (namespaces, a router each, sharing this machine's CPUs), one run",
    }
    soak = head["soak"]
    for key, peer in peers.items():
        if key == "soak" and soak:  # compact: RSS slope per process, beside the counts
            c = soak.get("counts") or {}
            slopes = {n: r["slope_mb_per_min"] for n, r in soak["rss_mb"].items()}
            rows.append(("soak_rss_slope_mb_per_min", _fmt(slopes),
                         f"{soak['duration_s']:g} s; published {c.get('published')}, lost {_fmt(c.get('lost'))}"))
            continue
        v = head[key]
        if isinstance(v, dict) and len(_fmt(v)) > 48:  # long: a row per part, the peer on the first
            for i, (sub, x) in enumerate(v.items()):
                rows.append((f"{key}.{sub}", _fmt(x), peer if i == 0 else ""))
            continue
        rows.append((key, _fmt(v), peer))
    print(table(rows))
    print(f"load average {head['load_avg']['before']:.2f} before, {head['load_avg']['after']:.2f} after; "
          f"{host()['cpus']} CPUs; every figure of every script in {args.out}")
    if failed:
        print(f"bench: failed: {', '.join(failed)} (their errors are in {args.out})", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
