"""The fork server (``twinsync.services.runtime.fork_server``): real servers, real forked services, real exit
statuses."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from twinsync.services.runtime import fork_server
from twinsync.services.runtime.fork_server import ORPHAN_EXIT, ForkServer, forkable
from twinsync.services.runtime.launcher import Launcher, service_env

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="the fork server is Linux-only")

CLI = [sys.executable, "-m", "twinsync.services.cli.main"]


def _ppid(pid: int) -> int:
    return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])


@pytest.fixture
def server():
    s = ForkServer(service_env())
    yield s
    s.close()


def test_only_twinsync_services_of_this_interpreter_with_the_same_start_up_variables_are_forkable():
    env = service_env()
    assert forkable([*CLI, "cache"], env, env) is None
    assert "not a twinsync service" in forkable([sys.executable, "-c", "pass"], env, env)
    assert "not a twinsync service" in forkable(["/usr/bin/python3", "-m", "twinsync.services.cli.main"], env, env)
    assert "not a twinsync service" in forkable([sys.executable, "-m", "json.tool"], env, env)
    assert "PYTHONHASHSEED" in forkable([*CLI, "cache"], {**env, "PYTHONHASHSEED": "7"}, env)
    assert "MALLOC_ARENA_MAX" in forkable([*CLI, "cache"], {**env, "MALLOC_ARENA_MAX": "2"}, env)
    assert "OPENBLAS_NUM_THREADS" in forkable([*CLI, "cache"], {k: v for k, v in env.items()
                                                                if k != "OPENBLAS_NUM_THREADS"}, env)
    assert forkable([*CLI, "cache"], {**env, "TWINSYNC_CACHE": "/elsewhere"}, env) is None  # read when used


def test_the_switch_reads_off_and_on():
    assert fork_server.enabled({}) is True
    assert fork_server.enabled({"TWINSYNC_FORK_SERVER": "off"}) is False
    assert fork_server.enabled({"TWINSYNC_FORK_SERVER": "on"}) is True


def test_a_forked_service_has_its_own_process_environment_title_and_exit_code(server, tmp_path):
    env = {**service_env(), "TWINSYNC_CACHE": str(tmp_path / "cache")}
    proc = server.spawn([*CLI, "cache"], env)
    assert proc is not None, server.why
    assert _ppid(proc.pid) == server.pid  # forked by the server, not started by us
    assert os.getpgid(proc.pid) == proc.pid  # its own process group (the launcher stops a service by its group)
    assert os.getsid(proc.pid) == os.getsid(server.pid) != os.getsid(0)  # not in our session: no terminal's signals
    out = proc.stdout.read()
    assert proc.wait(timeout=30) == 0
    assert f"cache {tmp_path / 'cache'}: 0 entries" in out  # the environment it was given, not the server's

    bad = server.spawn([*CLI, "cache", "--no-such-flag"], env)
    err = bad.stdout.read()
    assert bad.wait(timeout=30) == 2  # argparse's exit status, through the server
    assert "unrecognized arguments: --no-such-flag" in err  # stderr into the same pipe


def test_the_server_has_one_thread_and_a_child_shows_its_own_command_line(server, tmp_path):
    cfg = tmp_path / "run.toml"
    cfg.write_text("")
    argv = [sys.executable, "-m", "twinsync.services.single.proxy", "--config", str(cfg), "--ready-timeout", "60",
            "--listen", "tcp/127.0.0.1:0", "--insecure"]
    proc = server.spawn(argv, service_env())
    assert proc is not None, server.why
    assert len(os.listdir(f"/proc/{server.pid}/task")) == 1  # no Zenoh runtime, no BLAS pool: a fork is safe
    deadline = time.monotonic() + 10
    while "twinsync.services.single.proxy" not in (cmd := Path(f"/proc/{proc.pid}/cmdline").read_bytes().decode()):
        assert time.monotonic() < deadline, cmd
        time.sleep(0.01)
    assert str(cfg) in cmd  # `ps` shows the service, not the fork server
    proc.send_signal(signal.SIGKILL)
    assert proc.wait(timeout=10) == -signal.SIGKILL  # killed: Popen's convention


def test_a_child_outlives_its_server_and_its_end_is_still_seen(tmp_path):
    server = ForkServer(service_env())
    try:
        cfg = tmp_path / "run.toml"
        cfg.write_text("")
        proc = server.spawn([sys.executable, "-m", "twinsync.services.single.proxy", "--config", str(cfg),
                             "--ready-timeout", "60", "--listen", "tcp/127.0.0.1:0", "--insecure"], service_env())
        assert proc is not None, server.why
        os.kill(server.pid, signal.SIGKILL)
        server.proc.wait(timeout=10)
        time.sleep(0.2)
        assert proc.poll() is None  # still running: the server's end is not its end
        assert server.spawn([*CLI, "cache"], service_env()) is None  # the caller starts the next one fresh
        os.kill(proc.pid, signal.SIGKILL)
        assert proc.wait(timeout=10) == ORPHAN_EXIT  # its status went with the server: counted as a failure
    finally:
        server.close()


def test_a_server_with_a_thread_refuses_to_fork(tmp_path):
    script = textwrap.dedent("""
        import threading, time
        from twinsync.services.runtime.fork_server import fork_unsafe
        assert fork_unsafe() is None, fork_unsafe()
        threading.Thread(target=time.sleep, args=(5,), daemon=True).start()
        print(fork_unsafe())
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60,
                         env=service_env())
    assert out.returncode == 0, out.stderr
    assert "2 threads" in out.stdout


