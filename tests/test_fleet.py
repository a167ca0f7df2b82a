"""Fleets (twinsync.fleet.spec, the fleet services): the fleet's definition and its bad input, the fleet cores'
refusals, the fleet wire's, and one fleet of 20 in lockstep over Zenoh, bit-identical per plant to 20 single
in-process runs. The fleet forms of the plant loop, the link and the twin against their scalar forms:
tests/test_forms.py."""

import re
from dataclasses import replace

import msgspec
import numpy as np
import pytest

from tests.system import fleet_metrics, one_line_error, twinsync
from twinsync.config import ConfigError, RunConfig
from twinsync.fleet.spec import Fleet, fleet_from_dict, fleet_of_size
from twinsync.scoring.result import Spread, to_json
from twinsync.studies.experiment import run_experiment
from twinsync.wire.fleet import FleetCloud, FleetTruth, FleetUplink, decode, encode
from twinsync.wire.messages import Delivered, WireError


def test_a_fleet_of_n_is_n_plants_with_their_own_ids_and_seeds():
    f = fleet_of_size(RunConfig(seed=7), 3)
    assert f.ids == ("p0", "p1", "p2")
    assert [(c.plant_id, c.seed) for c in f.configs()] == [("p0", 7), ("p1", 8), ("p2", 9)]
    g = fleet_from_dict(RunConfig(), {"plants": [{"id": "a", "seed": 4}, {"id": "b", "set": {"network.loss": 0.2}}]})
    assert [(c.plant_id, c.seed, c.network.loss) for c in g.configs()] == [("a", 4, 0.025), ("b", 1, 0.2)]
    assert fleet_from_dict(RunConfig(), g.to_dict()) == g  # the fleet file written out reads back the same


@pytest.mark.parametrize("data, needle", [
    ({"n": 0}, "must be a whole number >= 1"),
    ({"plants": []}, "1 to"),
    ({"plants": [{"id": "a"}, {"id": "a"}]}, "duplicate plant id 'a'"),
    ({"plants": [{"id": "a/b"}]}, "invalid plant id"),
    ({"plants": [{"id": "a", "colour": 1}]}, "plants[0].colour: unknown key"),
    ({"plants": [{"id": "a"}, {"id": "b", "set": {"plant.Ts": 0.02}}]}, "a fleet is stepped together"),
    ({"plants": [{"id": "a", "set": {"twin.arch": "pid-tracking"}}, {"id": "b"}]}, "one twin process"),
    ({"n": 2, "plants": []}, "one of n or plants"),
])
def test_a_bad_fleet_is_refused_naming_the_key(data, needle):
    with pytest.raises(ConfigError, match=None) as e:
        fleet_from_dict(RunConfig(), data)
    assert needle in str(e.value)


def test_bad_fleets_on_the_command_line_exit_2_with_one_line(tmp_path):
    one_line_error(twinsync("up", "--fleet", "0", "--clock", "lockstep"), "--fleet", ">= 1")
    f = tmp_path / "fleet.toml"
    f.write_text('plants = [{id = "a"}, {id = "b"}, {id = "a"}]\n')
    one_line_error(twinsync("up", "--fleet", str(f), "--clock", "lockstep"), "duplicate plant id 'a'", str(f))
    one_line_error(twinsync("up", "--fleet", "5000", "--clock", "realtime"), "fleet of 5000 plants", "--force")


def test_the_fleet_a_host_can_serve_is_estimated_from_per_plant_costs():
    rt = RunConfig().with_overrides({"clock": "realtime"})
    assert fleet_of_size(rt, 50).capacity(2) is None
    assert fleet_of_size(rt, 1000).capacity(2)[0] is False  # served, late ticks to be expected
    cannot, why = fleet_of_size(rt, 3000).capacity(2)
    assert cannot and "3000 plants at 100 Hz" in why and "evaluator" in why
    assert fleet_of_size(rt, 3000).capacity(64)[0]  # the evaluator alone needs more than a tick
    assert fleet_of_size(rt.with_overrides({"clock": "lockstep"}), 3000).capacity(2) is None


