"""One concept, one interface: each concept's scalar, batched and fleet forms implement its protocol
(twinsync.{plant,link,twins,monitor,scoring}.forms), and, run on the same input, every form gives the scalar form's
outputs bit for bit -- one parametrised test per concept. Elsewhere: the Monte Carlo as a whole against the scalar
experiment (tests/test_batch.py), a fleet over Zenoh against single runs (tests/test_fleet.py), the streaming
scorer on random series and whole runs (tests/test_scoring.py), the evaluator's batches item by item
(tests/test_evaluator_batch.py)."""

from __future__ import annotations

import inspect
from dataclasses import replace

import numpy as np
import pytest

from tests.reference_links import FixedDelayBernoulli
from tests.test_scoring import real_runs  # noqa: F401 (the fixture)
from twinsync.config import RunConfig
from twinsync.fastpath import fast_paths
from twinsync.fleet.spec import Fleet, FleetPlant, fleet_of_size
from twinsync.link import forms as link_forms
from twinsync.link.impairment import as_link
from twinsync.link.netem import NetemProfile, uplink_link
from twinsync.link.schedule import schedule
from twinsync.monitor import forms as monitor_forms
from twinsync.monitor.batch import monitor_batch
from twinsync.monitor.health import SyncMonitor
from twinsync.nodes import LockstepClock, ProxyNode, TwinNode
from twinsync.nodes import fleet_proxy_node as fpn
from twinsync.plant import batch_loop
from twinsync.plant import forms as plant_forms
from twinsync.plant.batch import plant_key, simulate_batch
from twinsync.plant.batch_loop import BatchLoop, FleetLoop
from twinsync.plant.faults import first_fault_s
from twinsync.plant.loop import LocalLoop, beam_report, simulate
from twinsync.scoring import forms as scoring_forms
from twinsync.scoring.metrics import score
from twinsync.scoring.streaming import RunScore, TwinScore
from twinsync.studies.experiment import run_twin
from twinsync.twins import TwinContext, make_twin
from twinsync.twins import forms as twin_forms
from twinsync.twins.batch import batch_outputs
from twinsync.twins.online import OnlineKalmanFleet, OnlineMonitor
from twinsync.wire.messages import Control, Delivered, TruthSample, TwinSample


def assert_bits(got: dict, want: dict, where) -> None:
    """Every entry of ``want`` that ``got`` has too: the same dtype kind and the same bytes (floats by their bits,
    so -0.0 is not 0.0 and NaN is NaN); other values (dicts, None) ==."""
    shared = want.keys() & got.keys()
    assert shared, where
    for key in sorted(shared):
        a, b = got[key], want[key]
        if isinstance(b, np.ndarray):
            a = np.asarray(a, dtype=b.dtype)
            assert a.shape == b.shape and a.tobytes() == b.tobytes(), (where, key)
        elif isinstance(b, float):
            assert type(a) is float and np.float64(a).tobytes() == np.float64(b).tobytes(), (where, key)
        else:
            assert a == b and type(a) is type(b), (where, key)


# ---- the protocols -----------------------------------------------------------------------------------------------


