"""Start the four services as processes of their own, relay their output with readable prefixes, and stop them all
cleanly.

Each service is forked from a fork server (``twinsync.services.runtime.fork_server``: one process that imported what
every
service imports, and never opened a Zenoh session, so a fork is safe), or -- with ``$TWINSYNC_FORK_SERVER=off``, off
Linux, or for anything else than a twinsync service -- started as a fresh interpreter (``subprocess.Popen``). Either
way a service is its own process and process group, outside the launcher's session, with the environment and argv
given here.

Our own small launcher rather than honcho: it has to compute per-run values first (free ports for the
loopback mesh, the identified model, the log path) and pass them as flags, tear down in a defined order
with a deadline, and run unchanged inside tests. Each child gets its own process group, so a
Ctrl-C reaches the launcher only, which forwards SIGTERM to every group, waits, and SIGKILLs stragglers.

Restart policy (``restart``): ``None`` (the default for commands other than ``up``) stops everything when one
child fails. ``"on-failure"`` restarts a cloud service (proxy, twin, evaluator) that ended with an error or was
killed, with the same argv, after a short back-off and at most ``max_restarts`` times; ``"never"`` leaves it
down and says so in one line. Under either policy the plant is never stopped for a cloud service; a plant that
dies ends the run (said in one line, the others are stopped). A child that ended with exit 2 (bad input: it
would fail the same way again) is not restarted; nor is one that ended with exit 3 (it ended by itself, saying
the run is incomplete: e.g. a peer it needs stayed gone). A cloud service that ended with exit 3 saying it cannot
write its log (:data:`twinsync.errors.LOG_WRITE_FAILED`: a full disk, an I/O error) ends the run too: nothing more
of it can be kept (``log_failure`` holds its line).
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from twinsync.config import RunConfig
from twinsync.diagnostics.bytecode import with_bytecode_cache
from twinsync.services.cli.progress import Progress
from twinsync.services.runtime import fork_server
from twinsync.services.runtime.fork_server import ForkedProcess, ForkServer

if TYPE_CHECKING:  # (imported when used: `twinsync up --help` starts without zenoh and numpy)
    from twinsync.transport.zenoh_session import Mesh

COLOURS = {"plant": "32", "proxy": "33", "twin": "36", "evaluator": "35"}
SERVICES = ("evaluator", "twin", "proxy", "plant")  # start order (any order works; consumers first is quickest)
CLOUD = ("proxy", "twin", "evaluator")  # the services a restart policy applies to (never the plant)
RESTART_POLICIES = ("on-failure", "never")
MAX_RESTARTS = 3  # per service and run
RESTART_BACKOFF_S = 0.5  # s between a cloud service's end and its restart
RESTART_PEER_GRACE_S = 30.0  # s a service waits for a peer that is gone, under --restart on-failure (a restart
#                              takes seconds on a busy host: Python and its imports)
BAD_INPUT_EXIT = 2


# glibc: a fixed mmap threshold (setting it turns off the dynamic one) returns large transient buffers (a chunk's
# compression, Zenoh's batches) to the system when freed, instead of leaving the heap to grow around them: the
# evaluator's RSS over a 100 Hz soak rose 0.52 MB/min without it, 0.27 with it (bench/bench_soak.py, 120 s).
# OpenBLAS (numpy's BLAS) single-threaded: its thread pool, started at numpy's import, cost every service ~70 ms of
# wall (15-20 ms of CPU) at start-up, four services on 2 cores; the services' matrices are 2x2 to 4x4, far below the
# size OpenBLAS would split across threads, so the numbers are the same.
# The caller's environment wins.
SERVICE_ENV = {"MALLOC_MMAP_THRESHOLD_": "131072", "OPENBLAS_NUM_THREADS": "1"}


def service_env(env: dict[str, str] | None = None) -> dict[str, str]:
    """A service's environment: :data:`SERVICE_ENV` under the caller's, unbuffered output, ``env`` on top."""
    return with_bytecode_cache({**SERVICE_ENV, **os.environ, "PYTHONUNBUFFERED": "1", **(env or {})})


@dataclass
class Child:
    name: str
    proc: subprocess.Popen | ForkedProcess
    lines: list[str] = field(default_factory=list)
    argv: list[str] = field(default_factory=list)
    env: dict[str, str] | None = None
    restarts: int = 0  # times this service was restarted
    exits: list[int] = field(default_factory=list)  # the exit codes of its earlier runs (restarted ones)
    spawned_ns: int = 0  # Unix ns just before its (last) process was spawned
    exited_ns: int | None = None  # Unix ns when the launcher saw that process end (None: running)
    relay: threading.Thread | None = None  # the thread relaying its (last) process's output


PROGRESS = re.compile(r"^progress samples (\d+)/(\d+)(?: \| (.*))?$")


def _relay(child: Child, colour: bool, out, progress: Progress | None, ended: threading.Event) -> None:
    """Prefix each line of a child with its name (once: a service's own "name: " is dropped); a service's
    ``progress samples i/n | ...`` lines go to the progress display, when there is one. At the end of its output
    it waits for the process and sets ``ended`` (the launcher's wait wakes at once, never a poll period later)."""
    width = 9
    tag = f"{child.name:<{width}}|"
    if colour:
        tag = f"\x1b[{COLOURS.get(child.name, '37')}m{tag}\x1b[0m"
    proc = child.proc  # (a restart gives the child a new process, and a new relay)
    assert proc.stdout is not None
    own = f"{child.name}: "
    try:
        _relay_lines(child, proc.stdout, tag, own, out, progress)
    finally:
        proc.wait()
        if child.proc is proc:
            child.exited_ns = time.time_ns()
        ended.set()


def _relay_lines(child: Child, stdout, tag: str, own: str, out, progress: Progress | None) -> None:
    """Each line of ``stdout`` until its end: kept, and to the progress display or ``out`` (:func:`_relay`)."""
    for line in stdout:
        child.lines.append(line)
        text = line.removeprefix(own)
        m = PROGRESS.match(text.rstrip("\n")) if progress is not None else None
        if m:
            progress.update(int(m.group(1)), int(m.group(2)), m.group(3) or "")
        elif progress is not None:
            progress.print(f"{tag} {text}")
        else:
            out.write(f"{tag} {text}")
            out.flush()


class Launcher:
    """Runs named service commands; ``stop()`` ends every process group within ``grace_s``."""

    def __init__(self, grace_s: float = 4.0, colour: bool | None = None, out=None, progress: Progress | None = None,
                 restart: str | None = None, max_restarts: int = MAX_RESTARTS, backoff_s: float = RESTART_BACKOFF_S,
                 fork: bool | None = None):
        if restart is not None and restart not in RESTART_POLICIES:
            raise ValueError(f"restart policy {restart!r} is not one of {', '.join(RESTART_POLICIES)}")
        self.restart, self.max_restarts, self.backoff_s = restart, int(max_restarts), float(backoff_s)
        self.left_down: dict[str, int] = {}  # cloud services that ended with an error and stay down: exit code
        self.timed_out = False  # the run was stopped at wait()'s timeout
        self.stopped_by: int | None = None  # the signal that stopped the run (SIGINT or SIGTERM), if one did
        self.log_failure: str | None = None  # the line of a service that could not write its log (the run ended)
        self.events: list[str] = []  # the launcher's one-line notes (restarts, services left down)
        self._due: dict[str, float] = {}  # restarts waiting for their back-off: monotonic time due
        self.children: dict[str, Child] = {}
        self.grace_s = grace_s
        self.out = out or sys.stdout  # where the children's prefixed lines go
        self.progress = progress
        self.colour = self.out.isatty() if colour is None else colour
        self._threads: list[threading.Thread] = []
        self._ended = threading.Event()  # set by a relay thread when its child's process ended
        self.fork = fork_server.enabled() if fork is None else bool(fork)  # fork services from a fork server
        self.fork_server: ForkServer | None = None  # started with the first service, ended with the run
        self.fork_servers: list[ForkServer] = []  # every one this launcher started (a benchmark reads their pids)

    @property
    def signal_exit(self) -> int:
        """The shell's exit code of a run stopped by a signal: 128 + its number (130 for Ctrl-C, 143 for SIGTERM)."""
        return 128 + (self.stopped_by if self.stopped_by is not None else int(signal.SIGINT))

    def start(self, name: str, argv: list[str], env: dict[str, str] | None = None) -> Child:
        spawned_ns = time.time_ns()
        child = Child(name, self._spawn(argv, env), argv=list(argv), env=env, spawned_ns=spawned_ns)
        self.children[name] = child
        self._relay(child)
        return child

    def _spawn(self, argv: list[str], env: dict[str, str] | None) -> subprocess.Popen | ForkedProcess:
        """A service forked from the fork server (started with the first), else a fresh interpreter."""
        full = service_env(env)
        if self.fork and fork_server.forkable(argv, full, service_env()) is None:
            if self.fork_server is None:
                self.fork_server = ForkServer(service_env())
                self.fork_servers.append(self.fork_server)
            proc = self.fork_server.spawn(argv, full)
            if proc is not None:
                return proc
            if self.fork_server.ready is False:
                self.fork = False  # once: the rest start fresh too
                self.say(f"fork server: {self.fork_server.why}; starting the services as fresh interpreters")
        return subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                text=True, bufsize=1, start_new_session=True, env=full)

    def close(self) -> None:
        """End the fork server (after the run: the services it forked are not affected); the next start makes a
        new one."""
        server, self.fork_server = self.fork_server, None
        if server is not None:
            server.close()

    def _relay(self, child: Child) -> None:
        th = threading.Thread(target=_relay, args=(child, self.colour, self.out, self.progress, self._ended),
                              daemon=True)
        th.start()
        child.relay = th
        self._threads.append(th)

    def say(self, line: str) -> None:
        """One line of the launcher's own (also kept in ``events``)."""
        self.events.append(line)
        text = f"launcher: {line}"
        if self.progress is not None:
            self.progress.print(text + "\n")
        else:
            self.out.write(text + "\n")
            self.out.flush()

    def _respawn(self, child: Child) -> None:
        """Start a child again with its argv (the output keeps going to the same lines)."""
        child.exits.append(child.proc.returncode)
        child.restarts += 1
        child.spawned_ns, child.exited_ns = time.time_ns(), None
        child.proc = self._spawn(child.argv, child.env)
        self._relay(child)

    def _policy(self, codes: dict[str, int | None]) -> bool:
        """Apply the restart policy to the children that ended; True if the run must end now (the plant died)."""
        from twinsync.services.runtime.shell import INCOMPLETE_EXIT

        now = time.monotonic()
        for name, due in list(self._due.items()):
            if now >= due:
                del self._due[name]
                child = self.children[name]
                self._respawn(child)
                codes[name] = None
        for name, code in codes.items():
            if code == INCOMPLETE_EXIT and name in CLOUD and self.log_failure is None \
                    and (line := _log_failure(self.children[name])) is not None:
                self.log_failure = line
                self.say(f"the {name} cannot write its log (exit {code}); the run ends")
                return True
            if code in (None, 0, INCOMPLETE_EXIT) or name in self._due or name in self.left_down:
                continue  # running, done, or ended by itself saying the run is incomplete (e.g. a peer is gone)
            child = self.children[name]
            plant = self.children.get("plant")
            if name not in CLOUD:
                self.say(f"the {name} exited with {_how(code)}; the run ends")
                return True
            over = plant is not None and plant.proc.poll() is not None  # the run is over: nothing to rejoin
            if (self.restart == "on-failure" and code != BAD_INPUT_EXIT and child.restarts < self.max_restarts
                    and not over):
                self.say(f"the {name} exited with {_how(code)}; restarting it ({child.restarts + 1}/"
                         f"{self.max_restarts}) in {self.backoff_s:g} s")
                self._due[name] = now + self.backoff_s
            else:
                why = ("--restart never" if self.restart == "never" else "bad input" if code == BAD_INPUT_EXIT
                       else "the plant has finished" if over else f"{self.max_restarts} restarts already")
                self.say(f"the {name} exited with {_how(code)}; leaving it down ({why}); the run goes on without it")
                self.left_down[name] = code
        return False

    def poll(self) -> bool:
        """One look at the children (the restart policy applied): True when the run is over (every child
        ended and none waits for a restart, or -- with a policy -- the plant died, when the rest are stopped;
        without one, a child failed, when the rest are stopped)."""
        codes = {n: c.proc.poll() for n, c in self.children.items()}
        if self.restart is not None:
            if self._policy(codes):
                self.stop()
                return True
            return all(v is not None for v in codes.values()) and not self._due
        if all(v is not None for v in codes.values()):
            return True
        if any(v not in (None, 0) for v in codes.values()):
            failed = [n for n, v in codes.items() if v not in (None, 0)]
            self.say(f"{', '.join(failed)} exited with an error; stopping the others")
            self.stop()
            return True
        return False

    def wait(self, timeout_s: float | None = None) -> dict[str, int | None]:
        """Wait until every child ended or one failed (then stop the rest; with a restart policy: restart or
        leave down a cloud service, stop the rest when the plant died); return exit codes (each service's last
        run's)."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            self._ended.clear()  # (before the look: an end after it wakes the wait below at once)
            if self.poll():
                break
            if deadline is not None and time.monotonic() > deadline:
                self.timed_out = True
                self.say("run timed out; stopping everything")
                self.stop()
                break
            self._ended.wait(0.05)  # a child's end, or the next look (a restart's back-off, the deadline)
        for th in self._threads:
            th.join(timeout=2.0)
        self.close()
        return {n: c.proc.poll() for n, c in self.children.items()}

    def stop(self) -> None:
        """SIGTERM every process group, wait up to grace_s, then SIGKILL what is left."""
        for c in self.children.values():
            if c.proc.poll() is None:
                try:
                    os.killpg(c.proc.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + self.grace_s
        for c in self.children.values():
            left = max(0.0, deadline - time.monotonic())
            try:
                c.proc.wait(timeout=left)
            except subprocess.TimeoutExpired:
                self.say(f"{c.name} did not stop in {self.grace_s:g} s; killing it")
                try:
                    os.killpg(c.proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                c.proc.wait()
        self.close()


def _log_failure(child: Child) -> str | None:
    """The line in which an ended child said it cannot write its log (:data:`~twinsync.errors.LOG_WRITE_FAILED`),
    None if it did not (its output read to the end first)."""
    from twinsync.errors import LOG_WRITE_FAILED

    if child.relay is not None:
        child.relay.join(timeout=2.0)
    return next((line.strip() for line in reversed(child.lines[-20:]) if LOG_WRITE_FAILED in line), None)


def _how(code: int) -> str:
    """An exit code in words: ``exit 3`` or ``SIGKILL``."""
    if code < 0:
        try:
            return signal.Signals(-code).name
        except ValueError:
            return f"signal {-code}"
    return f"exit {code}"


def mesh_flags(services: list[str], mesh: Mesh | None = None) -> dict[str, list[str]]:
    """--listen/--connect flags of a full mesh for the named services: ``mesh`` (endpoints anywhere, e.g. one
    per host), or a fresh loopback one."""
    from twinsync.transport.zenoh_session import loopback_mesh

    mesh = mesh if mesh is not None else loopback_mesh(services)
    out = {}
    for s in services:
        st = mesh.settings(s)
        out[s] = [f for ep in st.listen for f in ("--listen", ep)] + [f for ep in st.connect for f in ("--connect", ep)]
    return out


def listen_endpoint(flags: list[str]) -> str:
    """The endpoint a service's mesh flags (:func:`mesh_flags`) have it listen on."""
    return flags[flags.index("--listen") + 1]


def run_all(commands: dict[str, list[str]], timeout_s: float | None = None, out=None,
            progress: Progress | None = None, restart: str | None = None,
            max_restarts: int = MAX_RESTARTS, launcher: Launcher | None = None) -> dict[str, int | None] | None:
    """Start the named commands, wait for all of them; on SIGINT/SIGTERM stop them all, note the signal in the
    launcher's ``stopped_by`` and return None.
    The children's output goes to ``out`` (default stdout; stderr keeps stdout clean for --json), or through
    ``progress``, which also shows the evaluator's live line. ``restart``: the policy (:class:`Launcher`);
    the codes returned are each service's last run's. ``launcher``: one made by the caller (to read its
    ``events`` and ``left_down`` afterwards)."""
    launcher = launcher or Launcher(out=out, progress=progress, restart=restart, max_restarts=max_restarts)

    def on_signal(signum, _frame):
        launcher.stopped_by = signum
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, on_signal)
    try:
        for name, argv in commands.items():
            launcher.start(name, argv)
        return launcher.wait(timeout_s)
    except KeyboardInterrupt:
        if launcher.stopped_by is None:  # Python's own SIGINT handler: Ctrl-C
            launcher.stopped_by = int(signal.SIGINT)
        launcher.say("interrupted; stopping the services")
        launcher.stop()
        return None
    finally:
        signal.signal(signal.SIGTERM, old)