@pytest.mark.parametrize(("b", "width"), [(7, 3), (3, 7), (1, 1), (0, 4)])
def test_chunked_draws_are_each_generators_stream_and_no_read_draws_a_whole_chunk(b, width):
    from twinsync.draws import ChunkedDraws

    counts = []

    def draw(g, n):
        counts.append(n)
        return g.standard_normal(n)

    draws = ChunkedDraws([np.random.default_rng(s) for s in range(b)], width, draw)
    got = np.stack([draws.next() for _ in range(5 * width + 2)], axis=1) if b else None
    for i in range(b):  # each instance's values: its generator's stream, drawn one at a time
        ref = np.random.default_rng(i)
        assert got[i].tolist() == [float(ref.standard_normal()) for _ in range(5 * width + 2)]
    assert set(counts) <= {width}  # whole chunks only
    per_read = []  # after the first chunk: how many instances a read draws ahead
    draws = ChunkedDraws([np.random.default_rng(s) for s in range(b)], width, draw)
    draws.next()
    for _ in range(3 * width):
        counts.clear()
        draws.next()
        per_read.append(len(counts))
    assert max(per_read, default=0) <= -(-b // width)  # never a whole chunk of every instance at once (b > 1)


def test_the_fleet_wire_refuses_what_is_not_this_fleets():
    m = FleetUplink(3, 0.03, 5, (0.1, 0.2), (0.3, 0.4))
    assert decode(encode(m), FleetUplink, 2) == m
    with pytest.raises(WireError, match="column u has 2 entries, not 3"):
        decode(encode(m), FleetUplink, 3)
    with pytest.raises(WireError, match="bad fleet_uplink"):
        decode(b'{"type":"fleet_uplink","k":3,"t":0.03,"sent_ns":5,"u":[NaN],"y":[1.0]}', FleetUplink, 1)
    with pytest.raises(WireError, match="bad fleet_truth"):
        decode(encode(m), FleetTruth, 2)  # another stage's message
    cloud = FleetCloud.of(1, (0, 1), (1, 1), (0.01, 0.01), (0.0, 0.1), (0.2, 0.3), (1, 1), (2, 2), (7, None))
    got = decode(encode(cloud), FleetCloud, 2)
    assert got == cloud and got.packets()[0] == Delivered(1, 0.01, 0.0, 0.2, 1, 2, 7)
    assert got.arrays().y.tolist() == [0.2, 0.3] and got.arrays().k.dtype == np.int64
    with pytest.raises(WireError, match="beyond the fleet"):
        decode(encode(msgspec.structs.replace(cloud, plant=(0, 5))), FleetCloud, 2)
    for col in FleetCloud.PACKET_COLUMNS:  # every column as long as the others
        with pytest.raises(WireError, match="unequal length"):
            decode(encode(msgspec.structs.replace(cloud, **{col: getattr(cloud, col)[:1]})), FleetCloud, 2)
    with pytest.raises(WireError, match="bad fleet_cloud"):  # beyond int64: refused at the wire
        decode(encode(cloud).replace(b'"k":[1,', b'"k":[9223372036854775808,'), FleetCloud, 2)


def _hostile_fleet_puts(n: int) -> list[tuple[str, bytes]]:
    """(stage, payload) of well-formed fleet messages each consumer refuses whatever the state of the run: a column
    with 1e300, an index far in the future, a lockstep cloud frame without its tick, junk."""
    from twinsync.wire.fleet import FleetLink, FleetTwin

    z, f = (0.0,) * n, (False,) * n
    huge = (0.0,) * 3 + (1e300,) + (0.0,) * (n - 4)
    far = 10**12
    msgs = [("uplink", FleetUplink(0, 0.0, 1, huge, z)), ("uplink", FleetUplink(far, far * 0.01, 1, z, z)),
            ("truth", FleetTruth(1, 0.01, huge, z, z, z, z, f)),
            ("truth", FleetTruth(far, far * 0.01, z, z, z, z, z, f)),
            ("twin", FleetTwin("kalman", 2, 0.02, 1, huge, (0,) * n, (None,) * n, (None,) * n, f)),
            ("link", FleetLink(far, far * 0.01, 1, f, z, (None,) * n, (None,) * n, (1,) * n, (0,) * n)),
            ("cloud", FleetCloud.of(None, (3,), (5,), (0.05,), (0.0,), (0.2,), (1,), (1,))),
            *(("cloud", FleetCloud.of(k, (3,), (k,), (k * 0.01,), (0.0,), (1e300,), (1,), (1,)))
              for k in range(0, 500, 50))]
    return [(stage, encode(m)) for stage, m in msgs] + [(s, b"{}") for s in ("uplink", "truth", "cloud", "twin")]


def test_a_fleet_of_20_in_lockstep_is_bit_identical_per_plant_to_20_single_runs(tmp_path, model_file, model_seed0):
    """A fleet of 20 in lockstep, with hostile fleet messages put on every stage meanwhile (each refused and counted;
    the run goes on), is 20 single runs: per plant, every output and metric exactly."""
    import argparse
    import base64
    import json
    import subprocess
    import sys
    import uuid

    from twinsync.fleet.report import format_fleet
    from twinsync.logs.mcap_log import read_log
    from twinsync.services.cli.args import UsageError
    from twinsync.services.cli.commands import report as cmd_report
    from twinsync.services.cli.commands.fleet import FLEET_SERVICES, fleet_commands, log_summary
    from twinsync.services.runtime.launcher import Launcher, mesh_flags

    base = RunConfig(seed=3, clock="lockstep", namespace=f"t{uuid.uuid4().hex[:10]}").with_overrides(
        {"scenario.duration_s": 5.0})
    fleet = fleet_of_size(base, 20)
    plants = list(fleet.plants)
    plants[4] = replace(plants[4], overrides=(("network.loss", 0.3),))  # a plant with its own link
    plants[7] = replace(plants[7], overrides=(("plant.servo_tau", 0.02),))  # and one on the scalar plant loop
    fleet = Fleet(base, tuple(plants))
    log = tmp_path / "fleet.mcap"
    launcher = Launcher(colour=False)
    mesh = mesh_flags(list(FLEET_SERVICES) + ["injector", "insider"])
    commands = fleet_commands(fleet=fleet, folder=tmp_path, model=model_file, log=log, mesh=mesh, ready_timeout=20)
    for name, argv in commands.items():
        launcher.start(name, argv)
    puts = tmp_path / "puts.json"  # hostile fleet messages, put again and again while the fleet runs
    plant_key = f"{base.namespace}/p5/uplink"  # and on a plant's own key (a pair's: no fleet service sends there)
    on_plant = [[plant_key, base64.b64encode(b"{}").decode()]]
    puts.write_text(json.dumps([[f"{base.namespace}/fleet/{stage}", base64.b64encode(p).decode()]
                                for stage, p in _hostile_fleet_puts(20)] + on_plant))
    (tmp_path / "plant-key.json").write_text(json.dumps(on_plant))
    secret = commands["evaluator"][commands["evaluator"].index("--secret") + 1]
    injectors = [subprocess.Popen([sys.executable, "-m", "tests.inject", str(file), mesh[who][1], *mesh[who][3::2],
                                   *more], stdout=subprocess.PIPE, text=True)
                 for who, file, more in (("injector", puts, []),
                                         ("insider", tmp_path / "plant-key.json", ["--secret", secret]))]
    try:
        refs = [run_experiment(cfg, model_seed0, ("kalman",)) for cfg in fleet.configs()]  # while the fleet runs
        codes = launcher.wait(120)
    finally:
        for injector in injectors:
            injector.terminate()
        injected = [int(injector.communicate(timeout=30)[0].split()[-1]) for injector in injectors]
    out = {name: "".join(c.lines) for name, c in launcher.children.items()}
    assert set(codes.values()) == {0}, (codes, out["evaluator"][-2000:])
    assert min(injected) > 0 and not any("Traceback" in o for o in out.values())
    for name in ("proxy", "twin", "evaluator"):  # each refused (and counted) the hostile messages it takes
        assert "dropped bad message" in out[name], name
    plant_lines = [ln for ln in out["evaluator"].splitlines() if f"on {plant_key}:" in ln]
    assert any("not the run's MAC" in ln for ln in plant_lines), out["evaluator"][-2000:]  # counted: bad-mac
    assert any("a plant's own key in a fleet run" in ln for ln in plant_lines)  # the insider's: plant-key
    result = log_summary(log)
    assert result["fleet"]["complete"] and result["fleet"]["samples"]["truth"] == 20 * base.n_samples
    assert result["fleet"]["bad_messages"] > 0
    run = read_log(log)
    twin = sorted((m["k"], m) for _, _, m in run.messages("/fleet/twin"))
    truth = sorted((m["k"], m) for _, _, m in run.messages("/fleet/truth"))
    assert [k for k, _ in twin] == list(range(base.n_samples))
    for i, (cfg, ref) in enumerate(zip(fleet.configs(), refs, strict=True)):
        assert np.array_equal(np.array([m["y"][i] for _, m in twin]), ref.runs["kalman"].y_twin), cfg.plant_id
        assert np.array_equal(np.array([m["alarm"][i] for _, m in twin]), ref.runs["kalman"].alarm)
        assert np.array_equal(np.array([m["r"][i] for _, m in truth]), ref.trace.r)
        got = result["plants"][cfg.plant_id]
        assert got["architectures"] == fleet_metrics(to_json(ref.metrics)), cfg.plant_id  # every metric, exactly
        assert got["packets_lost"] == int(ref.runs["kalman"].lost.sum())
    assert result["plants"]["p4"]["packets_lost"] > 3 * result["plants"]["p3"]["packets_lost"]
    r = twinsync("report", str(log), "--json")  # the log streamed through the evaluator's core: its result
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout) == result
    table = format_fleet(result, per_plant=True)
    assert "fleet of 20 plants" in table and all(f"  {c.plant_id} " in table for c in fleet.configs())
    assert "plants by mean|e| (the 5 worst of 20): p" in table and "worst p" not in table  # one label, once
    assert re.search(r"mean_abs_error_true +mean 0\.\d{4} m  min 0\.\d{4} m  max 0\.\d{4} m", table), table
    one_line_error(twinsync("replay", str(log)), "a fleet log cannot be replayed (yet)")
    with pytest.raises(UsageError, match="a fleet log is reported on its own"):
        cmd_report.run(argparse.Namespace(logs=[log, log], json=False, plot=None))


