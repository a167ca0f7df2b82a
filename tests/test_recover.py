"""`twinsync recover` on run logs cut short at several offsets, on intact logs, and on bad input (CLI as a
subprocess). The logs are real multi-chunk run logs from twinsync.logs.export (one chunk per simulated second)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from tests.system import one_line_error, twinsync
from twinsync.config import RunConfig
from twinsync.logs.export import export_experiment
from twinsync.logs.mcap_log import LogError, read_log
from twinsync.logs.run_log import load_run
from twinsync.studies.experiment import run_experiment

PER_SAMPLE = ("/plant/uplink", "/plant/truth", "/link", "/twin", "/error", "/cloud")
TICKS_PER_CHUNK = 100


@pytest.fixture(scope="module")
def full(model_seed0, tmp_path_factory) -> Path:
    result = run_experiment(RunConfig(seed=0), model_seed0, ("kalman",))
    return export_experiment(result, "kalman", tmp_path_factory.mktemp("full") / "run.mcap",
                             t0_ns=1_700_000_000_000_000_000)


@pytest.fixture(scope="module")
def original(full):
    return read_log(full)


@pytest.fixture(scope="module")
def chunks(full) -> list[tuple[int, int]]:
    """(start offset, length) of each chunk record of the full log, in file order."""
    with open(full, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    return sorted((c.chunk_start_offset, c.chunk_length) for c in summary.chunk_indexes)


# (where, chunk i): "chunk" cuts the middle of chunk i (ticks 100 i .. 100 i + 99), "index" the message-index
# records right after it (chunk i itself is complete)
CUTS = [("chunk", 3), ("chunk", 17), ("chunk", 25), ("chunk", 49), ("index", 0), ("index", 30)]


@pytest.mark.parametrize("where, i", CUTS)
def test_recover_cut_log(full, original, chunks, tmp_path, where, i):
    data = full.read_bytes()
    start, length = chunks[i]
    at = start + length // 2 if where == "chunk" else start + length + 20
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:at])
    with pytest.raises(LogError, match="cut short"):
        read_log(cut)
    out_path = tmp_path / "recovered.mcap"
    r = twinsync("recover", str(cut), "-o", str(out_path), "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["intact"] is False and out["output"] == str(out_path)

    log = read_log(out_path, required_topics=PER_SAMPLE)
    assert out["topics"] == log.counts and out["recovered"] == sum(log.counts.values())
    assert log.metadata == {k: v for k, v in original.metadata.items() if k != "summary"}  # written at the end
    n_rec = log.counts["/plant/uplink"]
    # whole chunks survive: every per-sample topic has the same number of messages, a whole number of chunks
    assert n_rec == TICKS_PER_CHUNK * (i if where == "chunk" else i + 1)
    assert all(log.counts[t] == n_rec for t in PER_SAMPLE)
    assert n_rec < original.counts["/plant/uplink"]
    for topic in log.topics:  # a prefix of the original, message for message
        assert log.messages(topic) == original.messages(topic)[: len(log.messages(topic))]
    assert out["last_k"]["/plant/truth"] == n_rec - 1
    n = original.counts["/plant/uplink"]
    assert out["lost"]["samples_per_topic"] == {t: n - n_rec for t in PER_SAMPLE}
    assert out["lost"]["bytes"] > 0 and out["run_ended"] is False
    span = out["log_time_ns"]
    assert span[1] == log.messages("/error")[-1][0] and span[0] == log.messages("/control")[0][0]
    lost_span = out["lost"]["chunk_log_time_ns"]
    if where == "chunk":  # the cut chunk's header names the log-time span of the lost messages
        assert lost_span == [original.messages("/plant/uplink")[n_rec][0],
                             original.messages("/error")[n_rec + TICKS_PER_CHUNK - 1][0]]
        assert out["lost"]["bytes"] == at - start
    else:
        assert lost_span is None

    run = load_run(out_path)
    assert len(run.k) == n_rec and run.missing == 0
    r = twinsync("report", str(out_path), "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["samples"] == n_rec

    r = twinsync("recover", str(cut), "-o", str(tmp_path / "again.mcap"))  # the text form
    assert r.returncode == 0, r.stderr
    assert f"recovered {out['recovered']} messages" in r.stdout and "lost:" in r.stdout
    assert re.search(rf"^\s+/plant/uplink\s+{n_rec} messages \(samples up to k = {n_rec - 1}\)$", r.stdout, re.M)


def test_recover_file_missing_only_the_footer_end(full, original, tmp_path):
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(full.read_bytes()[:-3])  # the data section is complete, the closing magic is not
    r = twinsync("recover", str(cut), "-o", str(tmp_path / "out.mcap"), "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["intact"] is False and out["topics"] == original.counts and out["run_ended"] is True
    assert out["lost"]["samples_per_topic"] == dict.fromkeys(PER_SAMPLE, 0)
    assert read_log(tmp_path / "out.mcap").messages("/twin") == original.messages("/twin")


def test_recover_cut_in_first_chunk_recovers_nothing_but_a_valid_file(full, tmp_path):
    cut = tmp_path / "cut.mcap"
    data = full.read_bytes()
    cut.write_bytes(data[:4000])  # header + metadata, then the middle of the first chunk
    r = twinsync("recover", str(cut), "-o", str(tmp_path / "out.mcap"))
    assert r.returncode == 0, r.stderr
    assert "recovered 0 messages" in r.stdout and "no message recovered" in r.stdout
    log = read_log(tmp_path / "out.mcap")
    assert log.counts == {} and "run" in log.metadata
    one_line_error(twinsync("report", str(tmp_path / "out.mcap")), "missing topics")


def test_recover_intact_log_copies_it_unchanged(full, original, tmp_path):
    out_path = tmp_path / "copy.mcap"
    r = twinsync("recover", str(full), "-o", str(out_path))
    assert r.returncode == 0, r.stderr
    assert "is intact" in r.stdout and "copied unchanged" in r.stdout
    assert out_path.read_bytes() == full.read_bytes()
    one_line_error(twinsync("recover", str(full), "-o", str(out_path)), "never overwritten")  # without --force
    r = twinsync("recover", str(full), "-o", str(out_path), "--json", "--force")
    out = json.loads(r.stdout)
    assert out["intact"] is True and out["recovered"] == sum(original.counts.values())
    assert out["lost"]["bytes"] == 0 and out["lost"]["samples_per_topic"] is None


def _foreign(path: Path, finish: bool = True) -> Path:
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("foo.Bar", "jsonschema", b'{"type": "object"}')
        cid = w.register_channel("/foo", "json", sid)
        for i in range(100):
            w.add_message(cid, i, b'{"x": 1}', i)
        if finish:
            w.finish()
    return path


@pytest.fixture()
def bad(full, tmp_path) -> dict[str, Path]:
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(bytes(range(256)) * 20)
    header_cut = tmp_path / "header_cut.mcap"
    header_cut.write_bytes(full.read_bytes()[:12])
    foreign_cut = tmp_path / "foreign_cut.mcap"
    foreign_cut.write_bytes(_foreign(tmp_path / "f2.mcap").read_bytes()[:200])
    return {"missing": tmp_path / "missing.mcap", "empty": empty, "garbage": garbage, "header_cut": header_cut,
            "foreign": _foreign(tmp_path / "foreign.mcap"), "foreign_cut": foreign_cut, "directory": tmp_path}


RECOVER_ERRORS = {
    "missing": "does not exist",
    "empty": "is empty",
    "garbage": "not an MCAP file",
    "header_cut": "no readable MCAP header",
    "foreign": "not a twinsync run log",
    "foreign_cut": "not a twinsync run log",
    "directory": "is not a file",
}


@pytest.mark.parametrize("kind", sorted(RECOVER_ERRORS))
def test_recover_bad_input(bad, kind, tmp_path):
    out_path = tmp_path / "out_dir" / "never.mcap"
    out_path.parent.mkdir()
    line = one_line_error(twinsync("recover", str(bad[kind]), "-o", str(out_path)), RECOVER_ERRORS[kind])
    assert str(bad[kind]) in line
    assert not out_path.exists()


def test_recover_bad_output(full, tmp_path):
    data = full.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    one_line_error(twinsync("recover", str(cut), "-o", str(cut)), "is the input")
    assert cut.read_bytes() == data[: len(data) // 2]
    one_line_error(twinsync("recover", str(cut), "-o", str(tmp_path / "no" / "such" / "dir.mcap")), "cannot write")
    one_line_error(twinsync("recover", str(cut)), "-o/--output")