def test_every_form_implements_its_concepts_protocol(model_seed0):
    cfgs = fleet_of_size(RunConfig(seed=1).with_overrides({"scenario.duration_s": 0.5}), 3).configs()
    clock = LockstepClock(cfgs[0].plant.Ts)
    ctxs = [TwinContext.of_run(c, model_seed0) for c in cfgs]
    monitors = [SyncMonitor.of_context(c) for c in ctxs]
    fleet = OnlineKalmanFleet([make_twin("kalman", c) for c in ctxs], monitors)
    node = TwinNode(make_twin("kalman", ctxs[0]), clock, monitor=SyncMonitor.of_context(ctxs[0]))
    node.start(10)
    loops = (LocalLoop.of_run(cfgs[0]), BatchLoop(cfgs), FleetLoop(cfgs))
    forms = [(plant_forms.PlantLoop, f) for f in loops] + [(plant_forms.PlantStep, f.step()) for f in loops]
    forms += [(link_forms.Link, uplink_link(cfgs[0])), (link_forms.Link, as_link(FixedDelayBernoulli(
        np.random.default_rng(0)))), (link_forms.HeldLink, ProxyNode(uplink_link(cfgs[0]), clock)),
              (link_forms.HeldLink, fpn.FleetLinkNode(cfgs, clock))]
    forms += [(twin_forms.KalmanFilter, make_twin("kalman", ctxs[0])), (twin_forms.KalmanFilter, fleet),
              (twin_forms.TwinTickOut, node.tick()), (twin_forms.TwinTickOut, fleet.tick(0))]
    forms += [(monitor_forms.SyncTest, monitors[0]), (monitor_forms.SyncTest, fleet.mon),
              (monitor_forms.HealthOut, monitors[0].output(0, 0.5)),
              (monitor_forms.HealthOut, fleet.mon.output(1, np.full(3, 0.5))),
              (monitor_forms.HealthOut, monitor_batch(monitors, np.zeros((3, 4)), np.zeros((3, 4)),
                                                      np.full((3, 4), -1)))]
    forms += [(scoring_forms.TwinScoring, TwinScore())]
    for protocol, form in forms:
        assert isinstance(form, protocol), (protocol.__name__, type(form).__name__)
    assert not isinstance(TwinScore(), plant_forms.PlantLoop)  # (a structural check that can fail)
    # a callable protocol: the same parameters, in order, with the same defaults
    want = list(inspect.signature(scoring_forms.ScoreSeries.__call__).parameters.values())[1:]
    assert [(p.name, p.default) for p in inspect.signature(score).parameters.values()] == [
        (p.name, p.default) for p in want]


# ---- the plant loop ----------------------------------------------------------------------------------------------


def _plant_cfgs() -> list[RunConfig]:
    """Batched plants in two groups (the noise differs) and one the batch does not cover (a servo lag), over more
    than a chunk of noise (60 samples, patched)."""
    base = RunConfig(seed=2).with_overrides({"scenario.duration_s": 1.5})
    plants = (FleetPlant("a", 2), FleetPlant("b", 5), FleetPlant("c", 6, (("noise.measurement_var", 1e-5),)),
              FleetPlant("d", 3, (("plant.servo_tau", 0.02),)), FleetPlant("e", 9, (("noise.measurement_var", 1e-5),)))
    return Fleet(base, plants).configs()


PLANT_FIELDS = ("t", "u", "y", "r", "rdot", "setpoint", "off_beam")


def _stepped(loop, n: int, rows: list[int]) -> dict[int, dict]:
    steps = [loop.step() for _ in range(n)]
    out = {i: {f: np.array([np.broadcast_to(getattr(s, f), (len(rows),))[j] for s in steps]) for f in PLANT_FIELDS}
           for j, i in enumerate(rows)}
    if hasattr(loop, "beam"):
        for j, i in enumerate(rows):
            out[i]["beam"] = loop.beam(j)
    return out


def _traces(traces) -> dict[int, dict]:
    return {i: {**{f: getattr(tr, f) for f in (*PLANT_FIELDS, "saturated")}, "beam": tr.beam}
            for i, tr in enumerate(traces)}


def _batch_loops(cfgs: list[RunConfig], n: int) -> dict[int, dict]:
    groups: dict[str, list[int]] = {}
    for i, c in enumerate(cfgs):
        if fast_paths(c).plant is None:
            groups.setdefault(plant_key(c), []).append(i)
    out = {}
    for idx in groups.values():
        out.update(_stepped(BatchLoop([cfgs[i] for i in idx]), n, idx))
    return out


def _fleet_loop(cfgs: list[RunConfig], n: int, min_batch: int, shape: tuple[int, int]) -> dict[int, dict]:
    loop = FleetLoop(cfgs, min_batch)
    assert (len(loop.batches), len(loop.scalar)) == shape  # (batched groups, plants on their scalar loop)
    return _stepped(loop, n, list(range(len(cfgs))))