def write_config(cfg: RunConfig, folder: Path) -> Path:
    """The run's configuration as the file every service reads (``<namespace>-<arch>.toml`` in ``folder``), written
    whole then renamed into place: a service that reads it while it is written again (the same run's, started a
    moment before: a forked service reads it within milliseconds) sees the whole file, never an empty one."""
    path = Path(folder) / f"{cfg.namespace}-{cfg.twin.arch}.toml"
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    tmp.write_text(cfg.to_toml())
    tmp.replace(path)
    return path


SECRET_FILE = "run.secret"  # the run secret's name beside a run's configuration


def run_secret(folder: Path, secret: bytes | None = None) -> Path:
    """The run secret in ``folder`` (:data:`SECRET_FILE`, mode 0600, :func:`twinsync.wire.auth.write_secret`), made
    now if there is none (``secret``, default a new one): the run's services (every one given this folder's) share
    it. ``folder`` is the run's own and private (``twinsync up``'s is a fresh 0700 temporary folder)."""
    from twinsync.wire.auth import write_secret

    path = Path(folder) / SECRET_FILE
    try:
        write_secret(path, secret)
    except FileExistsError:
        pass
    return path


def live_flags(live: str | None, wait_s: float | None, ready_timeout: float | None) -> tuple[list[str], float | None]:
    """The evaluator's ``--live`` / ``--live-wait`` flags, and every service's ready timeout: with a hold, the
    ``wait_s`` more than the default 30 s (the others wait for the evaluator, which announces itself after it)."""
    if live is None:
        return [], ready_timeout
    if wait_s is None:
        return ["--live", live], ready_timeout
    return ["--live", live, "--live-wait", str(wait_s)], (ready_timeout or 30.0) + wait_s


