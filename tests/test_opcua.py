"""The OPC UA edge: the simulated plant served by a real asyncua server (twinsync up --plant-opcua's service) and
a run fed from it by the edge (twinsync edge opcua) over loopback; the edge's bad input; its stamping core."""

from __future__ import annotations

import dataclasses
import json
import time

import numpy as np
import pytest

pytest.importorskip("asyncua")

from tests.system import one_line_error, twinsync  # noqa: E402
from twinsync.config import EdgeConfig, OpcuaEdgeConfig, RunConfig  # noqa: E402
from twinsync.edge.opcua import Stamper, unit_id, unit_problem  # noqa: E402
from twinsync.logs.mcap_log import read_log  # noqa: E402
from twinsync.logs.run_log import load_run  # noqa: E402
from twinsync.plant.scenario import PAPER  # noqa: E402
from twinsync.services.cli.commands.up import _opcua_commands  # noqa: E402
from twinsync.services.runtime import launcher as ln  # noqa: E402
from twinsync.studies.experiment import run_experiment  # noqa: E402
from twinsync.transport.zenoh_session import free_ports  # noqa: E402

TRUTH_NODES = {s: f"ns=2;s=twinsync.{s}" for s in ("r", "rdot", "setpoint", "off_beam")}
SEED = 2  # the runs through the edge


def _endpoint() -> str:
    return f"opc.tcp://127.0.0.1:{free_ports(1)[0]}/twinsync/"


def _commands(cfg: RunConfig, folder, model, log, edge: str | None = None, plant_opcua: str | None = None):
    folder.mkdir(parents=True, exist_ok=True)
    mesh = ln.mesh_flags(list(ln.SERVICES))
    commands = ln.service_commands(config=ln.write_config(cfg, folder), model=model, log=log, ready_timeout=20,
                                   evaluator_json=True, mesh=mesh)
    _opcua_commands(commands, plant_opcua, edge, ["--connect", ln.listen_endpoint(mesh["plant"])])
    return commands