PLANT_LOOP_FORMS = {
    "simulate": lambda cfgs, n: _traces([simulate(LocalLoop.of_run(c), n) for c in cfgs]),
    "simulate_batch": lambda cfgs, n: _traces(simulate_batch(cfgs, min_batch=1)),
    "BatchLoop": _batch_loops,
    "FleetLoop": lambda cfgs, n: _fleet_loop(cfgs, n, 1, (2, 1)),
    "FleetLoop, small groups scalar": lambda cfgs, n: _fleet_loop(cfgs, n, 3, (0, 5)),
}


@pytest.mark.parametrize("chunk", [60, 1])  # 1: a chunk narrower than a group, each read draws several plants ahead
@pytest.mark.parametrize("form", sorted(PLANT_LOOP_FORMS))
def test_every_plant_loop_form_is_the_scalar_loop(monkeypatch, form, chunk):
    monkeypatch.setattr(batch_loop, "CHUNK", chunk)
    cfgs = _plant_cfgs()
    n = cfgs[0].n_samples
    want = {}
    for i, c in enumerate(cfgs):  # the reference: each plant's LocalLoop, sample by sample
        loop = LocalLoop.of_run(c)
        samples = [loop.step() for _ in range(n)]
        want[i] = {f: np.array([getattr(s, f) for s in samples]) for f in (*PLANT_FIELDS, "saturated")}
        want[i]["beam"] = beam_report(want[i]["t"], want[i]["off_beam"])
    got = PLANT_LOOP_FORMS[form](cfgs, n)
    assert set(got) == (set(want) - {3} if form == "BatchLoop" else set(want))  # plant 3: the batch does not cover
    for i in got:
        assert_bits(got[i], want[i], (form, i))


# ---- the link ----------------------------------------------------------------------------------------------------


LINK_CASES = {"paper": {"network.loss": 0.2}, "no delay": {"network.delay_s": 0.0, "network.loss": 0.3},
              "13 ms": {"network.delay_s": 0.013, "network.loss": 0.6}, "netem": {}}


def _link_case(case: str) -> list[RunConfig]:
    base = RunConfig(seed=5).with_overrides({"scenario.duration_s": (fpn.CHUNK + 30) * 0.01, **LINK_CASES[case]})
    plants = tuple(FleetPlant(f"p{i}", 5 + i, (("network.loss", 0.5),) if i == 2 else ()) for i in range(4))
    cfgs = Fleet(base, plants).configs()
    if case == "netem":  # jitter (reordering) and duplicates: the scalar forms only
        prof = NetemProfile(delay_s=0.03, jitter_s=0.02, loss=0.1, duplicate=0.1)
        cfgs = [replace(c, network=replace(c.network, model="netem", netem=prof)) for c in cfgs]
    return cfgs