def service_commands(*, config: Path, model: Path, log: Path, source: str = "", evaluator_json: bool = False,
                     ready_timeout: float | None = None, services: tuple[str, ...] = SERVICES,
                     mesh: dict[str, list[str]] | None = None, live: str | None = None,
                     live_wait: float | None = None, peer_grace: float | None = None, run_id: str | None = None,
                     secret: Path | None = None, insecure: bool = False) -> dict[str, list[str]]:
    """The argv (``python -m twinsync.services.<name> ...``) of each service of one run: every one reads the same
    configuration file and run secret (``secret``; default: :func:`run_secret` beside the configuration;
    ``insecure``: none, ``--insecure``, a benchmark's comparison); the twin and evaluator the same model; a fresh
    loopback mesh (or the ``mesh`` given); ``live`` ([HOST:]PORT) has the evaluator serve the run to Foxglove
    (``live_wait`` s: held until a viewer subscribes, :func:`live_flags`);
    ``peer_grace`` (s): how long a service waits for a peer it needs that is gone (longer than a restart takes,
    under a restart policy); ``run_id``: the run's id, given to every service (a restarted evaluator then writes
    the next segment of its log)."""
    mesh = mesh if mesh is not None else mesh_flags(list(services))
    live_argv, ready_timeout = live_flags(live, live_wait, ready_timeout)
    auth = ["--insecure"] if insecure else ["--secret", str(run_secret(Path(config).parent) if secret is None
                                                           else secret)]
    run = (["--config", str(config), *auth]
           + (["--ready-timeout", str(ready_timeout)] if ready_timeout is not None else [])
           + (["--peer-grace", str(peer_grace)] if peer_grace is not None else [])
           + (["--run-id", run_id] if run_id is not None else []))
    own = {
        "plant": [],
        "proxy": [],
        "twin": ["--model", str(model)],
        "evaluator": ["--model", str(model), "--log", str(log)]
                     + (["--source", source] if source else []) + (["--json"] if evaluator_json else [])
                     + live_argv,
    }
    return {s: [sys.executable, "-m", f"twinsync.services.single.{s}", *own[s], *run, *mesh[s]] for s in services}
