"""A fork server for the services: one process imports what every service imports (numpy, msgspec, zenoh's module,
the run configuration, the service runtime) once, then forks each service from there instead of starting a fresh
interpreter for it.

Why: a service's start is CPU-bound -- ~210-270 ms of imports each, four services on 2 cores (the start-up
timeline of ``bench/bench_services.py``). Forked, the common part is paid once and the services import only their
own modules, in parallel.

Zenoh and fork: a child forked after a Zenoh *session* was opened hangs, and an inherited session delivers nothing
(``shared/notes``). The server opens none: it imports zenoh's module only (no runtime, no thread: checked before
every fork, see :func:`fork_unsafe`), and each child opens its own session after the fork, as a fresh process does.

What a forked service is like: a process of its own -- own pid and process group (in the server's session, which has
no terminal), stdin /dev/null, stdout and stderr into the pipe the launcher reads -- with the environment the launcher
gives it and its own argv as its command line (``ps``, ``/proc/<pid>/cmdline``: setproctitle). Its module runs as
``__main__`` (as ``python -m`` does), its exit the usual one less the teardown (threads joined, atexit, streams
flushed, then ``os._exit``), and the server, which reaps it, reports its exit status to the launcher. Its CPU time
counts from the fork (the shared imports are the server's).

What is not forked: anything but ``<this python> -m twinsync.services.<name>``; a child whose environment differs
from the server's in a variable the interpreter, the C library or BLAS read once at a process's start
(:data:`STARTUP_VARIABLES`); every child when ``$TWINSYNC_FORK_SERVER`` is ``off``, off Linux, or when the server
refused or ended. Those start as fresh interpreters (``subprocess.Popen``).

Protocol (a ``SOCK_SEQPACKET`` socket pair, one JSON object a message): the server says ``{"ready": bool, "why"}``
once its imports are done; the launcher asks ``{"argv", "env", "cwd"}`` with the child's output pipe attached
(``SCM_RIGHTS``); the server answers ``{"pid"}`` (or ``{"refused": why}``) and later ``{"exit": pid, "status"}``
(a wait status). The server ends when the launcher's end closes (its children live on: they are not its to stop).
"""

from __future__ import annotations

import argparse
import atexit
import gc
import importlib
import io
import json
import os
import queue
import re
import select
import signal
import socket
import subprocess
import sys
import threading
import time
import traceback
from collections.abc import Sequence
from typing import NoReturn

FORK_SERVER_ENV = "TWINSYNC_FORK_SERVER"  # "off": every service starts as a fresh interpreter
MODULE = "twinsync.services.runtime.fork_server"
SERVED_PREFIX = "twinsync.services."  # ``python -m <this>...``: the modules a forked child may run

#: What the server imports once: what every service imports (the four services' imports in common), and the run
#: log's modules (mcap's writer among them), which the evaluator -- the service with the most to import, the last
#: to be ready -- needs (as do the fleet's evaluator and replay): ~45 ms of its start-up, not in parallel with
#: anything when it is the last. The rest each service imports after the fork (plant, proxy ~6 ms, twin ~16 ms),
#: in parallel. zenoh's module only: no session, no runtime.
PRELOAD = ("numpy", "msgspec", "zenoh", "twinsync.config", "twinsync.wire.messages", "twinsync.sysid.model",
           "twinsync.link.netem", "twinsync.services.cli.run_args", "twinsync.services.runtime.shell",
           "twinsync.logs.run_log")

#: Environment variables read once when a process starts (the interpreter's ``PYTHON*``, glibc's ``MALLOC_*`` and
#: tunables, the dynamic loader's ``LD_*``, BLAS and OpenMP thread counts): a child whose value differs from the
#: server's cannot be forked from it and starts fresh.
STARTUP_VARIABLES = re.compile(r"^(PYTHON|MALLOC_|GLIBC_TUNABLES$|LD_|OPENBLAS_|OMP_|MKL_|NUMEXPR_)")

MAX_MESSAGE = 1 << 20  # bytes: the largest request the server reads (argv and environment)
READY_TIMEOUT_S = 120.0  # s the launcher waits for the server's answer (its imports: ~0.2 s quiet, seconds busy)
ORPHAN_EXIT = 1  # the exit code a child gets when the server ended before it (its status is lost): a failure


