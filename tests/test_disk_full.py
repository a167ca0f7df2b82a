"""Disk trouble (issue 21, item 5): a run log on a real, small tmpfs (200 kB) that fills up mid-run, in real time and
in lockstep. The evaluator says so in one line naming the file and ends with exit 3, no traceback; the launcher does
not restart it, the run ends (``up``: exit 3), no empty segment is left, and ``recover`` gets every message but the
last second's (chunks close by log time too: a lockstep run's whole log is not one unfinished chunk). An I/O error
(EIO) takes the same path (a file that refuses writes)."""

from __future__ import annotations

import errno
import os
import re
import subprocess

import pytest

from tests.system import twinsync
from twinsync.errors import LogWriteError
from twinsync.logs.mcap_log import RunLogWriter, read_log

SAMPLE_MESSAGES = 6  # messages a sample makes in the log (uplink, truth, link, cloud, twin, error)


@pytest.fixture
def small_disk(tmp_path):
    """A 200 kB tmpfs of the test's own (root only), unmounted at the end."""
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    mnt = tmp_path / "disk"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=200k", "tmpfs", str(mnt)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({r.stderr.strip()})")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


@pytest.mark.parametrize("clock, duration", [("realtime", "30"), ("lockstep", "60")])
def test_a_full_disk_ends_the_run_in_one_line_and_recover_gets_all_but_the_last_second(small_disk, tmp_path, clock,
                                                                                        duration):
    log = small_disk / "run.mcap"
    r = twinsync("up", "--clock", clock, "--duration", duration, "--log", str(log), cwd=tmp_path)
    out = r.stdout + r.stderr
    assert r.returncode == 3, (r.returncode, out[-3000:])
    assert "Traceback" not in out and "restarting" not in out, out[-3000:]
    said = [ln for ln in out.splitlines() if "cannot write the log" in ln]
    assert said and all(str(log) in ln and "No space left on device" in ln for ln in said), said
    ev = next(ln for ln in said if ln.startswith("evaluator| error: "))
    assert "up: the run ended early: cannot write the log" in r.stderr
    kept, taken = map(int, re.search(r"at least (\d+) of the (\d+) messages taken", ev).groups())
    assert sorted(p.name for p in small_disk.iterdir()) == ["run.mcap"]  # no empty segment, no restart's file
    rec = tmp_path / "recovered.mcap"
    got = twinsync("recover", str(log), "-o", str(rec))
    assert got.returncode == 0, got.stderr
    counts = read_log(rec).counts
    recovered = sum(counts.values())
    second = 100 * SAMPLE_MESSAGES + 50  # one second of data at 100 Hz, and a few control and rejection messages
    assert kept <= recovered <= taken and taken - recovered <= second, (kept, recovered, taken, counts)
    assert counts["/plant/truth"] > 300, counts  # several seconds of the run came back


def test_a_full_disk_at_the_start_leaves_no_file(small_disk, tmp_path, model_seed0):
    (small_disk / "filler").write_bytes(b"\0" * 200 * 1024)  # the whole disk (what fits of it)
    from twinsync.logs.run_log import RunMeta, open_run_log, versions

    with pytest.raises(LogWriteError, match=r"cannot write the log .* \(No space left on device\)"):
        open_run_log(small_disk / "run.mcap", RunMeta(), model_seed0, versions(), exclusive=True)
    assert not (small_disk / "run.mcap").exists()


class _FailingFile:
    """A file that takes ``budget`` bytes, then refuses every write with EIO."""

    def __init__(self, inner, budget: int) -> None:
        self.inner, self.budget = inner, budget

    def write(self, data) -> int:
        if len(data) > self.budget:
            raise OSError(errno.EIO, os.strerror(errno.EIO))
        self.budget -= len(data)
        return self.inner.write(data)

    def __getattr__(self, name):
        return getattr(self.inner, name)


def test_an_io_error_is_one_log_write_error_and_the_writer_stays_closed(tmp_path):
    path = tmp_path / "x.mcap"
    w = RunLogWriter(path, metadata={"run": {"a": "1"}}, timer=False)
    w._file = w._writer._Writer__stream = _FailingFile(w._file, 40_000)  # (the mcap writer's stream)
    t0, done = 10**18, 0
    with pytest.raises(LogWriteError) as err:
        for k in range(100_000):
            w.write_json("/a", "s", {}, b'{"k":%d,"pad":"%s"}' % (k, os.urandom(40).hex().encode()), t0 + k * 10**7,
                         0)
            done += 1
    assert str(err.value) == f"cannot write the log {path} (Input/output error)" and err.value.errno == errno.EIO
    assert err.value.chunks >= 1 and err.value.messages <= done
    with pytest.raises(LogWriteError):
        w.write_json("/a", "s", {}, b"{}", t0, 0)  # closed for good
    with pytest.raises(LogWriteError):
        w.finish()  # said once more by the first finish, then nothing
    w.finish()


def test_chunks_close_by_log_time_however_fast_the_writes(tmp_path):
    """Lockstep: a batch of 256 samples (2.56 s of log time) written in one call goes into chunks of at most 1 s
    of log time each, and the streams' batches of the same samples do not widen a chunk either."""
    from mcap.reader import make_reader

    path = tmp_path / "x.mcap"
    ch = [("/a", "s", {}), ("/b", "s", {})]
    t0, step = 10**18, 10**7
    with RunLogWriter(path, timer=False, chunk_period_s=1.0) as w:
        for k0 in range(0, 2048, 256):
            for c in (0, 1):
                w.write_columns([ch[c]], None, [b'{"k":%d}' % k for k in range(k0, k0 + 256)],
                                [t0 + k * step + c for k in range(k0, k0 + 256)], 5)
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    spans = [c.message_end_time - c.message_start_time for c in chunks]
    assert max(spans) <= 10**9 and len(chunks) >= 2 * 2048 * step // 10**9, spans
    assert read_log(path).counts == {"/a": 2048, "/b": 2048}


def test_the_launcher_ends_the_run_for_a_service_that_cannot_write_its_log():
    import sys

    from twinsync.services.runtime.launcher import Launcher

    launcher = Launcher(colour=False, restart="on-failure", backoff_s=0.1, fork=False)
    say = "import sys, time; print('evaluator: error: cannot write the log /x.mcap (No space left on device)'); "
    launcher.start("evaluator", [sys.executable, "-c", say + "sys.exit(3)"])
    launcher.start("plant", [sys.executable, "-c", "import time; time.sleep(60)"])
    codes = launcher.wait(60)
    assert launcher.log_failure is not None and "cannot write the log /x.mcap" in launcher.log_failure
    assert codes["evaluator"] == 3 and codes["plant"] is not None and launcher.children["evaluator"].restarts == 0
    assert any("cannot write its log" in e and "the run ends" in e for e in launcher.events), launcher.events
