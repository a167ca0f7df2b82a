"""Sharding a fleet over twin processes (twinsync.fleet.shard, services/fleet/shard.py): the buckets and their owners, a
bucket's state handed over bit for bit, the evaluator's record of who served what, bad input, and two real runs
over Zenoh: (a) lockstep, two twin processes from the start and a third joining mid-run -- every bucket's ticks
served exactly once (sequence numbers), every plant's output equal to its unsharded single run; (b) real time, one
of two twin processes killed mid-run -- its buckets served again by the survivor, the gap recorded."""

import json
import uuid

import msgspec
import numpy as np
import pytest

from tests.system import fleet_metrics, one_line_error, twinsync
from twinsync.config import RunConfig
from twinsync.fleet.shard import (
    TwinRows,
    bucket_plants,
    buckets_of,
    load_state,
    newcomer_takes,
    orphans_to,
    owners,
    start_at,
    state_of,
)
from twinsync.fleet.spec import fleet_of_size
from twinsync.monitor.health import SyncMonitor
from twinsync.scoring.result import to_json
from twinsync.twins import TwinContext, make_twin
from twinsync.twins.online import OnlineKalmanFleet
from twinsync.wire.fleet import FleetTwinPart


def test_a_sharded_fleet_file_reads_back_and_its_bad_values_are_refused():
    from twinsync.config import ConfigError
    from twinsync.fleet.spec import DEFAULT_BUCKETS, fleet_from_dict

    f = fleet_of_size(RunConfig(), 5).sharded(8, 2)
    assert fleet_from_dict(RunConfig(), f.to_dict()) == f and f.digest() != fleet_of_size(RunConfig(), 5).digest()
    assert fleet_from_dict(RunConfig(), {"n": 3, "twins": 2}).buckets == DEFAULT_BUCKETS
    for data, needle in (({"n": 3, "buckets": 0}, "fleet.buckets"), ({"n": 3, "twins": 99}, "fleet.twins"),
                         ({"n": 3, "buckets": True}, "fleet.buckets")):
        with pytest.raises(ConfigError, match=needle):
            fleet_from_dict(RunConfig(), data)


def test_buckets_are_balanced_and_owners_move_only_to_a_newcomer_or_from_the_gone():
    ids = [f"plant{i}" for i in range(37)]
    b = buckets_of(ids, 8)
    assert sorted(np.bincount(b, minlength=8)) == [4] * 3 + [5] * 5  # within one plant of each other
    assert buckets_of(list(reversed(ids)), 8) == list(reversed(b))  # by id, not by the fleet's order
    assert [len(p) for p in bucket_plants(ids[:3], 8)].count(0) == 5
    for workers in (["t0"], ["t0", "t1"], ["t0", "t1", "a", "zz"]):
        before = owners(64, workers)
        after = owners(64, [*workers, "new"])
        assert {a for a, z in zip(before, after, strict=True) if a != z} <= set(workers)
        assert {z for a, z in zip(before, after, strict=True) if a != z} == {"new"}
        gone = owners(64, workers[1:]) if len(workers) > 1 else before
        assert all(a == z for a, z in zip(before, gone, strict=True) if a != workers[0])
    serving = {"t0": [0, 1, 2, 3, 4, 5, 6], "t1": [7, 8, 9], "t2": [10, 11]}
    took = newcomer_takes(serving, "new")
    assert len(took) == 12 // 4 and all(b in serving[w] for b, w in took.items())
    left = {w: len(bs) - sum(1 for x in took.values() if x == w) for w, bs in serving.items()}
    assert max(left.values()) - min(left.values()) <= 1 + 1 and left["t0"] <= 4  # from the most loaded first
    orphans = orphans_to({"t0": [0, 1], "t2": [4]}, range(6), ["t0", "t2"])
    assert sorted(orphans) == [2, 3, 5] and orphans == orphans_to({"t0": [0, 1, 2], "t2": [4]}, range(6),
                                                                   ["t2", "t0"]) | {2: orphans[2]}


def _cores(model, n=3, seed=4):
    cfgs = fleet_of_size(RunConfig(seed=seed), n).configs()
    ctxs = [TwinContext.of_run(c, model) for c in cfgs]

    def one():
        return OnlineKalmanFleet([make_twin("kalman", c) for c in ctxs], [SyncMonitor.of_context(c) for c in ctxs])

    return one


