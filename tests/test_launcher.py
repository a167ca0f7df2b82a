"""The launcher's own parts: the services' environment, and its wait for the children's end."""

import sys

from twinsync.diagnostics.bytecode import use_bytecode_cache, with_bytecode_cache
from twinsync.services.runtime.launcher import SERVICE_ENV, Launcher


def test_services_get_a_bytecode_cache_when_bytecode_writing_is_off_and_the_callers_prefix_wins(tmp_path,
                                                                                                 monkeypatch):
    monkeypatch.setenv("TWINSYNC_CACHE", str(tmp_path))
    env = with_bytecode_cache({"PYTHONDONTWRITEBYTECODE": "1", "PATH": "/bin"})
    assert env == {"PATH": "/bin", "PYTHONPYCACHEPREFIX": str(tmp_path / "pycache")}  # never beside the sources
    given = {"PYTHONDONTWRITEBYTECODE": "1", "PYTHONPYCACHEPREFIX": "/elsewhere"}
    assert with_bytecode_cache(given) == given
    assert with_bytecode_cache({"PATH": "/bin"}) == {"PATH": "/bin"}  # bytecode written as Python does by default
    assert with_bytecode_cache({"PYTHONDONTWRITEBYTECODE": ""}) == {"PYTHONDONTWRITEBYTECODE": ""}  # (empty: unset)
    assert SERVICE_ENV["OPENBLAS_NUM_THREADS"] == "1"


def test_the_command_caches_its_own_bytecode_likewise(tmp_path, monkeypatch):
    monkeypatch.setenv("TWINSYNC_CACHE", str(tmp_path))
    monkeypatch.delenv("PYTHONPYCACHEPREFIX", raising=False)
    monkeypatch.setattr(sys, "pycache_prefix", None)
    monkeypatch.setattr(sys, "dont_write_bytecode", False)
    use_bytecode_cache()
    assert sys.pycache_prefix is None  # bytecode written as Python does by default: nothing changed
    monkeypatch.setattr(sys, "dont_write_bytecode", True)
    use_bytecode_cache()
    assert sys.pycache_prefix == str(tmp_path / "pycache") and not sys.dont_write_bytecode


def test_the_wait_ends_with_the_children_and_stamps_their_spawn_and_exit(tmp_path, monkeypatch):
    monkeypatch.setenv("TWINSYNC_CACHE", str(tmp_path))
    out = tmp_path / "out.txt"
    with open(out, "w") as f:
        launcher = Launcher(colour=False, out=f)
        code = "import os, sys; print(os.environ.get('OPENBLAS_NUM_THREADS'), sys.flags.dont_write_bytecode); "
        launcher.start("a", [sys.executable, "-c", code + "sys.exit(0)"])
        launcher.start("b", [sys.executable, "-c", code + "sys.exit(0)"], env={"OPENBLAS_NUM_THREADS": "2"})
        codes = launcher.wait(timeout_s=60)
    assert codes == {"a": 0, "b": 0}
    for child in launcher.children.values():
        assert child.exited_ns is not None and child.exited_ns > child.spawned_ns > 0
    text = out.read_text()
    assert "a        | 1 0\n" in text and "b        | 2 0\n" in text  # the launcher's default; the caller's env wins


def test_a_config_file_written_again_is_never_read_empty_or_half(tmp_path):
    """A run's services read the file the launcher may still be writing again (tests build each service's argv,
    writing the same file, as they start them; a forked service reads it at once): always the whole file."""
    import threading

    from twinsync.config import RunConfig, load_config
    from twinsync.services.runtime.launcher import write_config

    cfg = RunConfig(namespace="whole")
    path = write_config(cfg, tmp_path)
    stop = threading.Event()

    def rewrite():
        while not stop.is_set():
            write_config(cfg, tmp_path)

    writer = threading.Thread(target=rewrite)
    writer.start()
    try:
        seen = {load_config(path).namespace for _ in range(300)}
    finally:
        stop.set()
        writer.join()
    assert seen == {"whole"}
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no temporary file left behind