def test_the_vectorised_fleet_link_takes_one_delay_and_every_tick_in_order():
    """Its fates are each plant's ProxyNode's (tests/test_forms.py); it covers one delay for all, and in lockstep a
    tick other than the next is refused."""
    from twinsync.fastpath import fast_paths
    from twinsync.nodes import LockstepClock
    from twinsync.nodes import fleet_proxy_node as fpn

    cfgs = fleet_of_size(RunConfig(seed=5).with_overrides({"network.loss": 0.2}), 2).configs()
    assert fast_paths(cfgs).link is None and fast_paths(
        [cfgs[0], cfgs[1].with_overrides({"network.delay_s": 0.05})]).link == "links of different delays"
    fleet = fpn.FleetLinkNode(cfgs, LockstepClock(cfgs[0].plant.Ts))
    u, y = np.zeros(2), np.full(2, 0.2)
    for k in range(30):
        fleet.on_uplink(k, k * 0.01, u, y, 1000 + k, k)
    assert fleet.on_uplink(3, 0.03, u, y, 0, 3) == fpn.Rejected("uplink tick k=3 out of order (expected 30)")
    assert fleet.on_uplink(40, 0.4, u, y, 0, 40) == fpn.Rejected(  # lockstep: every tick comes, in order
        "uplink tick k=40 out of order (expected 30)")