def test_a_buckets_state_handed_over_continues_bit_for_bit(model_seed0):
    """Core A runs 60 ticks of lossy, delayed packets; B takes A's state after tick 29 (through JSON, as on the
    wire) and continues: every output of B equals A's, to the bit. Plant 2's packets come a tick early (a twin
    behind the wall clock): its sample 30, taken before tick 29, waits in A's monitor and goes with the state."""
    one = _cores(model_seed0)
    a, b = one(), one()
    rng = np.random.default_rng(1)
    packets = [(k, i, float(rng.uniform(-0.3, 0.3)), float(rng.uniform(0.1, 0.9)))
               for k in range(60) for i in range(3) if rng.random() > 0.3 or i == 2]  # (plant 2: none lost)
    due = {}
    for p in packets:
        due.setdefault(p[0] + (4 if p[1] < 2 else -1), []).append(p)  # delivered 4 ticks later (plant 2: early)
    outs = []
    for k in range(60):
        for core in (a, b) if k >= 30 else (a,):
            for pk, i, u, y in due.get(k, []):
                core.receive(i, pk, u, y)
        ta = a.tick(k)
        if k == 29:
            wire = msgspec.json.decode(msgspec.json.encode(state_of(a, k)))
            assert load_state(b, wire) == 29
        if k >= 30:
            tb = b.tick(k)
            outs.append(ta.alarm.any())
            for name in ("y", "newest", "health", "sync_est", "alarm"):
                assert np.array_equal(getattr(ta, name), getattr(tb, name), equal_nan=True), (k, name)
    assert len(outs) == 30
    with pytest.raises(ValueError, match="not a bucket state"):
        load_state(one(), {**state_of(a, 59), "st": [[0.0]] * 6})
    with pytest.raises(ValueError, match="not a bucket state"):
        load_state(one(), {**state_of(a, 59), "m_next_k": 3})
    bad = state_of(a, 59)
    bad["m_head"] = [10**6] * 3
    with pytest.raises(ValueError, match="ring indices"):
        load_state(one(), bad)
    fresh = one()
    start_at(fresh, 40)  # a takeover without state: the prior, from tick 40
    assert fresh.tick(40).newest.tolist() == [-1, -1, -1]


def _part(b, k, worker, plants, y=0.1):
    m = len(plants)
    return FleetTwinPart("kalman", worker, b if isinstance(b, tuple) else (b,), k, k * 0.01, k, tuple(plants),
                         (y,) * m, (k,) * m, (None,) * m, (None,) * m, (False,) * m)


def test_the_evaluators_rows_record_who_served_what_the_gaps_and_duplicates():
    from twinsync.wire.fleet import decode, encode
    from twinsync.wire.messages import WireError

    with pytest.raises(WireError, match="columns do not match"):
        decode(encode(msgspec.structs.replace(_part(0, 0, "t0", [0]), plant=(0, 1))), FleetTwinPart, 3)
    with pytest.raises(WireError, match="worker"):
        decode(encode(_part(0, 0, "w" * 65, [0])), FleetTwinPart, 3)
    from twinsync.wire.fleet import FleetCloud, stage_of

    assert stage_of("twin/t0") == (FleetTwinPart, "t0") and stage_of("cloud/3") == (FleetCloud, 3)
    assert stage_of("twin/t0/1") == (None, None) and stage_of("cloud/x") == (None, None)
    ids = ["a", "b", "c"]
    rows = TwinRows(ids, 2, n=6)
    p0, p1 = rows.plants
    assert rows.check(_part(0, 0, "t0", p1)) is not None and rows.check(_part(0, 6, "t0", p0)) is not None
    assert "absurd" in rows.check(msgspec.structs.replace(_part(0, 0, "t0", p0), y=(1e300,) * len(p0)))
    assert rows.check(_part((1, 0), 0, "t0", p1 + p0)) is not None  # a worker's buckets: in increasing order
    for k in range(6):
        assert rows.take(_part(0, k, "t0" if k < 3 else "j0", p0), 0.0) == (None, [])
    got = [rows.take(_part(1, k, "t1", p1), 0.0)[0] for k in (0, 1, 4, 5)]
    assert [g.k for g in got] == [0, 1, 4, 5] and got[0].latest_k == [0, 0, 0]
    assert rows.take(_part(1, 1, "t0", p1), 0.0) == (None, [1])  # a tick served twice: refused
    summary, per = rows.summary(ids)
    assert summary["per_bucket"]["0"]["served"] == [["t0", 0, 2], ["j0", 3, 5]]
    assert summary["per_bucket"]["1"]["gaps"] == [[2, 3]] and summary["missing_bucket_ticks"] == 2
    assert summary["duplicates"] == 1 and summary["workers"] == ["j0", "t0", "t1"]
    assert per[ids[p1[0]]]["served"] == [["t1", 0, 1], ["t1", 4, 5]]