def _children_of(launcher: Launcher) -> dict[str, int]:
    return {name: _ppid(c.proc.pid) for name, c in launcher.children.items()}


def _waiting_proxy(tmp_path: Path) -> list[str]:
    """A proxy that waits for peers that never come (until stopped)."""
    cfg = tmp_path / "run.toml"
    cfg.write_text("")
    return [sys.executable, "-m", "twinsync.services.single.proxy", "--config", str(cfg), "--ready-timeout", "60",
            "--listen", "tcp/127.0.0.1:0", "--insecure"]


def test_the_launcher_forks_services_and_starts_the_rest_fresh(tmp_path):
    launcher = Launcher(colour=False, out=open(os.devnull, "w"), fork=True)
    try:
        launcher.start("proxy", _waiting_proxy(tmp_path))
        launcher.start("hashed", _waiting_proxy(tmp_path), {"PYTHONHASHSEED": "3"})  # read at start: not forkable
        launcher.start("plain", [sys.executable, "-c", "import time; time.sleep(60)"])
        parents = _children_of(launcher)
        server = launcher.fork_server
        assert server is not None and parents["proxy"] == server.pid
        assert parents["hashed"] == os.getpid() and parents["plain"] == os.getpid()
    finally:
        launcher.stop()
    assert all(c.proc.poll() is not None for c in launcher.children.values())  # each one's group got the SIGTERM
    assert launcher.fork_server is None and server.proc.poll() is not None  # ended with the run


def test_the_launcher_without_the_fork_server_starts_every_service_fresh(tmp_path, monkeypatch):
    monkeypatch.setenv("TWINSYNC_FORK_SERVER", "off")
    launcher = Launcher(colour=False, out=open(os.devnull, "w"))
    launcher.start("cache", [*CLI, "cache"], {"TWINSYNC_CACHE": str(tmp_path / "cache")})
    assert _children_of(launcher) == {"cache": os.getpid()} and launcher.fork_server is None
    assert launcher.wait(timeout_s=60) == {"cache": 0}


def test_a_malformed_request_is_refused_and_the_server_goes_on(server, tmp_path):
    assert server.spawn([*CLI, "cache", "--help"], service_env()) is not None  # (ready)
    for junk in (b"not json", b"[1, 2]", b'{"argv": ["python"], "env": {}, "cwd": "/"}'):
        r, w = os.pipe()
        with server._asking:  # (what ForkServer.spawn does, with junk for the request)
            socket.send_fds(server._sock, [junk], [w])
            os.close(w)
            assert server._reply() == {"refused": "a malformed request"}
        os.close(r)
    proc = server.spawn([*CLI, "cache"], {**service_env(), "TWINSYNC_CACHE": str(tmp_path)})
    assert proc is not None and proc.wait(timeout=30) == 0
