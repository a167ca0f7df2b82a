"""The system spread over two "hosts": the plant in one network namespace, the proxy, twin and evaluator in
another, Zenoh over TCP on the veth between them (each service listening on its namespace's address). In
lockstep the run is bit-identical to the in-process one (the link between the hosts is only transport); where
the kernel has netem, a real-time run with ``netem delay 40ms`` on that link and the proxy passing packets
through is compared with the proxy applying the 40 ms itself. And the secure deployment across the two: the
router on the cloud's host, every service its client over mutual TLS, the plant's host with no other path."""

from __future__ import annotations

import shutil
import subprocess

import numpy as np
import pytest

from tests.system import argv_for, evaluator_json, secure_flags, start_router
from twinsync.config import RunConfig
from twinsync.logs.run_log import load_run
from twinsync.nodes import fell_behind
from twinsync.scoring.result import to_json
from twinsync.services.runtime.launcher import Launcher, mesh_flags
from twinsync.studies.experiment import run_experiment
from twinsync.transport.zenoh_session import Mesh

SERVICES = ("evaluator", "twin", "proxy", "plant")


def run_across(pair, tmp_path, model_file, cfg: RunConfig, timeout_s: float = 120.0):
    """The four services, the plant in namespace a and the others in b; exit codes, launcher, log."""
    mesh = Mesh({"plant": f"tcp/{pair.ip_a}:7447", **{s: f"tcp/{pair.ip_b}:{7448 + i}"
                                                       for i, s in enumerate(("proxy", "twin", "evaluator"))}})
    flags = mesh_flags(list(SERVICES), mesh)
    log = tmp_path / "run.mcap"
    launcher = Launcher(colour=False)
    try:
        for name in SERVICES:
            ns = pair.a if name == "plant" else pair.b
            launcher.start(name, ["ip", "netns", "exec", ns, *argv_for(name, cfg, model=model_file, log=log,
                                                                         mesh=flags)])
        codes = launcher.wait(timeout_s)
    finally:
        launcher.stop()
    return codes, launcher, log


def test_lockstep_across_two_namespaces_is_bit_identical(pair, tmp_path, model_file, model_seed0):
    cfg = RunConfig(clock="lockstep", seed=5, namespace="twohosts").with_overrides(
        {"scenario.duration_s": 6.0, "twin.arch": "kalman-nowcast"})
    codes, launcher, log = run_across(pair, tmp_path, model_file, cfg)
    assert set(codes.values()) == {0}, codes
    ref = run_experiment(cfg, model_seed0, ("kalman-nowcast",))
    run = load_run(log)
    assert np.array_equal(run.y_twin, ref.runs["kalman-nowcast"].y_twin)
    assert evaluator_json(launcher)["architectures"] == to_json(ref.metrics)


def test_kernel_netem_delay_in_place_of_the_proxys(pair, tmp_path, model_file, model_seed0):
    pair.qdisc("netem", "delay", "40ms")
    duration = 8.0
    kernel = RunConfig(clock="realtime", seed=1, namespace="twohosts").with_overrides(
        {"scenario.duration_s": duration, "network.delay_s": 0.0, "network.loss": 0.0})  # the proxy passes through
    codes, launcher, _ = run_across(pair, tmp_path, model_file, kernel)
    assert set(codes.values()) == {0}, codes
    live = evaluator_json(launcher)
    behind = [why for s in live["lateness"].values() if (why := fell_behind(s))]
    if behind:
        pytest.skip(f"the host was too busy for a real-time comparison: {behind[0]}")
    # the plant's uplink crosses the 40 ms link, its ground truth too: the twin sees the same 40 ms as with
    # the proxy's delay; the documented real-time tolerance (README "Clocks"): mean |e| within 25 %
    proxy = RunConfig(seed=1).with_overrides({"scenario.duration_s": duration, "network.loss": 0.0})
    want = run_experiment(proxy, model_seed0, ("kalman",)).metrics["kalman"]["mean_abs_error_true"]
    assert live["architectures"]["kalman"]["mean_abs_error_true"] == pytest.approx(want, rel=0.25)


def test_the_secure_deployment_across_two_namespaces(pair, tmp_path, model_file, model_seed0):
    """The plant's host reaches the cloud only through the router (clients, not gossiping peers: no path
    around it), over mutual TLS with the role certificates and access control; bit-identical in lockstep."""
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed (deploy/make-certs.sh needs it)")
    certs = tmp_path / "certs"
    subprocess.run(["bash", "deploy/make-certs.sh", str(certs), pair.ip_b], check=True, capture_output=True)
    cfg = RunConfig(clock="lockstep", seed=6, namespace="twohosts").with_overrides({"scenario.duration_s": 5.0})
    endpoint = f"tls/{pair.ip_b}:7447"
    flags = secure_flags(certs, tmp_path, endpoint, cfg)
    log = tmp_path / "run.mcap"
    launcher = Launcher(colour=False)
    try:
        start_router(launcher, tmp_path / "router.json5", prefix=("ip", "netns", "exec", pair.b))
        for name in SERVICES:
            ns = pair.a if name == "plant" else pair.b
            launcher.start(name, ["ip", "netns", "exec", ns, *argv_for(name, cfg, model=model_file, log=log,
                                                                         mesh=flags)])
        codes = {n: launcher.children[n].proc.wait(timeout=120) for n in SERVICES}
    finally:
        launcher.stop()
    assert set(codes.values()) == {0}, codes
    ref = run_experiment(cfg, model_seed0, ("kalman",))
    assert np.array_equal(load_run(log).y_twin, ref.runs["kalman"].y_twin)
    assert evaluator_json(launcher)["architectures"] == to_json(ref.metrics)