def test_a_workers_part_of_several_buckets_fills_their_plants_and_refuses_only_a_duplicate_bucket():
    from twinsync.wire.fleet import encode

    ids = [f"p{i}" for i in range(7)]
    rows = TwinRows(ids, 3, n=4)
    p0, p1, p2 = rows.plants
    both = _part((0, 2), 0, "t0", p0 + p2, y=0.25)
    assert rows.check(both) is None and rows.check(_part((0, 2), 0, "t0", p2 + p0)) is not None
    assert rows.take(both, 0.0) == (None, [])
    row, dups = rows.take(_part(1, 0, "t1", p1, y=0.5), 0.0)
    assert dups == [] and row.y == [0.5 if i in p1 else 0.25 for i in range(7)]
    assert all(h != h for h in row.health) and encode(row).count(b"null") == 14  # null: NaN, logged as null
    row, dups = rows.take(_part((0, 1), 1, "j0", p0 + p1, y=0.75), 0.0)  # bucket 0 first ...
    assert (row, dups) == (None, [])
    row, dups = rows.take(_part((0, 2), 1, "t0", p0 + p2, y=0.125), 0.0)  # ... then again: only bucket 2 taken
    assert dups == [0] and row.y == [0.125 if i in p2 else 0.75 for i in range(7)]
    summary, _ = rows.summary(ids)
    assert summary["duplicates"] == 1 and summary["per_bucket"]["0"]["served"] == [["t0", 0, 0], ["j0", 1, 1]]


@pytest.mark.parametrize("args, needle", [
    (("--fleet", "4", "--twins", "0"), "fleet.twins: must be a whole number from 1 to 64"),
    (("--fleet", "4", "--buckets", "0"), "fleet.buckets"),
    (("--twins", "2"), "give --fleet"),
    (("--fleet", "4", "--twins", "2", "--set", "twin.arch=pid-tracking"), "vectorised twin core"),
])
def test_bad_sharding_exits_2_with_one_line(args, needle):
    one_line_error(twinsync("up", "--clock", "lockstep", *args), needle)


def _run(tmp_path, model_file, fleet, *, join=(), extra=None, kill=None):
    from twinsync.services.cli.commands.fleet import fleet_commands, log_summary
    from twinsync.services.runtime.launcher import Launcher

    log = tmp_path / "fleet.mcap"
    cmds = fleet_commands(fleet=fleet, folder=tmp_path, model=model_file, log=log, ready_timeout=20,
                          join_after=tuple(None for _ in join), stall_timeout=3)
    for j, flags in enumerate(join):
        cmds[f"twin-j{j}"] += flags
    for name, flags in (extra or {}).items():
        cmds[name] += flags
    launcher = Launcher(colour=False)
    plant = cmds.pop("plant")
    for name, argv in cmds.items():
        launcher.start(name, argv)
    if join:  # the plant once the newcomer has subscribed (a run over before it did would be no test of it)
        import time

        deadline = time.monotonic() + 60
        while not any("joining" in ln for ln in launcher.children["twin-j0"].lines) and time.monotonic() < deadline:
            time.sleep(0.05)
    launcher.start("plant", plant)
    return launcher, log, log_summary