def _uplink(cfgs: list[RunConfig]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = cfgs[0].n_samples
    rng = np.random.default_rng(0)
    b = len(cfgs)
    return np.arange(n) * cfgs[0].plant.Ts, rng.uniform(-0.4, 0.4, (n, b)), rng.uniform(0.0, 1.0, (n, b))


def _proxy_nodes(cfgs: list[RunConfig]) -> dict[int, dict]:
    """The reference: a ProxyNode per plant on its NetemLink, in lockstep."""
    from twinsync.services.fleet.proxy import Packet

    t, u, y = _uplink(cfgs)
    clock = LockstepClock(cfgs[0].plant.Ts)
    out = {}
    for i, c in enumerate(cfgs):
        node = ProxyNode(uplink_link(c), clock)
        lost, arrival, rel = [], [], []
        for k in range(len(t)):
            sent = node.on_uplink(Packet(k, float(t[k]), float(u[k, i]), float(y[k, i]), 1000 + k), k)
            lost.append(sent.fate.lost)
            arrival.append(-1 if sent.held is None else sent.held.arrival_ns)
            rel += [h for h in node.release(k) if (h.u, h.y) == (u[h.k, i], y[h.k, i])]  # (corrupted: dropped)
        out[i] = {"lost": np.array(lost), "arrival": np.array(arrival, np.int64),
                  "k": np.array([h.k for h in rel], np.int64), "due": np.array([h.due for h in rel], np.int64),
                  "u": np.array([h.u for h in rel]), "y": np.array([h.y for h in rel])}
    return out


def _schedules(cfgs: list[RunConfig], fast: bool) -> dict[int, dict]:
    t = _uplink(cfgs)[0]
    assert not fast or fast_paths(cfgs).link is None  # (drawn at once only where the link path covers the runs)
    return {i: {"lost": s.lost, "k": s.k, "due": s.due}
            for i, s in enumerate(schedule(c, t, fast=fast) for c in cfgs)}


def _fleet_link(cfgs: list[RunConfig]) -> dict[int, dict]:
    t, u, y = _uplink(cfgs)
    node = fpn.FleetLinkNode(cfgs, LockstepClock(cfgs[0].plant.Ts))
    out = {i: {"lost": [], "arrival": [], "k": [], "due": [], "u": [], "y": []} for i in range(len(cfgs))}
    for k in range(len(t)):
        f = node.on_uplink(k, float(t[k]), u[k], y[k], 1000 + k, k)
        for i in range(len(cfgs)):
            out[i]["lost"].append(bool(f.lost[i]))
            out[i]["arrival"].append(-1 if f.lost[i] else f.arrival_ns)
        for h in node.release(k):
            for j, i in enumerate(h.plants.tolist()):
                for key, v in (("k", h.k), ("due", h.due), ("u", float(h.u[j])), ("y", float(h.y[j]))):
                    out[i][key].append(v)
    return {i: {key: np.array(v) for key, v in cols.items()} for i, cols in out.items()}


PAPER_LINKS = ("paper", "no delay", "13 ms")
LINK_FORMS = {"schedule, packet by packet": (lambda cfgs: _schedules(cfgs, False), (*PAPER_LINKS, "netem")),
              "schedule, drawn at once": (lambda cfgs: _schedules(cfgs, True), PAPER_LINKS),
              "FleetLinkNode": (_fleet_link, PAPER_LINKS)}


@pytest.mark.parametrize(("form", "case"), [(f, c) for f, (_, cases) in LINK_FORMS.items() for c in cases])
def test_every_link_form_gives_the_scalar_links_fates(form, case):
    """Each plant's fates, due ticks and released packets (in release order) over more than a chunk of uniforms."""
    cfgs = _link_case(case)
    want, got = _proxy_nodes(cfgs), LINK_FORMS[form][0](cfgs)
    assert any(w["lost"].any() for w in want.values())
    for i in want:
        assert_bits(got[i], want[i], (form, case, i))


# ---- the Kalman twin and the sync monitor ------------------------------------------------------------------------


def _fleet_run(held: bool):
    """A fleet of 4 on lossy, slow in-order links, and with ``held`` each even tick's packets held a tick (two per
    plant in a frame, one a past sample): the configurations, plant traces, each sample's arrival tick (-1: never)
    and each tick's frame ((plant, sample) in sample order)."""
    base = RunConfig(seed=2).with_overrides({"scenario.duration_s": 8.0, "network.delay_s": 0.2, "network.loss": 0.4})
    cfgs = fleet_of_size(base, 4).configs()
    traces = simulate_batch(cfgs, min_batch=1)
    n = cfgs[0].n_samples
    arrival = np.stack([s.arrival(n) for s in (schedule(c, tr.t) for c, tr in zip(cfgs, traces, strict=True))])
    if held:
        arrival = np.where((arrival >= 0) & (arrival % 2 == 0) & (arrival + 1 < n), arrival + 1, arrival)
    frames: list[list[tuple[int, int]]] = [[] for _ in range(n)]
    for i, j in sorted(zip(*np.nonzero(arrival >= 0), strict=True), key=lambda p: (p[1], p[0])):
        frames[arrival[i, j]].append((int(i), int(j)))
    return cfgs, traces, arrival, frames


TICK_FIELDS = {"y": (float, np.nan), "newest": (int, -1), "health": (float, np.nan), "sync_est": (float, np.nan),
               "alarm": (bool, False)}  # field: (dtype, what None is)


def _twin_nodes(arch, model, cfgs, traces, arrival, frames) -> dict[int, dict]:
    """The reference: each plant's twin + monitor on a TwinNode, fed each tick's frame."""
    out = {}
    for i, (c, tr) in enumerate(zip(cfgs, traces, strict=True)):
        ctx = TwinContext.of_run(c, model)
        node = TwinNode(make_twin(arch, ctx), LockstepClock(c.plant.Ts), c.twin.window, SyncMonitor.of_context(ctx))
        node.start(len(frames))
        ticks = [node.on_frame(k, [Delivered(j, float(tr.t[j]), float(tr.u[j]), float(tr.y[j]), 0, 0)
                                   for p, j in f if p == i])[0] for k, f in enumerate(frames)]
        out[i] = {f: np.array([none if (v := getattr(t, f)) is None else v for t in ticks], dtype)
                  for f, (dtype, none) in TICK_FIELDS.items()}
    return out


def _run_twin(arch, model, cfgs, traces, arrival, frames) -> dict[int, dict]:
    """The in-process experiment's scalar core, on each run's own link (``frames`` unheld)."""
    return {i: {"y": r.y_twin, "health": r.health, "sync_est": r.sync_est, "alarm": r.alarm} for i, r in
            enumerate(run_twin(c, model, tr, arch) for c, tr in zip(cfgs, traces, strict=True))}


def _batch(arch, model, cfgs, traces, arrival, frames) -> dict[int, dict]:
    ctxs = [TwinContext.of_run(c, model) for c in cfgs]
    y, u = np.stack([tr.y for tr in traces]), np.stack([tr.u for tr in traces])
    y_twin = batch_outputs([make_twin(arch, c) for c in ctxs], y, u, arrival)
    mon = monitor_batch([SyncMonitor.of_context(c) for c in ctxs], y, y_twin, arrival)
    return {i: {"y": y_twin[i], "health": mon.health[i], "sync_est": mon.sync_est[i], "alarm": mon.alarm[i]}
            for i in range(len(cfgs))}


def _online(arch, model, cfgs, traces, arrival, frames, at_once: bool) -> dict[int, dict]:
    ctxs = [TwinContext.of_run(c, model) for c in cfgs]
    core = OnlineKalmanFleet([make_twin(arch, c) for c in ctxs], [SyncMonitor.of_context(c) for c in ctxs])
    ticks = []
    for k, f in enumerate(frames):
        if f and at_once:
            pl, kk = (np.array(c, np.int64) for c in zip(*f, strict=True))
            core.receive_frame(pl, kk, np.array([traces[p].u[j] for p, j in f]),
                               np.array([traces[p].y[j] for p, j in f]))
        for p, j in f if not at_once else ():
            core.receive(p, j, float(traces[p].u[j]), float(traces[p].y[j]))
        ticks.append(core.tick(k))
    return {i: {f: np.array([getattr(t, f)[i] for t in ticks], dtype) for f, (dtype, _) in TICK_FIELDS.items()}
            for i in range(len(cfgs))}


TWIN_FORMS = {  # form: (outputs, the architectures it covers, whether its input holds packets a tick)
    "run_twin": (_run_twin, ("kalman", "kalman-nowcast"), False),
    "batch_outputs + monitor_batch": (_batch, ("kalman", "kalman-nowcast"), True),
    "OnlineKalmanFleet, frames at once": (lambda *a: _online(*a, at_once=True), ("kalman",), True),
    "OnlineKalmanFleet, packet by packet": (lambda *a: _online(*a, at_once=False), ("kalman",), True),
}


@pytest.mark.parametrize(("form", "arch"), [(f, a) for f, (_, archs, _) in TWIN_FORMS.items() for a in archs])
def test_every_kalman_twin_form_is_the_scalar_twin(model_seed0, form, arch):
    """y', the newest sample, the health test and the alarm, tick by tick, against the scalar twin + monitor on a
    TwinNode per plant (the alarm raised and cleared on the way)."""
    outputs, _, held = TWIN_FORMS[form]
    run = _fleet_run(held)
    want, got = _twin_nodes(arch, model_seed0, *run), outputs(arch, model_seed0, *run)
    assert {bool(a) for w in want.values() for a in w["alarm"]} == {True, False}
    for i in want:
        assert_bits(got[i], want[i], (form, arch, i))


def _monitor_input():
    """B = 3 twins (their own sensor noise) whose outputs drift off and back (the alarm raised and cleared), on
    in-order links with loss and delays (a packet beyond the outputs kept too)."""
    rng = np.random.default_rng(4)
    b, n, Ts = 3, 900, 0.01
    r = 0.5 + 0.2 * np.sin(np.arange(n) / 90.0)
    y = r + rng.normal(0, 0.01, (b, n))
    drift = np.where((np.arange(n) > 300) & (np.arange(n) < 550), 0.08, 0.0)
    y_twin = r + drift * np.array([[1.0], [0.5], [-1.0]]) + rng.normal(0, 0.002, (b, n))
    arrival = np.arange(n) + np.array([[0], [4], [30]])
    arrival[2, 600] = 760  # twin 2: samples 600..730 held until tick 760 (those before 659: beyond the outputs kept)
    arrival = np.maximum.accumulate(arrival, axis=1)
    arrival = np.where((arrival >= n) | (rng.random((b, n)) < 0.2), -1, arrival)  # 20 % lost
    mons = [SyncMonitor(v, Ts, keep=101) for v in (1e-4, 4e-4, 1e-4)]
    return mons, y, y_twin, arrival


MONITOR_FORMS = ("monitor_batch", "OnlineMonitor")


@pytest.mark.parametrize("form", MONITOR_FORMS)
def test_every_monitor_form_is_the_scalar_monitor(form):
    mons, y, y_twin, arrival = _monitor_input()
    b, n = y.shape
    frames: list[list[tuple[int, int]]] = [[] for _ in range(n)]  # tick -> (twin, sample), in sample order
    for i, j in sorted(zip(*np.nonzero(arrival >= 0), strict=True), key=lambda p: (p[1], p[0])):
        frames[arrival[i, j]].append((int(i), int(j)))
    ref = [[None] * n for _ in range(b)]
    for k, f in enumerate(frames):  # the reference: each twin's SyncMonitor, as a TwinNode feeds it
        for i, j in f:
            mons[i].observe(j, float(y[i, j]))
        for i in range(b):
            ref[i][k] = mons[i].output(k, float(y_twin[i, k]))
    want = {i: {"health": np.array([np.nan if h.health is None else h.health for h in ref[i]]),
                "sync_est": np.array([np.nan if h.sync_est is None else h.sync_est for h in ref[i]]),
                "alarm": np.array([h.alarm for h in ref[i]])} for i in range(b)}
    assert {bool(a) for w in want.values() for a in w["alarm"]} == {True, False}
    fresh = _monitor_input()[0]
    if form == "monitor_batch":
        out = monitor_batch(fresh, y, y_twin, arrival)
        got = {i: {"health": out.health[i], "sync_est": out.sync_est[i], "alarm": out.alarm[i]} for i in range(b)}
    else:
        mon, ticks = OnlineMonitor(fresh), []
        for k, f in enumerate(frames):
            if f:
                pl, kk = (np.array(c, np.int64) for c in zip(*f, strict=True))
                mon.observe_frame(pl, kk, y[pl, kk])
            ticks.append(mon.output(k, y_twin[:, k]))
        got = {i: {f: np.array([getattr(t, f)[i] for t in ticks]) for f in ("health", "sync_est", "alarm")}
               for i in range(b)}
    for i in want:
        assert_bits(got[i], want[i], (form, i))


# ---- scoring -----------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def scored_runs(real_runs):  # noqa: F811 (the fixture imported)
    """Series to score: the real in-process runs of tests/test_scoring.py (a plant fault, a lossy link, a bursty
    netem link; kalman and the controller copy) and a random one that settles late, with alarms."""
    out = {}
    for name, (cfg, res) in real_runs.items():
        tr = res.trace
        for arch, run in res.runs.items():
            out[f"{name}/{arch}"] = (tr.t, tr.r, tr.y, tr.u, tr.off_beam, run.y_twin, run.alarm, first_fault_s(cfg))
    rng = np.random.default_rng(3)
    n = 1500
    t = np.arange(n) * 0.01
    r = 0.3 + 0.1 * np.sin(t)
    out["random"] = (t, r, r + rng.normal(0, 0.01, n), rng.uniform(-0.45, 0.45, n), rng.random(n) < 0.01,
                     r + rng.normal(0, 1, n) * 0.05 * np.exp(-t / 5.0), rng.random(n) < 0.1, 4.0)
    return out


def _stream(t, r, y, u, off, y_twin, alarm, fault_t, many: bool):
    s = TwinScore(fault_t)
    for i in range(2 if many else len(t)):
        s.add(float(t[i]), float(r[i]), float(y[i]), float(y_twin[i]), bool(alarm[i]))
    for a in range(2, len(t), 256) if many else ():
        s.add_many(t[a: a + 256], r[a: a + 256], y[a: a + 256], y_twin[a: a + 256], alarm[a: a + 256])
    return s.metrics()


def _run_score(t, r, y, u, off, y_twin, alarm, fault_t):
    s = RunScore(0.01, 0.5, fault_t)
    for a in range(0, len(t), 256):  # the evaluator's lockstep batches
        s.add_many(*(c[a: a + 256].tolist() for c in (t, r, y, u, off, y_twin, alarm)))
    return s.scored().metrics


def _evaluator(t, r, y, u, off, y_twin, alarm, fault_t):
    from twinsync.nodes import EvaluatorNode

    ev = EvaluatorNode(0.01, now=0.0, clock="lockstep", fault_t=fault_t)
    ev.record(Control("p0", "start", {"n": len(t), "Ts": 0.01, "t0_ns": 0}), 0.0)
    for k in range(len(t)):
        for m in (TruthSample("p0", k, float(t[k]), float(r[k]), 0.0, float(u[k]), float(y[k]), 0.3, bool(off[k])),
                  TwinSample("p0", "kalman", k, float(t[k]), float(y_twin[k]), k, 0, alarm=bool(alarm[k]))):
            assert ev.check(m) is None
            ev.record(m, 0.0)
    return ev.finish().metrics


def _fleet_tally(t, r, y, u, off, y_twin, alarm, fault_t):
    """The fleet evaluator's: the ticks' columns in files, read back and scored per plant (a fleet of one)."""
    from twinsync.nodes.fleet_tally import FleetTally
    from twinsync.wire.fleet import FleetTruth, FleetTwin

    cfg = RunConfig() if fault_t is None else RunConfig().with_overrides(
        {"faults": [{"kind": "mass", "t_s": fault_t, "value": 2.0}]})
    tally = FleetTally(1, 0.01, "lockstep", now=0.0)
    tally.start({"n": len(t), "t0_ns": 0, "Ts": 0.01}, now=0.0)
    for k in range(len(t)):
        for m in (FleetTruth(k, float(t[k]), (float(r[k]),), (0.0,), (float(u[k]),), (float(y[k]),), (0.3,),
                             (bool(off[k]),)),
                  FleetTwin("kalman", k, float(t[k]), 0, (float(y_twin[k]),), (k,), (None,), (None,),
                            (bool(alarm[k]),))):
            assert tally.check(m) is None
            tally.record(m, 0.0, 0)
    try:
        return tally.scores([cfg], None)[0][cfg.plant_id].architectures["kalman"]
    finally:
        tally.close()


SCORING_FORMS = {"TwinScore, one by one": lambda *s: _stream(*s, many=False),
                 "TwinScore, add_many": lambda *s: _stream(*s, many=True),
                 "RunScore, lockstep batches": _run_score, "EvaluatorNode": _evaluator, "FleetTally": _fleet_tally}


@pytest.mark.parametrize("form", sorted(SCORING_FORMS))
def test_every_scoring_form_gives_the_array_score(scored_runs, form):
    """Every metric (and its type: 0.0 is not 0, None is None) as :func:`score` gives it from the arrays."""
    for name, (t, r, y, u, off, y_twin, alarm, fault_t) in scored_runs.items():
        want = score(t, r, y, y_twin, fault_t, alarm)
        got = SCORING_FORMS[form](t, r, y, u, off, y_twin, alarm, fault_t)
        assert sorted(got.keys()) == sorted(want.keys()), (form, name)
        assert_bits({k: got[k] for k in got.keys()}, {k: want[k] for k in want.keys()}, (form, name))