def test_a_realtime_fleet_link_goes_on_past_ticks_that_never_came_with_the_fates_of_the_whole_run():
    """Real time: ticks lost before the proxy (never sent to it) are skipped, and the later ticks' fates are those
    of a link that saw every tick; a tick the plant cannot have sent yet (by the wall clock) is refused."""
    from twinsync.nodes import RealtimeClock
    from twinsync.nodes import fleet_proxy_node as fpn

    cfgs = fleet_of_size(RunConfig(seed=3).with_overrides({"network.loss": 0.3}), 5).configs()
    Ts_ns = round(cfgs[0].plant.Ts * 1e9)
    every, gappy = (fpn.FleetLinkNode(cfgs, RealtimeClock(0, cfgs[0].plant.Ts)) for _ in range(2))
    u, y = np.zeros(5), np.full(5, 0.2)
    missing = set(range(40, 58)) | {300}
    for k in range(400):
        now = k * Ts_ns + 1000  # each tick arrives just after its sample instant
        f = every.on_uplink(k, k * 0.01, u, y, now, now)
        if k not in missing:
            g = gappy.on_uplink(k, k * 0.01, u, y, now, now)
            assert g.lost.tolist() == f.lost.tolist() and g.due == f.due, k
    assert gappy.missed == len(missing) and gappy.newest == every.newest == 399
    far = 399 + 50  # 50 samples ahead of the wall clock: hostile or confused, never taken
    assert gappy.on_uplink(far, far * 0.01, u, y, 0, 400 * Ts_ns) == fpn.Rejected(
        f"uplink tick k={far} out of order (expected 400)")