def enabled(env: dict[str, str] | None = None) -> bool:
    """Whether services are forked: Linux, and ``$TWINSYNC_FORK_SERVER`` is not ``off``."""
    value = (os.environ if env is None else env).get(FORK_SERVER_ENV, "on").strip().lower()
    return sys.platform == "linux" and value not in ("off", "0", "no", "false")


def forkable(argv: Sequence[str], env: dict[str, str], server_env: dict[str, str]) -> str | None:
    """Why ``argv`` with ``env`` cannot be forked from a server started with ``server_env`` (None: it can)."""
    if len(argv) < 3 or argv[0] != sys.executable or argv[1] != "-m" or not argv[2].startswith(SERVED_PREFIX):
        return "not a twinsync service of this interpreter"
    for key in sorted(set(env) | set(server_env)):
        if STARTUP_VARIABLES.match(key) and env.get(key) != server_env.get(key):
            return f"${key} differs from the fork server's (read at a process's start)"
    return None


def fork_unsafe() -> str | None:
    """Why this process must not fork a service now (None: it may): more than one thread (a Zenoh runtime, a BLAS
    pool: the child would have their state but not their threads)."""
    try:
        tasks = len(os.listdir("/proc/self/task"))
    except OSError:
        tasks = threading.active_count()
    if tasks != 1:
        return f"the fork server has {tasks} threads"
    return None


# -- the launcher's end ---------------------------------------------------------------------------------------------

class ForkedProcess:
    """A forked service as the launcher sees it: the parts of ``subprocess.Popen`` it uses (``pid``, ``args``,
    ``stdout``, ``returncode``, ``poll``, ``wait``, ``send_signal``, ``terminate``, ``kill``). Its exit status comes
    from the server, which reaps it."""

    def __init__(self, pid: int, args: list[str], stdout: io.TextIOBase) -> None:
        self.pid, self.args, self.stdout = pid, args, stdout
        self.returncode: int | None = None
        self._done = threading.Event()

    def _ended(self, code: int) -> None:
        self.returncode = code
        self._done.set()

    def poll(self) -> int | None:
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        if not self._done.wait(timeout):
            raise subprocess.TimeoutExpired(self.args, timeout)
        assert self.returncode is not None
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.returncode is None:
            try:
                os.kill(self.pid, sig)
            except ProcessLookupError:
                pass

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


