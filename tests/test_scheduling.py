"""Real-time scheduling ([realtime], twinsync.transport.scheduling): validation, what each service applies, the one-line
refusal when the host does not permit it, and one real run with SCHED_FIFO on."""

from __future__ import annotations

import os
import resource
import shutil
import subprocess
import sys
import time

import pytest
from system import SERVICES, argv_for, in_fresh_namespace, one_line_error, twinsync

from twinsync.config import ConfigError, RealtimeConfig, RunConfig
from twinsync.services.runtime.launcher import Launcher, mesh_flags
from twinsync.transport.scheduling import (
    CAP_SYS_NICE,
    HostGrants,
    Plan,
    SchedulingError,
    Syscalls,
    apply,
    check,
    plan_for,
    problem,
)

NOBODY = 65534
UNPRIVILEGED = HostGrants(euid=1000, capabilities=0, rtprio_limit=0, memlock_limit=64 * 1024,
                          cpus=frozenset({0, 1}))


@pytest.mark.parametrize(("key", "value", "needle"), [
    ("priority", 100, "from 1 to 99"), ("priority", -1, "from 1 to 99"),
    ("evaluator_priority", 50, "below priority"),  # priority 0: the evaluator may not be above the control path
    ("evaluator_nice", 20, "0 to 19"), ("evaluator_nice", -5, "0 to 19"),
    ("cpus", [0, 0], "distinct"), ("evaluator_cpus", [-1], "distinct"),
    ("timer_slack_ns", -1, "timer_slack_ns"),
    ("evaluator_receive_priority", 5, "to priority (0)"),  # the control path time-shared: none above it
])
def test_bad_realtime_settings_are_refused_naming_the_key(key, value, needle):
    with pytest.raises(ConfigError) as exc:
        RunConfig().with_overrides({f"realtime.{key}": value})
    assert f"realtime.{key}" in str(exc.value) and needle in str(exc.value)


def test_the_defaults_are_off_and_round_trip():
    rt = RunConfig().realtime
    assert rt.priority == 0 and not rt.lock_memory and rt.cpus == ()
    assert all(not plan_for(role, rt).privileged for role in SERVICES)
    cfg = RunConfig().with_overrides({"realtime.priority": 80, "realtime.evaluator_priority": 70,
                                      "realtime.cpus": [1], "realtime.lock_memory": True})
    assert RunConfig.from_toml(cfg.to_toml()) == cfg


def test_the_control_path_and_the_evaluator_get_their_own_plans():
    rt = RealtimeConfig(priority=80, evaluator_priority=0, evaluator_nice=10, cpus=(0,), evaluator_cpus=(1,),
                        lock_memory=True)
    for role in ("plant", "proxy", "twin"):
        assert plan_for(role, rt) == Plan(role, 80, 0, (0,), True, rt.timer_slack_ns)
    assert plan_for("evaluator", rt) == Plan("evaluator", 0, 10, (1,), True, rt.timer_slack_ns)
    assert plan_for("evaluator", RealtimeConfig(priority=80, evaluator_priority=70, evaluator_nice=10)).nice == 0


def test_the_evaluator_s_receive_priority_lies_between_its_own_and_the_control_path_s():
    base = {"realtime.priority": 80, "realtime.evaluator_priority": 70}
    for bad in (60, 81):
        with pytest.raises(ConfigError) as exc:
            RunConfig().with_overrides({**base, "realtime.evaluator_receive_priority": bad})
        assert "realtime.evaluator_receive_priority" in str(exc.value) and "from evaluator_priority (70) to " \
            "priority (80)" in str(exc.value)
    rt = RunConfig().with_overrides({**base, "realtime.evaluator_receive_priority": 80}).realtime
    assert plan_for("evaluator", rt).receive_priority == 80 and "receive threads SCHED_FIFO priority 80" in \
        plan_for("evaluator", rt).describe()
    assert all(plan_for(role, rt).receive_priority == 0 for role in ("plant", "proxy", "twin"))
    timeshared = RealtimeConfig(priority=80, evaluator_receive_priority=50)  # the evaluator time-shared: allowed
    assert plan_for("evaluator", timeshared).privileged
    why = problem(plan_for("evaluator", timeshared), UNPRIVILEGED)
    assert "realtime.evaluator_receive_priority = 50" in why and "RLIMIT_RTPRIO is 0" in why


