"""Helpers to run the real services (subprocesses over Zenoh on loopback) from tests."""

from __future__ import annotations

import os
import subprocess
import sys
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

import zenoh

from twinsync.config import RunConfig
from twinsync.services.runtime import launcher
from twinsync.services.runtime.launcher import Launcher, mesh_flags

SERVICES = list(launcher.SERVICES)


def run_config(*, arch: str, clock: str, seed: int, duration: float, namespace: str, **keys) -> RunConfig:
    """A test run's configuration: the defaults with these values (``keys``: more dotted keys, "." as "__")."""
    over = {"twin.arch": arch, "scenario.duration_s": duration, **{k.replace("__", "."): v for k, v in keys.items()}}
    return RunConfig(seed=seed, clock=clock, namespace=namespace).with_overrides(over)


def service_argv(name: str, *, arch: str, clock: str, seed: int, duration: float, model: Path, log: Path,
                 namespace: str, mesh: dict[str, list[str]], extra: dict[str, list[str]] | None = None,
                 config: RunConfig | None = None) -> list[str]:
    """One service's command line for a test run (the evaluator prints its result as JSON)."""
    cfg = config or run_config(arch=arch, clock=clock, seed=seed, duration=duration, namespace=namespace)
    argv = launcher.service_commands(config=launcher.write_config(cfg, log.parent), model=model, log=log,
                                     ready_timeout=20, evaluator_json=True, services=(name,), mesh=mesh)[name]
    return argv + (extra or {}).get(name, [])


def in_fresh_namespace(cfg: RunConfig) -> RunConfig:
    """``cfg`` in a namespace of its own (no other test's messages can reach it)."""
    return replace(cfg, namespace=f"t{uuid.uuid4().hex[:10]}")


def argv_for(name: str, cfg: RunConfig, *, model: Path, log: Path, mesh: dict[str, list[str]],
             extra: list[str] | None = None) -> list[str]:
    """One service's command line for a run of ``cfg`` (its namespace, arch, clock... are the configuration's)."""
    return service_argv(name, arch=cfg.twin.arch, clock=cfg.clock, seed=cfg.seed, duration=cfg.scenario.duration_s,
                        model=model, log=log, namespace=cfg.namespace, mesh=mesh, config=cfg,
                        extra={name: extra} if extra else None)


def secure_flags(certs: Path, folder: Path, endpoint: str, cfg: RunConfig) -> dict[str, list[str]]:
    """The secure deployment's configurations in ``folder`` (twinsync.transport.deploy.write_configs: the router's
    listening on ``endpoint``, every role's a client of it); each service's ``--zenoh-config`` flags."""
    from twinsync.transport.deploy import write_configs

    write_configs(certs, folder, connect=endpoint, listen=endpoint, namespace=cfg.namespace, plant=cfg.plant_id)
    return {s: ["--zenoh-config", str(folder / f"{s}.json5")] for s in SERVICES}


def start_router(launcher: Launcher, config: Path, prefix: tuple[str, ...] = (), timeout_s: float = 30.0) -> None:
    """Start the router service (``prefix``: e.g. ``ip netns exec NS``) and wait until it is up."""
    import time

    launcher.start("router", [*prefix, sys.executable, "-m", "twinsync.services.runtime.router", "--zenoh-config",
                              str(config)])
    deadline = time.monotonic() + timeout_s
    while not any("router: up" in ln for ln in launcher.children["router"].lines):
        assert time.monotonic() < deadline, "the router did not start"
        time.sleep(0.05)


@contextmanager
def secure_sessions(certs: Path, folder: Path, namespace: str, plant: str, roles: tuple[str, ...],
                    layout: str = "pair") -> Iterator[dict[str, zenoh.Session]]:
    """A router of the secure deployment (its configurations written in ``folder``, a free port) and one zenoh
    session per role of ``roles`` as its clients, each with the role's certificate; all closed at the end."""
    from twinsync.transport.deploy import write_configs
    from twinsync.transport.zenoh_session import free_ports

    endpoint = f"tls/localhost:{free_ports(1)[0]}"
    write_configs(certs, folder, connect=endpoint, listen=endpoint, namespace=namespace, plant=plant, layout=layout)
    router = Launcher(colour=False)
    sessions: dict[str, zenoh.Session] = {}
    try:
        start_router(router, folder / "router.json5")
        for role in roles:
            sessions[role] = zenoh.open(zenoh.Config.from_file(str(folder / f"{role}.json5")))
        yield sessions
    finally:
        for session in sessions.values():
            session.close()
        router.stop()


def run_system(tmp: Path, model: Path, *, arch: str = "kalman", clock: str = "lockstep", seed: int = 0,
               duration: float = 5.0, order: list[str] | None = None, delay_between_s: float = 0.0,
               extra: dict[str, list[str]] | None = None, timeout_s: float = 120.0, config: RunConfig | None = None):
    """Start the four services, wait for the end; return (exit codes, launcher, log path, namespace)."""
    import time

    namespace = f"t{uuid.uuid4().hex[:10]}"
    if config is not None:
        config = replace(config, namespace=namespace)
        arch, clock = config.twin.arch, config.clock
    log = tmp / f"{arch}-{clock}.mcap"
    mesh = mesh_flags(SERVICES)
    launcher = Launcher(colour=False)
    for name in order or SERVICES:
        launcher.start(name, service_argv(name, arch=arch, clock=clock, seed=seed, duration=duration, model=model,
                                          log=log, namespace=namespace, mesh=mesh, extra=extra,
                                          config=config))
        if delay_between_s:
            time.sleep(delay_between_s)
    codes = launcher.wait(timeout_s)
    return codes, launcher, log, namespace


def evaluator_json(launcher: Launcher) -> dict:
    """The JSON result the evaluator printed (with --json) at the end of its output."""
    import json

    text = "".join(launcher.children["evaluator"].lines)
    obj, _ = json.JSONDecoder().raw_decode(text[text.index("{\n"):])
    return obj


def twinsync(*args: str, timeout: float = 300, env: dict[str, str] | None = None,
             cwd: Path | None = None) -> subprocess.CompletedProcess:
    """Run the ``twinsync`` command (as ``python -m twinsync.services.cli.main``) and capture its output."""
    return subprocess.run([sys.executable, "-m", "twinsync.services.cli.main", *args], capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, **(env or {})}, cwd=cwd)


def one_line_error(r: subprocess.CompletedProcess, *needles: str) -> str:
    """Assert a bad-input failure: exit 2, no traceback, one stderr line holding every needle."""
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    assert "Traceback" not in r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, r.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


def wait_scored(child, samples: int, timeout_s: float = 60.0) -> None:
    """Wait until the evaluator's live line reports at least ``samples`` scored samples."""
    import re
    import time

    deadline = time.monotonic() + timeout_s
    while True:
        for line in reversed(child.lines):
            m = re.search(r"samples (\d+)/", line)
            if m and int(m.group(1)) >= samples:
                return
        assert time.monotonic() < deadline, f"the run did not reach {samples} scored samples"
        time.sleep(0.05)


#: The fault detector's metrics (twinsync.scoring.metrics.fault_metrics): a fleet has no detector, so it has none.
DETECTOR_KEYS = ("detections", "false_detections", "fault_free_hours", "false_detections_per_hour",
                 "detection_latency_s", "missed_detection")


def fleet_metrics(metrics: dict) -> dict:
    """A single run's metrics JSON (arch -> fields) as a fleet reports them: without the detector's."""
    return {arch: {k: v for k, v in m.items() if k not in DETECTOR_KEYS} for arch, m in metrics.items()}