def _wait_line(child, text: str, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not any(text in line for line in child.lines):
        assert child.proc.poll() is None and time.monotonic() < deadline, "".join(child.lines)
        time.sleep(0.05)


def _plant_and_edge(tmp_path, model_file, duration: float, endpoint: str, server_flags: list[str], truth: bool = True,
                    **edge_fields):
    """The native real-time run (a) with its plant served over OPC UA on ``endpoint`` (its server given
    ``server_flags``), then a lockstep run (b) fed from it by the edge (of u and y alone without ``truth``: a PLC's
    tags): both started, (a)'s server serving first. Returns (a's configuration, a's launcher, b's launcher); the
    caller stops both."""
    native = RunConfig(seed=SEED, clock="realtime", namespace=f"a{free_ports(1)[0]}").with_overrides(
        {"scenario.duration_s": duration})
    edge = dataclasses.replace(native, clock="lockstep", namespace=f"b{free_ports(1)[0]}",
                               edge=EdgeConfig(OpcuaEdgeConfig(endpoint=endpoint, **(TRUTH_NODES if truth else {}),
                                                               **edge_fields)))
    a = _commands(native, tmp_path / "a", model_file, tmp_path / "a.mcap", plant_opcua=endpoint)
    a["opcua"] += server_flags
    b = _commands(edge, tmp_path / "b", model_file, tmp_path / "b.mcap", edge="opcua")
    la, lb = ln.Launcher(colour=False), ln.Launcher(colour=False)
    try:
        for name, argv in a.items():
            la.start(name, argv)
        _wait_line(la.children["opcua"], "serving the plant")
        for name, argv in b.items():
            lb.start(name, argv)
    except BaseException:
        la.stop(), lb.stop()
        raise
    return native, la, lb


def test_a_run_through_the_edge_is_the_native_run_exactly(tmp_path, model_file, model_seed0):
    """The plant (real time) served over OPC UA, a lockstep run fed by the edge from it: every sample the server had,
    with its k (source timestamps on the Ts grid), so the twin's numbers are the in-process run's bit for bit -- the
    native lockstep run's (tests/test_services.py) -- and the log has the native run's topics and schemas."""
    duration, endpoint = 1.0, _endpoint()
    native, la, lb = _plant_and_edge(tmp_path, model_file, duration, endpoint,  # the plant starts once subscribed
                                     ["--wait-client", "60", "--linger", "0.5"])
    try:
        codes_b, codes_a = lb.wait(120), la.wait(60)
    finally:
        la.stop(), lb.stop()
    out = "".join(lb.children["plant"].lines)
    assert set(codes_a.values()) == {0} and set(codes_b.values()) == {0}, (codes_a, codes_b, out)
    n = round(duration / native.plant.Ts)
    assert f"edge: published {n} samples; none missing of {n}" in out, out
    ref = run_experiment(RunConfig(seed=SEED, scenario=PAPER.with_duration(duration)), model_seed0, ("kalman",))
    run = load_run(tmp_path / "b.mcap")
    assert np.array_equal(run.r, ref.trace.r) and np.array_equal(run.y, ref.trace.y)
    assert np.array_equal(run.y_twin, ref.runs["kalman"].y_twin)  # the twin's output, bit for bit
    assert np.array_equal(load_run(tmp_path / "a.mcap").y, run.y)  # the samples the plant sent
    la_log, lb_log = read_log(tmp_path / "a.mcap"), read_log(tmp_path / "b.mcap")
    assert lb_log.schemas == la_log.schemas  # the same topics, each with the same schema


def test_a_plc_run_without_truth_is_scored_against_the_measured_y(tmp_path, model_file, model_seed0):
    """The edge fed u and y alone (a PLC has no truth): the run is scored against the measured y, the paper's
    mean |y - y'| -- the twin's output the native run's bit for bit, every error y - y' exactly, the result saying
    so and without a bound; no truth is logged (none invented); `twinsync report` gives the evaluator's numbers."""
    duration, endpoint = 1.0, _endpoint()
    native, la, lb = _plant_and_edge(tmp_path, model_file, duration, endpoint, ["--wait-client", "60", "--linger",
                                                                                "0.5"], truth=False)
    try:
        codes_b, codes_a = lb.wait(120), la.wait(60)
    finally:
        la.stop(), lb.stop()
    out = "".join(lb.children["plant"].lines) + "".join(lb.children["evaluator"].lines)
    assert set(codes_a.values()) == {0} and set(codes_b.values()) == {0}, (codes_a, codes_b, out)
    ref = run_experiment(RunConfig(seed=SEED, scenario=PAPER.with_duration(duration)), model_seed0, ("kalman",))
    log = read_log(tmp_path / "b.mcap")
    assert "/plant/truth" not in log.topics and "/plant/uplink" in log.topics
    run = load_run(tmp_path / "b.mcap")
    assert np.array_equal(run.y, ref.trace.y) and np.array_equal(run.r, run.y)  # the reference: the measured y
    assert np.array_equal(run.y_twin, ref.runs["kalman"].y_twin)
    e = np.array([m["e_true"] for _, _, m in log.messages("/error")])
    assert np.array_equal(e, ref.trace.y - ref.runs["kalman"].y_twin)  # y - y', sample by sample
    live = json.loads(log.metadata["summary"]["json"])  # the evaluator's result
    r = twinsync("report", "--json", str(tmp_path / "b.mcap"), timeout=120)
    assert r.returncode == 0, r.stderr
    reported = json.loads(r.stdout)
    for res in (live, reported):
        assert res["reference"] == "measured" and res["bound"] == {} and "bound_ratio" not in res
        m = res["architectures"]["kalman"]
        assert m["mean_abs_error_true"] == sum(np.abs(e).tolist()) / len(e) == m["mean_abs_error_measured"]
    assert reported["architectures"] == live["architectures"]
    assert "scored against the measured y" in twinsync("report", str(tmp_path / "b.mcap"), timeout=120).stdout
    both = twinsync("report", str(tmp_path / "a.mcap"), str(tmp_path / "b.mcap"), timeout=120)
    assert both.returncode == 0 and "scored against the measured y (no truth), not comparable" in both.stdout, both
    r = twinsync("replay", str(tmp_path / "b.mcap"), "--log", str(tmp_path / "again.mcap"), "--json", timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]  # a PLC's log replayed: its uplink again, still no truth
    again = load_run(tmp_path / "again.mcap")
    assert np.array_equal(again.y_twin, run.y_twin) and "/plant/truth" not in read_log(tmp_path / "again.mcap").topics
    assert json.loads(r.stdout)["architectures"] == live["architectures"]


def test_stamping_core():
    """k from the source timestamps, jitter and stale values refused, a bad status and a gap counted, never
    invented."""
    Ts, t0 = 0.01, 1_700_000_000_000_000_000
    st = Stamper(Ts, ("u", "y"), jitter=0.25)
    at = lambda k, off=0.0: t0 + round((k + off) * Ts * 1e9)  # noqa: E731
    assert st.offer("u", 0.1, at(0)) == []  # y of sample 0 not yet
    (s0,) = st.offer("y", 0.5, at(0))
    assert (s0.k, s0.t, s0.values) == (0, 0.0, {"u": 0.1, "y": 0.5})
    assert st.offer("u", 0.2, at(1, 0.2)) == [] and st.offer("y", 0.6, at(1, -0.2))[0].k == 1  # within the jitter
    assert st.offer("u", 0.3, at(2, 0.4)) == [] and st.counts["jitter"] == 1  # off the grid: refused
    assert st.offer("u", 0.3, at(1)) == [] and st.counts["stale"] == 1  # at or before the last published
    st.offer("u", 0.0, at(2), good=False)  # a bad status: sample 2 cannot be complete
    assert st.offer("y", 0.7, at(2)) == [] and st.counts["bad-status"] == 1
    st.offer("u", 0.4, at(4))
    (s4,) = st.offer("y", 0.8, at(4))
    assert s4.k == 4 and st.counts["gap"] == 2  # 2 (bad status) and 3 (never came) are missing
    st.finish(10)
    assert st.counts["gap"] == 7 and st.published == 3
    assert "gap 7" in st.summary()
    with pytest.raises(ValueError):
        Stamper(Ts, jitter=0.5)


def test_unit_checks():
    assert unit_id("MTR") == 5067858 and unit_id("C81") == 4405297
    assert unit_problem("u", unit_id("C81"), False, True) is None
    assert "not C81" in unit_problem("u", unit_id("MTR"), False, True)
    assert "no EngineeringUnits" in unit_problem("y", None, False, True)
    assert "not a Double" in unit_problem("y", unit_id("MTR"), True, False)
    assert unit_problem("off_beam", None, True, False) is None and "Boolean" in unit_problem("off_beam", None, False,
                                                                                             True)


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    """Application certificates: the server's, the edge's, and another's (a stranger's)."""
    from twinsync.services.edge.ua import make_certificate

    folder = tmp_path_factory.mktemp("opcua-certs")
    return {role: make_certificate(folder, role, ["127.0.0.1"]) for role in ("plant-opcua", "edge", "stranger")}


@pytest.fixture(scope="module")
def servers(certs):
    """The simulated plant's server, open and secure (Basic256Sha256 sign-and-encrypt, the edge's certificate
    trusted) on one endpoint."""
    from twinsync.services.edge.plant_server import PlantServer

    endpoint = _endpoint()
    (cert, key), (edge_cert, _) = certs["plant-opcua"], certs["edge"]
    server = PlantServer(endpoint, str(cert), str(key), [str(edge_cert)], plain=True)
    yield endpoint, endpoint
    server.stop()


def _config(tmp_path, **opcua) -> str:
    import tomli_w

    path = tmp_path / "edge.toml"
    path.write_text(tomli_w.dumps({"edge": {"opcua": opcua}}))
    return str(path)


def test_bad_input_is_one_line_before_anything_starts(tmp_path, servers, certs):
    from twinsync.errors import BadInput
    from twinsync.services.edge.opcua import probe

    plain, secure = servers
    r = twinsync("edge", "opcua", "--config", _config(tmp_path, endpoint=plain, u="ns=2;s=twinsync.nope"),
                 "--log", str(tmp_path / "x.mcap"), timeout=60)
    one_line_error(r, "edge.opcua.u", "ns=2;s=twinsync.nope", "unknown")
    assert not (tmp_path / "x.mcap").exists()  # nothing started
    (cert, _), (edge_cert, edge_key), (other, other_key) = certs["plant-opcua"], certs["edge"], certs["stranger"]
    secure_keys = {"endpoint": secure, "security": "Basic256Sha256", "server_certificate": str(cert)}
    cases = [({"endpoint": _endpoint()}, "edge.opcua.endpoint: cannot reach"),
             ({"endpoint": plain, "u": "ns=2;s=twinsync.y"}, "edge.opcua.u: node ns=2;s=twinsync.y is in 'MTR'"),
             ({"endpoint": plain, "y": "ns=2;s=twinsync.state"}, "edge.opcua.y: node ns=2;s=twinsync.state is not a"),
             ({**secure_keys, "certificate": str(other), "private_key": str(other_key)}, "edge.opcua.certificate"),
             ({**secure_keys, "certificate": str(edge_cert), "private_key": str(edge_key),
               "server_certificate": str(other)}, "edge.opcua.certificate")]
    for keys, needle in cases:
        with pytest.raises(BadInput, match=needle) as err:
            probe(OpcuaEdgeConfig(timeout_s=1.5, **keys))
        assert "\n" not in str(err.value)
    probe(OpcuaEdgeConfig(**secure_keys, certificate=str(edge_cert), private_key=str(edge_key)))  # the right one


def test_a_server_that_goes_away_and_comes_back_is_rejoined_and_the_gap_counted(tmp_path):
    """The edge's source (its asyncua client, reconnecting by itself) and its stamper: the samples before and after
    the server's outage, the outage's samples counted as a gap, nothing invented, nothing hangs."""
    from twinsync.services.edge.opcua import Source
    from twinsync.services.edge.plant_server import PlantServer
    from twinsync.wire.messages import TruthSample

    endpoint, Ts, t0 = _endpoint(), 0.01, time.time_ns()
    samples = [TruthSample("p0", k, k * Ts, 0.1, 0.0, 0.01 * k, 0.5, 0.5, False) for k in range(100)]
    server = PlantServer(endpoint)
    source = Source(OpcuaEdgeConfig(endpoint=endpoint, timeout_s=3.0), Ts)
    st, got = Stamper(Ts, ("u", "y")), []

    def take(until_k: int, timeout_s: float = 20.0) -> None:
        deadline = time.monotonic() + timeout_s
        while st.last < until_k and time.monotonic() < deadline:
            try:
                got.extend(st.offer(*source.items.get(timeout=0.1)))
            except Exception:  # noqa: BLE001 -- queue.Empty: look again
                pass

    try:
        assert source.subscribed.wait(10)
        server.write(samples[:40], t0, Ts)
        take(39)
        server.stop()
        server = PlantServer(endpoint)  # back, without the samples 40..69 (the outage)
        deadline = time.monotonic() + 20
        while not server.watched() and time.monotonic() < deadline:  # the client rejoined and re-subscribed
            time.sleep(0.05)
        server.write(samples[70:], t0, Ts)
        take(99)
    finally:
        source.close()
        server.stop()
        assert not source._thread.is_alive()  # closed, not left behind when its bounded join gave up
    assert [s.k for s in got] == list(range(40)) + list(range(70, 100))
    assert st.counts["gap"] == 30 and [s.values["u"] for s in got[-2:]] == [0.98, 0.99]


@pytest.mark.parametrize("clock", ["realtime", "lockstep"])
def test_a_run_goes_on_after_the_server_was_gone_for_longer_than_the_window(tmp_path, model_file, clock):
    """A PLC's server (u and y alone) gone for 2 s in the middle of a run fed by the edge (real time, lockstep), then
    back: the edge rejoins, the 200 samples it missed are a counted gap (never filled in), and the run goes on -- the
    proxy and the evaluator take the plant's stream again beyond their windows of W = 64 samples, and every sample
    the edge published, before and after the gap, is in the log and scored."""
    from twinsync.plant.loop import LocalLoop, simulate
    from twinsync.services.edge.plant_server import PlantServer
    from twinsync.services.runtime.shell import INCOMPLETE_EXIT
    from twinsync.wire.messages import TruthSample

    duration, endpoint = 6.0, _endpoint()
    cfg = RunConfig(seed=SEED, clock=clock, namespace=f"c{free_ports(1)[0]}",
                    edge=EdgeConfig(OpcuaEdgeConfig(endpoint=endpoint))).with_overrides(
        {"scenario.duration_s": duration})
    n, Ts = cfg.n_samples, cfg.plant.Ts
    tr = simulate(LocalLoop.of_run(cfg), n)
    samples = [TruthSample("p0", k, tr.t[k], tr.r[k], tr.rdot[k], tr.u[k], tr.y[k], tr.setpoint[k],
                           bool(tr.off_beam[k])) for k in range(n)]
    server = PlantServer(endpoint)
    launcher = ln.Launcher(colour=False)
    try:
        for name, argv in _commands(cfg, tmp_path / "c", model_file, tmp_path / "c.mcap", edge="opcua").items():
            launcher.start(name, argv)
        deadline = time.monotonic() + 60
        while not server.watched():
            assert time.monotonic() < deadline, "".join(launcher.children["plant"].lines)
            time.sleep(0.05)
        t0 = time.time_ns()

        def serve(a: int, b: int) -> None:  # samples a..b-1, each at its time (10 a write)
            for k in range(a, b, 10):
                time.sleep(max(0.0, (t0 + round(k * Ts * 1e9) - time.time_ns()) / 1e9))
                server.write(samples[k:min(k + 10, b)], t0, Ts)

        serve(0, 200)
        time.sleep(0.1)  # (the last write served)
        server.stop()  # gone: samples 200..399 are never served
        time.sleep(max(0.0, (t0 + round(400 * Ts * 1e9) - time.time_ns()) / 1e9 - 1.0))
        server = PlantServer(endpoint)  # back; the edge connects and subscribes again
        deadline = time.monotonic() + 20
        while not server.watched() and time.monotonic() < deadline:
            time.sleep(0.05)
        serve(400, n)
        codes = launcher.wait(60)
    finally:
        launcher.stop()
        server.stop()
    out = "".join(launcher.children["plant"].lines)
    assert codes is not None, out  # no hang
    summary = next(line for line in out.splitlines() if "edge: published" in line)
    published = int(summary.split("published ")[1].split()[0])
    gap = int(summary.split("gap ")[1].split()[0].rstrip(",;"))
    assert published + gap == n and gap >= 200 and published > 200, summary  # the outage's samples: counted
    assert "proxy: the plant's stream goes on at sample" in "".join(launcher.children["proxy"].lines)
    assert codes["evaluator"] == INCOMPLETE_EXIT and codes["twin"] == codes["proxy"] == 0, codes  # the gap: said
    run = load_run(tmp_path / "c.mcap")
    allout = "\n".join(f"== {nm}\n" + "".join(c.lines) for nm, c in launcher.children.items())
    assert len(run.k) == published and int(run.k[-1]) == n - 1, allout
    assert np.array_equal(run.y, tr.y[run.k])  # what the server had, never invented
    log = read_log(tmp_path / "c.mcap")
    assert sorted(m["k"] for _, _, m in log.messages("/link")) == run.k.tolist()  # a fate for each, after the gap too
    # the twin stepped on through the gap (in lockstep on the proxy's empty frames): its outputs there logged,
    # unscored (nothing to pair them with), none refused
    assert sorted(m["k"] for _, _, m in log.messages("/twin")) == list(range(n))
    refused = json.loads(log.metadata["summary"]["json"]).get("rejected", {}).get("by_service", {})
    assert "too-old" not in refused.get("evaluator", {}), refused


def test_a_server_that_stops_mid_run_ends_the_run_with_what_came(tmp_path, model_file):
    """The plant's OPC UA server killed in the middle of a run fed by the edge, and never back: the edge says it
    waits, gives up after give_up_s with one clear line, ends the run with what came (exit 3), counts the samples it
    never got as a gap, and nothing hangs; every sample it published is in the log, scored."""
    from twinsync.services.runtime.shell import INCOMPLETE_EXIT

    duration, give_up, endpoint = 30.0, 2.0, _endpoint()
    native, la, lb = _plant_and_edge(tmp_path, model_file, duration, endpoint, ["--wait-client", "60"],
                                     give_up_s=give_up)
    try:
        _wait_line(lb.children["plant"], "edge: subscribed")
        time.sleep(2.0)  # samples flowing
        la.children["opcua"].proc.kill()  # the server stops mid-run, for good
        codes_b = lb.wait(60)  # (None: still running a minute after the server stopped)
    finally:
        la.stop(), lb.stop()
    out = "".join(lb.children["plant"].lines)
    assert codes_b is not None, out  # no hang
    assert codes_b["plant"] == INCOMPLETE_EXIT, (codes_b, out)
    assert f"edge: no value from {endpoint} for {give_up:g} s; the run ends with what came" in out, out
    n = round(duration / native.plant.Ts)
    summary = next(line for line in out.splitlines() if "edge: published" in line)
    published = int(summary.split("published ")[1].split()[0])
    gap = int(summary.split("gap ")[1].split()[0].rstrip(",;"))
    assert 50 < published < n and published + gap <= n, summary  # what came, and the rest counted missing
    assert len(load_run(tmp_path / "b.mcap").y) == published  # every published sample logged