class Recorder(Syscalls):
    """The system calls apply makes, recorded (none made); ``fail``: the one that raises EPERM."""

    def __init__(self, fail: str | None = None) -> None:
        self.calls: list[tuple] = []
        self.fail = fail

    def _call(self, name: str, *args) -> None:
        if name == self.fail:
            raise PermissionError(1, "Operation not permitted")
        self.calls.append((name, *args))

    def set_fifo(self, tid, priority):
        self._call("fifo", tid, priority)

    def set_nice(self, tid, nice):
        self._call("nice", tid, nice)

    def set_cpus(self, tid, cpus):
        self._call("cpus", tid, cpus)

    def lock_memory(self):
        self._call("mlockall")

    def set_timer_slack(self, ns):
        self._call("slack", ns)

    def threads(self):
        return [11, 12]

    def thread_name(self, tid):
        return {11: "python", 12: "rx-0"}.get(tid, "")


def test_the_receive_threads_are_raised_by_name_and_a_refusal_is_one_line():
    from twinsync.transport.scheduling import raise_receive_threads

    rec = Recorder()
    assert raise_receive_threads(Plan("evaluator", 70, receive_priority=80), rec) == ["callback", "rx-0"]
    assert rec.calls == [("fifo", 0, 80), ("fifo", 12, 80)]  # the caller, then zenoh's; never the main thread
    with pytest.raises(SchedulingError) as exc:
        raise_receive_threads(Plan("evaluator", 70, receive_priority=80), Recorder("fifo"))
    assert "realtime.evaluator_receive_priority" in str(exc.value) and "\n" not in str(exc.value)


def test_apply_sets_every_thread_and_nothing_that_is_off():
    rec = Recorder()
    apply(Plan("plant", 80, 0, (0,), True, 1000), rec)
    assert rec.calls == [("slack", 1000), ("mlockall",), ("cpus", 11, (0,)), ("fifo", 11, 80), ("cpus", 12, (0,)),
                         ("fifo", 12, 80)]
    rec = Recorder()
    apply(Plan("evaluator", 0, 10), rec)
    assert rec.calls == [("nice", 11, 10), ("nice", 12, 10)]
    rec = Recorder()
    apply(plan_for("twin", RealtimeConfig(timer_slack_ns=0)), rec)
    assert rec.calls == []


@pytest.mark.parametrize(("fail", "needle"), [("fifo", "SCHED_FIFO priority 80 (realtime.priority)"),
                                              ("mlockall", "realtime.lock_memory"), ("cpus", "realtime.cpus")])
def test_a_refused_system_call_is_one_line_naming_the_setting(fail, needle):
    with pytest.raises(SchedulingError) as exc:
        apply(Plan("proxy", 80, 0, (0,), True, 1000), Recorder(fail))
    assert needle in str(exc.value) and "not permitted" in str(exc.value) and "\n" not in str(exc.value)


def test_what_the_host_does_not_permit_is_named_before_launching():
    fifo = RunConfig().with_overrides({"realtime.priority": 50})
    why = check(fifo, UNPRIVILEGED)
    assert "realtime.priority = 50" in why and "RLIMIT_RTPRIO is 0" in why
    assert check(replace_clock(fifo, "lockstep"), UNPRIVILEGED) is None  # never in lockstep
    assert check(fifo, HostGrants(1000, 1 << CAP_SYS_NICE, 0, 0, frozenset({0}))) is None  # the capability
    assert check(fifo, HostGrants(1000, 0, 50, 0, frozenset({0}))) is None  # or the rlimit
    assert check(fifo, HostGrants(0, 0, 0, 0, frozenset({0}))) is None  # or root
    locked = RunConfig().with_overrides({"realtime.lock_memory": True})
    assert "RLIMIT_MEMLOCK" in check(locked, UNPRIVILEGED)
    pinned = RunConfig().with_overrides({"realtime.evaluator_cpus": [7]})
    assert "realtime.evaluator_cpus names CPU 7" in check(pinned, UNPRIVILEGED)
    assert problem(plan_for("plant", pinned.realtime), UNPRIVILEGED) is None  # the control path is not pinned


def replace_clock(cfg: RunConfig, clock: str) -> RunConfig:
    from dataclasses import replace

    return replace(cfg, clock=clock)


def _setpriv() -> list[str] | None:
    """A command prefix running as nobody with RLIMIT_RTPRIO 0 and no capabilities, if this host has setpriv and
    we are root (else the test is skipped)."""
    if os.geteuid() != 0 or shutil.which("setpriv") is None:
        return None
    return ["setpriv", f"--reuid={NOBODY}", f"--regid={NOBODY}", "--clear-groups", "--inh-caps=-all",
            "--bounding-set=-all", "--"]