class ForkServer:
    """The launcher's end of a fork server: started at once (its imports run while the launcher goes on);
    :meth:`spawn` forks a service from it; :meth:`close` ends it. ``env``: the server's environment, the one a
    service would get without overrides."""

    def __init__(self, env: dict[str, str]) -> None:
        self.env = dict(env)
        self.spawned_ns = time.time_ns()  # Unix ns just before its process was started
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", MODULE, "--fd", str(theirs.fileno())], pass_fds=[theirs.fileno()],
                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, start_new_session=True, env=self.env)
        finally:
            theirs.close()
        self._sock = ours
        self._replies: queue.Queue[dict | None] = queue.Queue()
        self._table = threading.Lock()  # the table of forked processes (the reader thread and spawn share it)
        self._procs: dict[int, ForkedProcess] = {}
        self._early: dict[int, int] = {}  # pid -> exit code, for an exit read before spawn saw its pid
        self._asking = threading.Lock()  # one request at a time
        self.ready: bool | None = None  # None until the server's first word; False: it refused (``why``)
        self.why: str | None = None
        self._open = True
        self._reader = threading.Thread(target=self._read, name="fork-server", daemon=True)
        self._reader.start()

    @property
    def pid(self) -> int:
        return self.proc.pid

    def spawn(self, argv: list[str], env: dict[str, str], cwd: str | None = None) -> ForkedProcess | None:
        """Fork ``argv`` (``python -m twinsync.services.<name> ...``) with ``env``; None if the server cannot
        (:func:`forkable`, it refused, it ended): then the caller starts it as a fresh interpreter."""
        if forkable(argv, env, self.env) is not None:
            return None
        with self._asking:
            if not self._await_ready():
                return None
            r, w = os.pipe()
            try:
                request = json.dumps({"argv": list(argv), "env": env, "cwd": cwd or os.getcwd()}).encode()
                socket.send_fds(self._sock, [request], [w])
            except OSError:  # the server ended, or the request is larger than a message
                os.close(r)
                return None
            finally:
                os.close(w)
            reply = self._reply()
            if reply is None or "pid" not in reply:
                os.close(r)
                return None
            proc = ForkedProcess(int(reply["pid"]), list(argv), open(r, encoding=None, errors=None))
            with self._table:
                self._procs[proc.pid] = proc
                if proc.pid in self._early:
                    proc._ended(self._early.pop(proc.pid))
            return proc

    def _await_ready(self) -> bool:
        if self.ready is None:
            word = self._reply()
            self.ready = bool(word and word.get("ready"))
            self.why = None if self.ready else (word or {}).get("why") or "the fork server ended"
        return self.ready and self._open

    def _reply(self) -> dict | None:
        try:
            return self._replies.get(timeout=READY_TIMEOUT_S)
        except queue.Empty:  # a server this slow is stuck: no more requests (a late answer would be another's)
            self._open = False
            return None

    def _read(self) -> None:
        """The server's messages: answers to the queue, exits to their processes; at its end, the processes it
        still served are watched until they end (their status is lost: :data:`ORPHAN_EXIT`)."""
        while True:
            try:
                data = self._sock.recv(MAX_MESSAGE)
            except OSError:
                data = b""
            if not data:
                break
            msg = json.loads(data)
            if "exit" in msg:
                code = os.waitstatus_to_exitcode(int(msg["status"]))
                with self._table:
                    proc = self._procs.pop(int(msg["exit"]), None)
                    if proc is None:
                        self._early[int(msg["exit"])] = code
                if proc is not None:
                    proc._ended(code)
            else:
                self._replies.put(msg)
        self._open = False
        self._replies.put(None)
        with self._table:
            orphans, self._procs = list(self._procs.values()), {}
        for proc in orphans:
            threading.Thread(target=_watch_orphan, args=(proc,), daemon=True).start()

    def close(self) -> None:
        """End the server (the services it forked go on); reap it."""
        if self._sock.fileno() >= 0:
            try:
                self._sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        try:
            self.proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._reader.join(timeout=2.0)
        self._sock.close()


def _watch_orphan(proc: ForkedProcess) -> None:
    """Wait for a forked process whose server ended (it is init's child now): its end, status unknown."""
    try:
        fd = os.pidfd_open(proc.pid)
    except OSError:  # ended already
        proc._ended(ORPHAN_EXIT)
        return
    try:
        select.select([fd], [], [])
    finally:
        os.close(fd)
    proc._ended(ORPHAN_EXIT)


# -- the server -----------------------------------------------------------------------------------------------------

def _send(sock: socket.socket, msg: dict) -> None:
    sock.send(json.dumps(msg).encode())


def _reap(sock: socket.socket) -> None:
    """Every ended child: its wait status to the launcher."""
    while True:
        try:
            pid, status = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            return
        if pid == 0:
            return
        try:
            _send(sock, {"exit": pid, "status": status})
        except OSError:
            pass


def _child(request: dict, out_fd: int) -> NoReturn:
    """In the forked child: become the service (own session, stdio, environment, title), run its module as
    ``__main__``, exit as Python would."""
    code = 1
    try:
        signal.set_wakeup_fd(-1)
        signal.signal(signal.SIGCHLD, signal.SIG_DFL)
        signal.signal(signal.SIGINT, signal.default_int_handler)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        os.setpgid(0, 0)  # its own process group (the server does it too, so it holds before the launcher hears of it)
        null = os.open(os.devnull, os.O_RDONLY)
        os.dup2(null, 0)
        os.dup2(out_fd, 1)
        os.dup2(out_fd, 2)
        os.closerange(3, os.sysconf("SC_OPEN_MAX"))  # the server's socket and pipes: none of the service's
        os.chdir(request["cwd"])
        os.environ.clear()
        os.environ.update(request["env"])
        argv = request["argv"]
        import setproctitle

        import twinsync.services

        setproctitle.setproctitle(" ".join(argv))
        twinsync.services.PYTHON_UP_NS = time.time_ns()  # this process's start, for the start-up timeline
        gc.enable()
        code = _run_module(argv[2], argv[3:])
    except BaseException:  # noqa: B036 (whatever happens, the child must not return into the server's loop)
        try:
            traceback.print_exc()
        except BaseException:  # noqa: B036
            pass
    finally:
        os._exit(code)


