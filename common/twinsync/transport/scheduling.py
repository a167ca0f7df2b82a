"""Real-time scheduling of a service, from the run's ``[realtime]`` section (:class:`twinsync.config.RealtimeConfig`).

:func:`plan_for` says what one service applies (its role: the control path -- plant, proxy, twin -- or the
evaluator): a SCHED_FIFO priority or a nice value, a CPU set, locked memory, a timer slack. :func:`problem` says,
from what the host grants (:class:`HostGrants`: root, capabilities, RLIMIT_RTPRIO, RLIMIT_MEMLOCK, the CPUs this
process may use), why a plan would not be permitted -- one line, before anything is launched -- and
:func:`apply` applies it to every thread of the calling process (threads started later inherit it: a shell applies
it before it opens its Zenoh session), raising :class:`SchedulingError` with one line if the kernel refuses.
The system calls go through :class:`Syscalls`, so a test can replace one (its failure) and see what is applied.

Only on the real-time clock: lockstep never changes scheduling (its numbers do not depend on time).
"""

from __future__ import annotations

import ctypes
import os
import resource
from dataclasses import dataclass, field
from pathlib import Path

from twinsync.config import RealtimeConfig, RunConfig
from twinsync.errors import SchedulingError

CONTROL_PATH = ("plant", "proxy", "twin")  # the roles on the control path; every other role is the evaluator's
CAP_IPC_LOCK, CAP_SYS_NICE = 14, 23  # capability bits (linux/capability.h)
PR_SET_TIMERSLACK = 29  # prctl option (linux/prctl.h)
MCL_CURRENT, MCL_FUTURE = 1, 2  # mlockall flags (sys/mman.h)
ZENOH_RECEIVE_THREADS = ("net-", "rx-")  # name prefixes of zenoh's runtime threads that read and route arrivals


@dataclass(frozen=True)
class Plan:
    """What one service applies at its start: SCHED_FIFO ``priority`` (0: time-shared at ``nice``), ``cpus``
    (empty: leave the affinity), ``lock_memory``, ``timer_slack_ns`` (0: the kernel's default); and, at its first
    arrival, ``receive_priority`` (SCHED_FIFO of its receive threads: :func:`raise_receive_threads`; 0: none)."""

    role: str
    priority: int = 0
    nice: int = 0
    cpus: tuple[int, ...] = ()
    lock_memory: bool = False
    timer_slack_ns: int = 0
    receive_priority: int = 0

    @property
    def privileged(self) -> bool:
        """Whether any part needs a permission (SCHED_FIFO, locked memory)."""
        return self.priority > 0 or self.receive_priority > 0 or self.lock_memory

    def describe(self) -> str:
        """One line: what the plan sets."""
        parts = [f"SCHED_FIFO priority {self.priority}" if self.priority else
                 f"time-shared{f' at nice {self.nice}' if self.nice else ''}"]
        if self.cpus:
            parts.append(f"CPUs {','.join(map(str, self.cpus))}")
        if self.lock_memory:
            parts.append("memory locked")
        if self.timer_slack_ns:
            parts.append(f"timer slack {self.timer_slack_ns} ns")
        if self.receive_priority:
            parts.append(f"receive threads SCHED_FIFO priority {self.receive_priority}")
        return ", ".join(parts)


def plan_for(role: str, rt: RealtimeConfig) -> Plan:
    """The plan of a service in ``role`` (``plant``, ``proxy``, ``twin``: the control path; else the evaluator)."""
    if role in CONTROL_PATH:
        return Plan(role, rt.priority, 0, rt.cpus, rt.lock_memory, rt.timer_slack_ns)
    return Plan(role, rt.evaluator_priority, 0 if rt.evaluator_priority else rt.evaluator_nice, rt.evaluator_cpus,
                rt.lock_memory, rt.timer_slack_ns, rt.evaluator_receive_priority)


@dataclass(frozen=True)
class HostGrants:
    """What this process may do: effective uid, effective capabilities (bit mask), RLIMIT_RTPRIO and RLIMIT_MEMLOCK
    soft limits (resource.RLIM_INFINITY: none), the CPUs it may run on."""

    euid: int
    capabilities: int
    rtprio_limit: int
    memlock_limit: int
    cpus: frozenset[int] = field(default_factory=frozenset)

    @classmethod
    def of_this_process(cls) -> HostGrants:
        cap = 0
        try:
            for line in Path("/proc/self/status").read_text().splitlines():
                if line.startswith("CapEff:"):
                    cap = int(line.split()[1], 16)
        except OSError:
            pass
        return cls(os.geteuid(), cap, resource.getrlimit(resource.RLIMIT_RTPRIO)[0],
                   resource.getrlimit(resource.RLIMIT_MEMLOCK)[0], frozenset(os.sched_getaffinity(0)))

    def has(self, capability: int) -> bool:
        return self.euid == 0 or bool(self.capabilities >> capability & 1)