def test_a_frame_taken_at_once_is_its_packets_one_by_one_duplicates_and_past_ones_refused(model_seed0):
    """receive_frame on frames with a plant twice, a duplicate and a past packet (a hand-over's replay) is receive
    packet by packet: the same refusals, newest samples and outputs, exactly."""
    from twinsync.monitor.health import SyncMonitor
    from twinsync.twins import TwinContext, make_twin
    from twinsync.twins.online import OnlineKalmanFleet

    ctxs = [TwinContext.of_run(c, model_seed0) for c in fleet_of_size(RunConfig(seed=1), 3).configs()]
    a, b = ({"twins": [make_twin("kalman", c) for c in ctxs], "monitors": [SyncMonitor.of_context(c) for c in ctxs]}
            for _ in range(2))
    at_once, one_by_one = OnlineKalmanFleet(**a), OnlineKalmanFleet(**b)
    frames = {0: [(0, 0), (1, 0)], 1: [(0, 1), (2, 0), (2, 1), (0, 1)], 2: [(1, 2), (1, 1), (0, 2), (2, 2)],
              3: [(2, 1), (1, 3), (0, 3), (1, 3)]}
    for k in range(6):
        pk = frames.get(k, [])
        pl, kk = np.array([p for p, _ in pk], np.int64), np.array([s for _, s in pk], np.int64)
        y = 0.4 + 0.01 * kk + 0.001 * pl
        at_once.receive_frame(pl, kk, np.zeros(len(pk)), y)
        for i, s, yy in zip(pl.tolist(), kk.tolist(), y.tolist(), strict=True):
            one_by_one.receive(i, s, 0.0, yy)
        x, r = at_once.tick(k), one_by_one.tick(k)
        assert x.y.tolist() == r.y.tolist() and x.newest.tolist() == r.newest.tolist(), k
        np.testing.assert_array_equal(x.health, r.health)
        np.testing.assert_array_equal(x.sync_est, r.sync_est)
    assert at_once.refused == one_by_one.refused == 4


