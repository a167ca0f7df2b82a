"""The model cache's bound (twinsync.studies.model_cache.prune, ``twinsync cache``): least recently used first, a hit
marks its entry used, one pruner at a time, a reader of a pruned entry still reads it whole, writers' leftovers removed;
pure cores on a temporary folder."""

from __future__ import annotations

import io
import os
import time
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from twinsync.services.cli import main as cli
from twinsync.studies import model_cache as mc


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 5000), st.integers(0, 50)), max_size=30), st.integers(0, 40000))
def test_the_victims_are_the_fewest_least_recently_used_that_make_the_rest_fit(spec, limit):
    found = [mc.Entry(Path(f"e{i}.json"), size, float(used)) for i, (size, used) in enumerate(spec)]
    gone = mc.victims(found, limit)
    kept = [e for e in found if e not in gone]
    total = sum(e.size for e in kept)
    assert total <= limit or not kept  # the rest fit
    if gone:  # and no fewer would do: the last one taken was needed
        assert total + gone[-1].size > limit
        assert max(e.used for e in gone) <= min((e.used for e in kept), default=float("inf"))  # oldest first


def _entry(root: Path, kind: str, name: str, size: int, used: float) -> Path:
    path = root / kind / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"x" * size)
    os.utime(path, (used, used))
    return path


def test_a_new_entry_prunes_the_least_recently_used_and_a_hit_keeps_one(tmp_path, monkeypatch):
    monkeypatch.setenv("TWINSYNC_CACHE", str(tmp_path))
    monkeypatch.setenv("TWINSYNC_CACHE_MAX_MB", "0.0025")  # 2,500 bytes: two entries of 1,000
    now = time.time()
    a = _entry(tmp_path, "models", "model-a.json", 1000, now - 300)
    b = _entry(tmp_path, "bounds", "bound-b.json", 1000, now - 200)
    mc._used(a)  # a hit: a is now the most recently used
    c = tmp_path / "noise" / "noise-c.json"
    mc._store(c, lambda tmp: tmp.write_bytes(b"y" * 1000))
    assert a.is_file() and c.read_bytes() == b"y" * 1000 and not b.exists()
    assert [p.name for p in (tmp_path / "noise").iterdir()] == ["noise-c.json"]  # no temporary file left


def test_a_reader_of_a_pruned_entry_reads_it_whole_and_one_pruner_at_a_time(tmp_path):
    import fcntl

    now = time.time()
    old = _entry(tmp_path, "bounds", "bound-old.json", 4000, now - 100)
    _entry(tmp_path, "models", "model-new.json", 10, now)
    stale = _entry(tmp_path, "models", "model-x.123.tmp", 10, now - 2 * mc.STALE_TMP_S)
    fresh = _entry(tmp_path, "models", "model-y.456.tmp", 10, now)  # another process is writing it
    with open(tmp_path / ".prune.lock", "a") as held:  # another process pruning: this one skips
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        busy = mc.prune(tmp_path, 100)
    assert busy.skipped and busy.removed == [] and old.is_file()
    with open(old, "rb") as reader:  # a reader that opened the entry before the prune
        done = mc.prune(tmp_path, 100)
        assert reader.read() == b"x" * 4000
    assert not done.skipped and set(done.removed) == {old, stale}
    assert (done.kept, done.kept_bytes) == (1, 10) and fresh.is_file()
    assert mc.prune(tmp_path, 0).kept == 0  # --clear


def test_twinsync_cache_shows_prunes_and_clears_and_refuses_a_bad_bound(tmp_path, monkeypatch):
    monkeypatch.setenv("TWINSYNC_CACHE", str(tmp_path))
    now = time.time()
    for i in range(3):
        _entry(tmp_path, "models", f"model-{i}.json", 1000, now - 10 * (3 - i))

    def twinsync(*argv: str) -> tuple[int, str, str]:
        out, err = io.StringIO(), io.StringIO()
        with redirect_stdout(out), redirect_stderr(err):
            code = cli.main(["cache", *argv])
        return code, out.getvalue(), err.getvalue()

    code, out, _ = twinsync()
    assert code == 0 and "3 entries" in out and str(tmp_path) in out
    monkeypatch.setenv("TWINSYNC_CACHE_MAX_MB", "0.0015")
    code, out, _ = twinsync("--prune")
    assert code == 0 and "removed 2" in out and sorted(p.name for p in (tmp_path / "models").iterdir()) == [
        "model-2.json"]
    code, out, _ = twinsync("--clear")
    assert code == 0 and "0 entries" in out
    monkeypatch.setenv("TWINSYNC_CACHE_MAX_MB", "-1")
    code, _, err = twinsync()
    assert code == 2 and err.strip().count("\n") == 0 and "TWINSYNC_CACHE_MAX_MB" in err


@pytest.mark.parametrize("value", ["nan", "inf", "lots"])
def test_a_bad_bound_never_takes_a_run_down(tmp_path, monkeypatch, value):
    monkeypatch.setenv("TWINSYNC_CACHE_MAX_MB", value)
    with pytest.raises(ValueError, match="TWINSYNC_CACHE_MAX_MB"):
        mc.max_bytes()
    path = tmp_path / "models" / "model-z.json"
    mc._store(path, lambda tmp: tmp.write_text("{}"))  # stored, not pruned, no error
    assert path.read_text() == "{}"