def test_two_twin_processes_and_one_joining_mid_run_serve_every_tick_once_as_the_unsharded_run(
        tmp_path, model_file, model_seed0):
    from twinsync.logs.mcap_log import read_log
    from twinsync.studies.experiment import run_experiment

    base = RunConfig(seed=3, clock="lockstep", namespace=f"t{uuid.uuid4().hex[:10]}").with_overrides(
        {"scenario.duration_s": 3.0})
    fleet = fleet_of_size(base, 16).sharded(16, 2)  # a plant per bucket
    n = base.n_samples
    launcher, log, log_summary = _run(tmp_path, model_file, fleet, join=[["--join-from", str(n // 2)]])
    refs = [run_experiment(cfg, model_seed0, ("kalman",)) for cfg in fleet.configs()]  # while the fleet runs
    codes = launcher.wait(120)
    assert set(codes.values()) == {0}, (codes, "".join(launcher.children["evaluator"].lines)[-2000:])
    result = log_summary(log)
    shard = result["shard"]
    assert result["fleet"]["complete"] and shard["duplicates"] == 0, shard
    assert shard["missing_bucket_ticks"] == 0, shard
    parts: dict[int, list[tuple[int, str]]] = {}
    for _, _, m in read_log(log).messages("/fleet/twin_part"):
        for b in m["buckets"]:
            parts.setdefault(b, []).append((m["k"], m["worker"]))

    assert set(parts) == set(range(16))
    for b, got in parts.items():  # sequence numbers: every tick of every bucket exactly once
        assert sorted(k for k, _ in got) == list(range(n)), b
    taken = {b for b, rec in shard["per_bucket"].items() if rec["served"][-1][0] == "j0"}
    assert 0 < len(taken) < len(parts), shard["per_bucket"]  # the newcomer took some buckets, not all
    for b in taken:  # ... from their owner at a tick mid-run
        (w0, first0, last0), (w1, first1, last1) = shard["per_bucket"][b]["served"]
        assert w0 in ("t0", "t1") and (first0, last1) == (0, n - 1) and first1 == last0 + 1 and last0 >= n // 2 - 1
    assert {r["served"][0][0] for r in shard["per_bucket"].values()} == {"t0", "t1"}  # both from the start
    twin = sorted((m["k"], m) for _, _, m in read_log(log).messages("/fleet/twin"))
    assert [k for k, _ in twin] == list(range(n))
    for i, (cfg, ref) in enumerate(zip(fleet.configs(), refs, strict=True)):
        assert np.array_equal(np.array([m["y"][i] for _, m in twin]), ref.runs["kalman"].y_twin), cfg.plant_id
        assert np.array_equal(np.array([m["alarm"][i] for _, m in twin]), ref.runs["kalman"].alarm)
        assert result["plants"][cfg.plant_id]["architectures"] == fleet_metrics(to_json(ref.metrics)), cfg.plant_id
    from twinsync.fleet.report import fleet_log_result

    # `twinsync report`: the log streamed again, the shard record kept
    assert to_json(fleet_log_result(str(log))) == result


def test_a_killed_twin_process_hands_its_buckets_to_the_survivor_and_the_gap_is_recorded(tmp_path, model_file):
    import time

    base = RunConfig(seed=5, clock="realtime", namespace=f"t{uuid.uuid4().hex[:10]}").with_overrides(
        {"scenario.duration_s": 3.0})
    fleet = fleet_of_size(base, 6).sharded(6, 2)
    launcher, log, log_summary = _run(tmp_path, model_file, fleet, extra={"twin-t1": ["--die-at", "100"]})
    deadline, killed = time.monotonic() + 120, None
    while launcher.children["evaluator"].proc.poll() is None and time.monotonic() < deadline:
        if "twin-t1" in launcher.children and launcher.children["twin-t1"].proc.poll() is not None:
            killed = launcher.children.pop("twin-t1")  # (the launcher would stop the rest on a failure)
        time.sleep(0.1)
    codes = launcher.wait(60)
    assert killed is not None and killed.proc.returncode == -9, codes
    took = [ln for ln in launcher.children["twin-t0"].lines if "took over bucket" in ln]
    print("".join(took))  # how soon after the token's loss each bucket was served again
    shard = log_summary(log)["shard"]
    assert codes["evaluator"] == (3 if shard["missing_bucket_ticks"] else 0), codes  # a gap: the run incomplete
    gone = {b for b, rec in shard["per_bucket"].items() if rec["served"][0][0] == "t1"}
    assert gone and len(took) == len(gone)
    for b in gone:
        rec = shard["per_bucket"][b]
        (w0, _, last0), (w1, first1, last1) = rec["served"]
        assert (w0, w1) == ("t1", "t0") and last0 >= 99 and last1 == base.n_samples - 1
        assert rec["gaps"] == ([[last0 + 1, first1 - 1]] if first1 > last0 + 1 else [])
    from twinsync.logs.mcap_log import read_log

    parts: dict[tuple[str, int], list] = {}
    for _, _, m in read_log(log).messages("/fleet/twin_part"):
        parts.setdefault((m["worker"], m["k"]), []).append(m["buckets"])
    assert all(len(p) == 1 for p in parts.values())  # in real time: one part per worker and tick, all its buckets
    assert {tuple(parts["t0", 1][0]), tuple(parts["t1", 1][0])} == {tuple(sorted(int(b) for b, r in shard[
        "per_bucket"].items() if r["served"][0][0] == w)) for w in ("t0", "t1")}
    assert shard["duplicates"] == 0 and json.dumps(shard), (shard, "".join(
        ln for ln in launcher.children["evaluator"].lines if "duplicate" in ln)[:3000])