def problem(plan: Plan, grants: HostGrants) -> str | None:
    """Why ``plan`` would not be permitted on this host (one line naming the key), or None."""
    for key, priority in ((f"realtime.{_prefix(plan)}priority", plan.priority),
                          ("realtime.evaluator_receive_priority", plan.receive_priority)):
        if priority and not grants.has(CAP_SYS_NICE) and (
                grants.rtprio_limit != resource.RLIM_INFINITY and grants.rtprio_limit < priority):
            return (f"{key} = {priority} (SCHED_FIFO) is not permitted: not root, no CAP_SYS_NICE and RLIMIT_RTPRIO "
                    f"is {grants.rtprio_limit} (run as root, `setcap cap_sys_nice+ep` the interpreter, or raise "
                    "rtprio in /etc/security/limits.conf); 0 turns it off")
    if plan.lock_memory and not grants.has(CAP_IPC_LOCK) and grants.memlock_limit != resource.RLIM_INFINITY:
        return ("realtime.lock_memory is not permitted: not root, no CAP_IPC_LOCK and RLIMIT_MEMLOCK is "
                f"{grants.memlock_limit} bytes, not unlimited (false turns it off)")
    if plan.cpus and grants.cpus and (missing := sorted(set(plan.cpus) - grants.cpus)):
        key = "realtime.cpus" if plan.role in CONTROL_PATH else "realtime.evaluator_cpus"
        return (f"{key} names CPU {', '.join(map(str, missing))}, not one this host lets the service use "
                f"({', '.join(map(str, sorted(grants.cpus)))})")
    return None


def check(cfg: RunConfig, grants: HostGrants | None = None, roles: tuple[str, ...] = (*CONTROL_PATH, "evaluator"),
          ) -> str | None:
    """Before launching: the first reason the run's scheduling is not permitted here, or None (lockstep: None)."""
    if cfg.clock != "realtime":
        return None
    grants = grants or HostGrants.of_this_process()
    for role in roles:
        if (why := problem(plan_for(role, cfg.realtime), grants)) is not None:
            return why
    return None


class Syscalls:
    """The system calls :func:`apply` makes (each on one thread id; 0: the calling thread)."""

    def set_fifo(self, tid: int, priority: int) -> None:
        os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))

    def set_nice(self, tid: int, nice: int) -> None:
        os.setpriority(os.PRIO_PROCESS, tid, nice)  # Linux: a thread's own nice value

    def set_cpus(self, tid: int, cpus: tuple[int, ...]) -> None:
        os.sched_setaffinity(tid, cpus)

    def lock_memory(self) -> None:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
            err = ctypes.get_errno()
            raise OSError(err, os.strerror(err))

    def set_timer_slack(self, ns: int) -> None:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(ns), 0, 0, 0) != 0:
            err = ctypes.get_errno()
            raise OSError(err, os.strerror(err))

    def threads(self) -> list[int]:
        """This process's thread ids."""
        try:
            return sorted(int(t) for t in os.listdir("/proc/self/task"))
        except OSError:
            return [0]

    def thread_name(self, tid: int) -> str:
        """A thread's name (its comm; "" when it is gone)."""
        try:
            return Path(f"/proc/self/task/{tid}/comm").read_text().strip()
        except OSError:
            return ""


def apply(plan: Plan, calls: Syscalls | None = None) -> None:
    """Apply ``plan`` to every thread of this process (later threads inherit it); the timer slack to the calling
    thread only (the one that sleeps to its due times; threads it starts inherit it). SchedulingError: one line."""
    calls = calls or Syscalls()
    what = ""
    try:
        if plan.timer_slack_ns:
            what = f"a timer slack of {plan.timer_slack_ns} ns"
            calls.set_timer_slack(plan.timer_slack_ns)
        if plan.lock_memory:
            what = "locked memory (realtime.lock_memory)"
            calls.lock_memory()
        for tid in calls.threads():
            if plan.cpus:
                what = f"CPUs {','.join(map(str, plan.cpus))} (realtime.{_prefix(plan)}cpus)"
                calls.set_cpus(tid, plan.cpus)
            if plan.priority:
                what = f"SCHED_FIFO priority {plan.priority} (realtime.{_prefix(plan)}priority)"
                calls.set_fifo(tid, plan.priority)
            elif plan.nice:
                what = f"nice {plan.nice} (realtime.evaluator_nice)"
                calls.set_nice(tid, plan.nice)
    except OSError as exc:
        hint = " (not root, no CAP_SYS_NICE, RLIMIT_RTPRIO too low, or a cgroup without a real-time budget)" if (
            "SCHED_FIFO" in what) else ""
        raise SchedulingError(f"cannot set {what}: {exc.strerror or exc}{hint}; 0 / false / [] turns it off") from None


def raise_receive_threads(plan: Plan, calls: Syscalls | None = None) -> list[str]:
    """Give the receive threads ``plan.receive_priority`` (SCHED_FIFO): the calling thread (zenoh-python's callback
    thread, on its first arrival: it stamps and queues each one) and zenoh's threads that read the links and route
    what they read (named ``net-N`` and ``rx-N``; they exist once a sample has come). The names of the threads
    raised; SchedulingError: one line."""
    calls = calls or Syscalls()
    raised = []
    try:
        calls.set_fifo(0, plan.receive_priority)
        raised.append("callback")
        for tid in calls.threads():
            if (name := calls.thread_name(tid)).startswith(ZENOH_RECEIVE_THREADS):
                calls.set_fifo(tid, plan.receive_priority)
                raised.append(name)
    except OSError as exc:
        raise SchedulingError(f"cannot set SCHED_FIFO priority {plan.receive_priority} "
                              f"(realtime.evaluator_receive_priority) on the receive threads: "
                              f"{exc.strerror or exc}; 0 turns it off") from None
    return raised


def _prefix(plan: Plan) -> str:
    return "" if plan.role in CONTROL_PATH else "evaluator_"


__all__ = ["CAP_IPC_LOCK", "CAP_SYS_NICE", "CONTROL_PATH", "HostGrants", "MCL_CURRENT", "MCL_FUTURE",
           "PR_SET_TIMERSLACK", "Plan", "SchedulingError", "Syscalls", "ZENOH_RECEIVE_THREADS", "apply", "check",
           "plan_for", "problem", "raise_receive_threads"]
