"""The streaming reads of run logs, on real MCAP files: LogScan against the mcap library for every layout a writer
may choose, load_run's alignment against the whole-file reading it replaced, wire.decode_many against decode, and
what replay republishes (pure: no process, no Zenoh)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, IndexType, Writer

from twinsync.logs.mcap_log import LIBRARY, LogError, LogScan, RunLogWriter, open_log, read_log
from twinsync.logs.run_log import TOPICS, RunMeta, load_run, schema_for
from twinsync.services.runtime.shell import BadInput
from twinsync.services.single.replay import recorded
from twinsync.wire.messages import (
    CloudFrame,
    Control,
    Delivered,
    LinkEvent,
    TruthSample,
    TwinSample,
    UplinkSample,
    WireError,
    decode,
    decode_many,
    encode,
)

LAYOUTS = {
    "zstd, indexed": {},
    "lz4, indexed": {"compression": CompressionType.LZ4},
    "uncompressed, no message index": {"compression": CompressionType.NONE,
                                       "index_types": IndexType.CHUNK | IndexType.METADATA},
    "no chunks": {"use_chunking": False},
}


def _library_file(path: Path, **writer_args) -> Path:
    """Three channels interleaved over many small chunks, log times not in file order."""
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=700, **writer_args)
        w.start(profile="", library=LIBRARY)
        sid = w.register_schema("s", "jsonschema", b"{}")
        cids = [w.register_channel(t, "json", sid) for t in ("/a", "/b", "/c")]
        for i in range(300):
            cid = cids[i % 3] if i % 7 else cids[0]
            w.add_message(cid, 10_000 - i if i % 2 else i, json.dumps({"i": i, "pad": "x" * (i % 13)}).encode(),
                          i, sequence=i)
        w.add_metadata("run", {"seed": "1"})
        w.finish()
    return path


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
def test_scan_reads_what_the_mcap_library_reads(tmp_path, layout):
    path = _library_file(tmp_path / "x.mcap", **LAYOUTS[layout])
    expected: dict[str, list] = {}
    with open(path, "rb") as f:
        for _, ch, m in make_reader(f).iter_messages(log_time_order=False):
            expected.setdefault(ch.topic, []).append((m.log_time, m.publish_time, m.data))
    scan = LogScan(path)
    got: dict[str, list] = {}
    for chunk in scan.chunks(["/a", "/b", "/c"], times=True):
        for topic, items in chunk.items():
            got.setdefault(topic, []).extend(items)
    assert got == expected and sum(map(len, got.values())) == 300
    only_b = [p for chunk in scan.chunks(["/b"]) for p in chunk.get("/b", [])]
    assert only_b == [d for _, _, d in expected["/b"]]
    assert scan.metadata == {"run": {"seed": "1"}}
    log = read_log(path)
    assert {t: [(a, b, json.loads(d)) for a, b, d in v] for t, v in expected.items()} == \
        {t: log.messages(t) for t in log.topics}


def test_a_damaged_chunk_is_one_line_log_error(tmp_path):
    path = _library_file(tmp_path / "x.mcap")
    data = bytearray(path.read_bytes())
    with open(path, "rb") as f:
        first = make_reader(f).get_summary().chunk_indexes[0]
    data[first.chunk_start_offset + 80:first.chunk_start_offset + 120] = b"\xff" * 40  # inside its zstd data
    path.write_bytes(bytes(data))
    scan = LogScan(path)
    with pytest.raises(LogError, match="is damaged"):
        for _ in scan.chunks(["/a"]):
            pass


def _truth(k: int, r: float) -> TruthSample:
    return TruthSample("p0", k, k * 0.01, r, 0.0, 0.1, r + 0.001, 0.5, k == 3)


def _twin(k: int, y: float, alarm: bool = False) -> TwinSample:
    return TwinSample("p0", "kalman", k, k * 0.01, y, k, 1, alarm=alarm)


def _run_log(path: Path, messages: list, chunk_every: int = 3) -> Path:
    meta = RunMeta()
    with RunLogWriter(path, metadata={"run": meta.to_record()}, timer=False) as w:
        for i, msg in enumerate(messages):
            w.write_json(TOPICS[type(msg)], *schema_for(type(msg)), encode(msg), i, i)
            if i % chunk_every == chunk_every - 1:
                w.flush()
    return path


def _aligned_the_old_way(path: Path) -> dict:
    """load_run's alignment as it was, from the whole file read as dicts (the reference)."""
    log = read_log(path)
    truth = {o["k"]: o for _, _, o in log.messages("/plant/truth")}
    twin = {o["k"]: o for _, _, o in log.messages("/twin")}
    ks = sorted(truth.keys() & twin.keys())
    return {"k": ks, "r": [truth[k]["r"] for k in ks], "y_twin": [twin[k]["y"] for k in ks],
            "off_beam": [truth[k]["off_beam"] for k in ks], "alarm": [twin[k].get("alarm") is True for k in ks],
            "missing": len(truth.keys() ^ twin.keys()), "arch": next(iter(twin.values()))["arch"],
            "lost": sum(1 for _, _, o in log.messages("/link") if o["lost"]) if "/link" in log.topics else 0}