def _run_module(module: str, args: list[str]) -> int:
    """``python -m module args...`` in this process: its exit code, the interpreter's exit steps taken."""
    import runpy

    sys.argv = [module, *args]
    code = 0
    try:
        runpy.run_module(module, run_name="__main__", alter_sys=True)
    except SystemExit as exc:
        code = _exit_code(exc.code)
    except KeyboardInterrupt:
        traceback.print_exc()
        code = 128 + signal.SIGINT
    except BaseException:  # noqa: B036 (as the interpreter does with an uncaught exception)
        traceback.print_exc()
        code = 1
    shutdown = getattr(threading, "_shutdown", None)  # the interpreter's own exit step: join non-daemon threads
    if shutdown is not None:
        shutdown()
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    return code


def _exit_code(value) -> int:
    """``sys.exit(value)``'s exit status, as the interpreter computes it."""
    if value is None:
        return 0
    if isinstance(value, int):
        return value & 0xFF
    print(value, file=sys.stderr)
    return 1


def serve(sock: socket.socket, preload: Sequence[str] = PRELOAD) -> int:
    """Import ``preload``, say whether forking is safe, then fork a child for each request until the launcher's end
    closes."""
    from twinsync.diagnostics.startup_trace import startup_timeline
    from twinsync.services import PYTHON_UP_NS

    timeline = startup_timeline("fork_server")
    timeline.mark("python", PYTHON_UP_NS)
    gc.disable()  # (the imports' objects are frozen below, so the children's collector never walks or touches them)
    try:
        for name in preload:
            importlib.import_module(name)
        import setproctitle

        # (set up here, where the environment is still the one the process started with: setproctitle takes the
        # argv and environment strings' area then; a child that rewrote its environment first would find none)
        setproctitle.setproctitle(setproctitle.getproctitle())
        why = fork_unsafe()
    except Exception as exc:  # an import that fails: the services start fresh, and will say it themselves
        why = f"import failed: {exc}"
    gc.freeze()
    timeline.mark("imported")
    timeline.close()
    _send(sock, {"ready": why is None, "why": why})
    wake_r, wake_w = os.pipe2(os.O_NONBLOCK | os.O_CLOEXEC)
    signal.set_wakeup_fd(wake_w)
    signal.signal(signal.SIGCHLD, lambda *_: None)  # (a Python handler, so the wake-up fd is written)
    while True:
        readable, _, _ = select.select([sock, wake_r], [], [])
        if wake_r in readable:
            while True:
                try:
                    os.read(wake_r, 512)
                except BlockingIOError:
                    break
            _reap(sock)
        if sock not in readable:
            continue
        try:
            data, fds, _, _ = socket.recv_fds(sock, MAX_MESSAGE, 1)
        except OSError:
            data, fds = b"", []
        if not data:
            return 0
        try:
            request = json.loads(data)
            bad = None if (isinstance(request, dict) and isinstance(request.get("argv"), list)
                           and len(request["argv"]) >= 3 and isinstance(request.get("env"), dict)
                           and isinstance(request.get("cwd"), str)) else "a malformed request"
        except ValueError:
            bad = "a malformed request"
        unsafe = why or bad or fork_unsafe()
        if unsafe is not None or not fds:
            _send(sock, {"refused": unsafe or "no output pipe"})
            for fd in fds:
                os.close(fd)
            continue
        sys.stdout.flush()
        sys.stderr.flush()
        pid = os.fork()
        if pid == 0:
            _child(request, fds[0])
        try:
            os.setpgid(pid, pid)  # (as a shell does: whichever of the two comes first)
        except OSError:  # the child did it first and has already exec'd or ended: nothing to do
            pass
        os.close(fds[0])
        _send(sock, {"pid": pid})


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m twinsync.services.runtime.fork_server",
                                description="The launcher's fork server (started by the launcher, not by hand).")
    p.add_argument("--fd", type=int, required=True, help="the launcher's socket (SOCK_SEQPACKET), inherited")
    args = p.parse_args(argv)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # its own session: a terminal's Ctrl-C is the launcher's to handle
    with socket.socket(fileno=args.fd) as sock:
        return serve(sock)


if __name__ == "__main__":
    sys.exit(main())