def test_the_fleet_tally_refuses_what_is_not_part_of_the_run_and_scores_per_plant():
    import msgspec

    from twinsync.nodes.fleet_tally import FleetTally
    from twinsync.wire.fleet import FleetTwin

    tally = FleetTally(2, 0.01, "lockstep", now=0.0)
    truth = FleetTruth(0, 0.0, (0.1, 0.2), (0.0, 0.0), (0.0, 0.0), (0.1, 0.2), (0.25, 0.25), (False, False))
    assert "before the start" in tally.check(truth)
    tally.start({"n": 3, "t0_ns": 0, "Ts": 0.01}, now=0.0)
    assert tally.check(truth) is None and tally.record(truth, 0.0, 0) is None
    assert "duplicate FleetTruth" in tally.check(truth)
    assert "outside the run" in tally.check(msgspec.structs.replace(truth, k=3))
    assert "absurd position" in tally.check(msgspec.structs.replace(truth, k=1, r=(0.1, 1e300)))
    twin = FleetTwin("kalman", 0, 0.0, 0, (0.05, 0.25), (0, 0), (None, None), (None, None), (False, True))
    err = tally.record(twin, 0.0, 0)
    assert err.e_true == [0.1 - 0.05, 0.2 - 0.25]
    late = FleetTwin("kalman", 1, 0.01, 0, (0.0, 0.0), (0, 0), (None, None), (None, None), (False, False))
    assert tally.record(late, 0.0, 0) is None  # a twin tick before its truth (real time: a late plant tick)
    assert tally.record(msgspec.structs.replace(truth, k=1), 0.0, 0).e_true == [0.1, 0.2]
    assert tally.ticks["truth"] == tally.ticks["twin"] == 2
    per, fleet = tally.scores(fleet_of_size(RunConfig(), 2).configs(), None)
    from twinsync.scoring.metrics import score

    one = np.array
    assert per["p1"]["architectures"]["kalman"] == score(one([0.0, 0.01]), one([0.2, 0.2]), one([0.2, 0.2]),
                                                         one([0.25, 0.0]), None, one([True, False]))
    means = [per[p]["architectures"]["kalman"]["mean_abs_error_true"] for p in ("p0", "p1")]
    assert fleet["mean_abs_error_true"] == Spread(mean=float(np.mean(means)), min=min(means), max=max(means),
                                                  plants=2)


def test_the_fleet_cores_refuse_a_hostile_column_whole_and_change_nothing(model_seed0):
    """A fleet tick with one plant's column beyond the limits, a sample far in the future or past, a duplicate: the
    fleet proxy's check and the online twin core refuse it whole (a reason code, the plant named), and the twins'
    outputs afterwards are a clean core's."""
    from twinsync.limits import Limits
    from twinsync.monitor.health import SyncMonitor
    from twinsync.twins import TwinContext, make_twin
    from twinsync.twins.online import OnlineKalmanFleet

    cfgs = fleet_of_size(RunConfig(seed=4), 3).configs()
    lim = Limits.widest(cfgs)
    assert lim.columns(2, 0.02, [0.1, 0.0, 0.2], [0.3, 0.4, 0.5]) is None
    assert lim.columns(2, 0.02, [0.1, 1e300, 0.2], [0.3, 0.4, 0.5]).code == "out-of-range"
    assert "y[2]" in lim.columns(2, 0.02, [0.1, 0.0, 0.2], [0.3, 0.4, -1e300])
    assert lim.columns(2, 7.0, [0.1, 0.0, 0.2], [0.3, 0.4, 0.5]).code == "bad-time"
    ctxs = [TwinContext.of_run(c, model_seed0) for c in cfgs]

    def core():
        return OnlineKalmanFleet([make_twin("kalman", c) for c in ctxs], [SyncMonitor.of_context(c) for c in ctxs],
                                 lim)

    hostile, clean = core(), core()
    big = 2**63 - 1
    for k in range(40):
        plant, ks, ts = [0, 1, 2], [k] * 3, [k * 0.01] * 3
        u, y = [0.01, -0.02, 0.0], [0.25 + 0.001 * k, 0.3, 0.2]
        for frame in ([0, 1, 2], [k, k, k], ts, u, [0.25, 1e300, 0.2]), \
                     ([1], [k + 70], [(k + 70) * 0.01], [0.0], [0.2]), \
                     ([2], [big], [big * 0.01], [0.0], [0.2]), \
                     ([0, 0], [k, k], ts[:2], u[:2], y[:2]):
            assert hostile.frame_problem(*frame) is not None, (k, frame)
        if k:
            assert hostile.frame_problem([0], [k - 1], [(k - 1) * 0.01], [0.0], [0.2]).code == "duplicate"
        for c in (hostile, clean):
            assert c.frame_problem(plant, ks, ts, u, y) is None
            for i in plant:
                c.receive(i, k, u[i], y[i])
        a, b = hostile.tick(k), clean.tick(k)
        assert np.array_equal(a.y, b.y) and np.array_equal(a.alarm, b.alarm) and np.array_equal(a.newest, b.newest)