def test_load_run_aligns_as_the_whole_file_reading_did(tmp_path):
    # samples out of order, twice (the last copy counts), some without a twin output or without a truth
    msgs = [_truth(2, 0.2), _twin(2, 0.19), _truth(0, 0.0), _truth(1, 0.1), _twin(0, 0.01), _twin(5, 0.5),
            _truth(3, 0.3), _twin(3, 0.29, alarm=True), _truth(1, 0.11), _twin(1, 0.1), _twin(2, 0.18),
            _truth(4, 0.4), LinkEvent("p0", 1, 0.01, True, 0.04, 1, None, "random", 0),
            LinkEvent("p0", 2, 0.02, False, 0.04, 2, 3), Control("p0", "start", {"n": 6}),
            Control("p0", "end", {"n": 6})]
    path = _run_log(tmp_path / "run.mcap", msgs)
    ref, run = _aligned_the_old_way(path), load_run(path)
    assert run.k.tolist() == ref["k"] == [0, 1, 2, 3]
    assert run.r.tolist() == ref["r"] and run.r[1] == 0.11  # the last copy of sample 1
    assert run.y_twin.tolist() == ref["y_twin"] and run.y_twin[2] == 0.18
    assert run.off_beam.tolist() == ref["off_beam"] and run.alarm.tolist() == ref["alarm"] == [False] * 3 + [True]
    assert run.missing == ref["missing"] == 2 and run.arch == ref["arch"] and run.packets_lost == ref["lost"] == 1
    assert run.expected == 6 and run.ended and run.k.dtype == np.array([1]).dtype
    assert len(run.log.messages("/twin")) == 6  # the lazy RunLog reads the file when asked


def test_load_run_names_a_bad_message(tmp_path):
    path = tmp_path / "bad.mcap"
    with RunLogWriter(path, metadata={"run": RunMeta().to_record()}, timer=False) as w:
        w.write_json("/plant/truth", *schema_for(TruthSample), encode(_truth(0, 0.0)), 0, 0)
        w.write_json("/twin", *schema_for(TwinSample), b'{"type":"twin","k":0,"y":"high"}', 1, 1)
    with pytest.raises(LogError, match=r"message 0 on topic '/twin' is not valid .*\$\.y"):
        load_run(path)
    assert open_log(path).topics == ["/plant/truth", "/twin"]  # the metadata alone reads fine


def test_decode_many_equals_decode_and_refuses_as_it_does():
    msgs = [UplinkSample("p0", k, k * 0.01, 0.1, 0.2, 7) for k in range(5)]
    payloads = [encode(m) for m in msgs]
    assert decode_many(payloads, UplinkSample) == [decode(p, UplinkSample) for p in payloads] == msgs
    for bad in (payloads[2].replace(b',"v":1', b""), payloads[2].replace(b'"k":2', b'"k":true'), b"{",
                encode(_truth(0, 0.0))):
        with pytest.raises(WireError) as many:
            decode_many([*payloads[:2], bad, *payloads[3:]], UplinkSample)
        with pytest.raises(WireError) as one:
            decode(bad, UplinkSample)
        assert str(many.value) == str(one.value)


def test_replay_republishes_each_sample_as_logged_in_order(tmp_path):
    up = [UplinkSample("p0", k, k * 0.01, 0.1, 0.2, 7) for k in range(4)]
    frames = [CloudFrame("p0", k, (Delivered(k - 1, 0.0, 0.1, 0.2, 7, 8),) if k else ()) for k in range(4)]
    links = [LinkEvent("p0", k, k * 0.01, False, 0.01, 7, 8) for k in range(4)]
    msgs = [m for k in (2, 0, 1, 3) for m in (links[k], frames[k], up[k], _truth(k, 0.1 * k))]
    path = _run_log(tmp_path / "rec.mcap", [*msgs, _twin(0, 0.0)])
    rec = recorded(str(path), "cloud")
    assert rec.n == 4 and rec.starts == [0, 4, 8, 12, 16]
    expected = [(type(m), encode(m)) for k in range(4) for m in (_truth(k, 0.1 * k), up[k], frames[k], links[k])]
    assert rec.messages == expected  # per sample truth, uplink, cloud, link; the logged bytes
    assert [cls for cls, _ in recorded(str(path), "uplink").messages] == [TruthSample, UplinkSample] * 4


@pytest.mark.parametrize("case", ["gap", "bad payload", "real-time cloud"])
def test_replay_refuses_a_recording_it_cannot_republish(tmp_path, case):
    base = [m for k in range(3) for m in (_truth(k, 0.0), UplinkSample("p0", k, 0.0, 0.1, 0.2, 7))]
    if case == "gap":
        base = base[:2] + base[4:]
    path = _run_log(tmp_path / "rec.mcap", base)
    if case == "bad payload":
        with RunLogWriter(path, metadata={}, timer=False) as w:
            w.write_json("/plant/truth", *schema_for(TruthSample), encode(_truth(0, 0.0)), 0, 0)
            w.write_json("/plant/uplink", *schema_for(UplinkSample), b'{"type":"uplink","k":0}', 1, 1)
    if case == "real-time cloud":
        with RunLogWriter(path, metadata={}, timer=False) as w:
            for m in base[:2]:
                w.write_json(TOPICS[type(m)], *schema_for(type(m)), encode(m), 0, 0)
            w.write_json("/cloud", *schema_for(CloudFrame), encode(CloudFrame("p0", None, ())), 1, 1)
            w.write_json("/link", *schema_for(LinkEvent), encode(LinkEvent("p0", 0, 0.0, False, 0.0, 1, 2)), 1, 1)
    needle = {"gap": "gaps in its sample sequence", "bad payload": "/plant/uplink message is not valid",
              "real-time cloud": "real-time cloud stream"}[case]
    with pytest.raises(BadInput, match=needle):
        recorded(str(path), "cloud" if case == "real-time cloud" else "uplink")