def test_up_refuses_sched_fifo_for_an_unprivileged_user_in_one_line(tmp_path):
    prefix = _setpriv()
    if prefix is None:
        pytest.skip("needs root and setpriv to run a child as an unprivileged user")
    env = {**os.environ, "HOME": "/tmp"}  # (the test's own folder is root's alone: nobody reads nothing there)

    def limit_rtprio() -> None:
        resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))

    log = tmp_path / "x.mcap"
    r = subprocess.run([*prefix, sys.executable, "-m", "twinsync.services.cli.main", "up", "--clock", "realtime",
                        "--duration", "1", "--set", "realtime.priority=50", "--log", str(log)],
                       capture_output=True, text=True, timeout=60, env=env, cwd="/tmp", preexec_fn=limit_rtprio)
    one_line_error(r, "realtime.priority = 50", "RLIMIT_RTPRIO is 0")
    assert not log.exists()
    # a service started by hand hits the kernel's refusal: one line, exit 2, before it opens a session
    r = subprocess.run([*prefix, sys.executable, "-m", "twinsync.services.single.plant", "--set",
                        "realtime.priority=50", "--listen", "tcp/127.0.0.1:0", "--insecure"], capture_output=True,
                       text=True,
                       timeout=60, env=env, cwd="/tmp", preexec_fn=limit_rtprio)
    one_line_error(r, "plant: error: cannot set SCHED_FIFO priority 50 (realtime.priority)", "not permitted")


def test_a_lockstep_run_ignores_the_realtime_section():
    r = twinsync("config", "show", "--clock", "lockstep", "--set", "realtime.priority=99")
    assert r.returncode == 0 and "priority = 99" in r.stdout


def _policy(pid: int) -> set[int]:
    """The scheduling policies of every thread of ``pid``."""
    out = set()
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            out.add(os.sched_getscheduler(int(tid)))
        except OSError:
            pass
    return out


def test_a_realtime_run_with_priority_on_runs_every_thread_sched_fifo(tmp_path, model_file):
    """The four services in real time with [realtime] on: while they run, every thread of the control path is
    SCHED_FIFO at its priority, the evaluator's at its own; the run completes."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except PermissionError:
        pytest.skip("SCHED_FIFO is not permitted here")
    cfg = in_fresh_namespace(RunConfig(clock="realtime").with_overrides(
        {"scenario.duration_s": 2.0, "realtime.priority": 10, "realtime.evaluator_priority": 5,
         "realtime.evaluator_receive_priority": 10}))
    mesh = mesh_flags(SERVICES)
    launcher = Launcher(colour=False)
    log = tmp_path / "rt.mcap"
    for name in SERVICES:
        launcher.start(name, argv_for(name, cfg, model=model_file, log=log, mesh=mesh))
    seen: dict[str, tuple[set[int], int]] = {}
    receive: dict[str, int] = {}  # the evaluator's threads once its receive threads are raised: name -> priority
    deadline = time.monotonic() + 60
    while (len(seen) < len(SERVICES) or not receive) and time.monotonic() < deadline:
        for name, child in launcher.children.items():
            if name not in seen and any("scheduling: SCHED_FIFO" in ln for ln in child.lines):
                pid = child.proc.pid
                seen[name] = (_policy(pid), os.sched_getparam(pid).sched_priority)
            if name == "evaluator" and not receive and any("receive threads (" in ln for ln in child.lines):
                receive = _priorities(child.proc.pid)
        time.sleep(0.05)
    codes = launcher.wait(60)
    assert set(codes.values()) == {0}, codes
    assert seen == {"plant": ({os.SCHED_FIFO}, 10), "proxy": ({os.SCHED_FIFO}, 10), "twin": ({os.SCHED_FIFO}, 10),
                    "evaluator": ({os.SCHED_FIFO}, 5)}
    # the evaluator's receive threads (zenoh's net-N and rx-N, and the callback thread) at the control path's
    # priority; its main thread stays at its own
    assert receive.pop("main") == 5
    assert any(n.startswith("rx-") for n in receive) and any(n.startswith("net-") for n in receive)
    assert all(p == 10 for n, p in receive.items() if n.startswith(("rx-", "net-"))), receive
    assert sum(p == 10 for n, p in receive.items() if not n.startswith(("rx-", "net-"))) == 1, receive  # callback


def _priorities(pid: int) -> dict[str, int]:
    """Each thread of ``pid`` by name (``main`` for the main thread; others named alike get a ``#tid``): its
    SCHED_FIFO priority."""
    out = {}
    for tid in map(int, os.listdir(f"/proc/{pid}/task")):
        try:
            name = "main" if tid == pid else open(f"/proc/{pid}/task/{tid}/comm").read().strip()
            out[name if name not in out else f"{name}#{tid}"] = os.sched_getparam(tid).sched_priority
        except OSError:
            pass
    return out
