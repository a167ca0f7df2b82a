"""Interop: run logs read by an independent MCAP implementation, the TypeScript ``@mcap/core`` under node.

tests/interop/read_mcap.mjs reads a log indexed and streamed (zstd chunks via ``fzstd``) and summarises it; we
compare channels, schema and message encodings, per-topic counts, log-time ranges, metadata and a digest of
every message's bytes with the Python reader. The npm packages (versions pinned in tests/interop/package-lock.json)
are installed once into tests/interop/node_modules and reused while their versions match (tests/node.py).
"""

from __future__ import annotations

import base64
import hashlib
import json
import subprocess
from pathlib import Path

import pytest
from mcap.reader import make_reader

from tests.node import INTEROP, NODE
from twinsync.config import RunConfig
from twinsync.logs.export import export_experiment
from twinsync.logs.mcap_log import read_log, recover
from twinsync.studies.experiment import run_experiment

SCRIPT = INTEROP / "read_mcap.mjs"


def read_with_node(path: Path) -> dict:
    r = subprocess.run([NODE, str(SCRIPT), str(path)], capture_output=True, text=True, timeout=300, cwd=INTEROP)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def python_digest(path: Path) -> dict[str, dict]:
    """Per topic, as the node script computes it: count, SHA-256 over sorted base64 payloads, log-time range."""
    by_topic: dict[str, list] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        for ch in summary.channels.values():
            by_topic.setdefault(ch.topic, [])
        for _schema, channel, msg in reader.iter_messages(log_time_order=False):
            by_topic[channel.topic].append((msg.log_time, base64.b64encode(msg.data).decode()))
    out = {}
    for topic, msgs in by_topic.items():
        h = hashlib.sha256()
        for p in sorted(b64 for _, b64 in msgs):
            h.update((p + "\n").encode())
        times = [t for t, _ in msgs]
        out[topic] = {"count": len(msgs), "sha256": h.hexdigest(), "json_errors": 0,
                      "first_log_time": str(min(times)) if times else None,
                      "last_log_time": str(max(times)) if times else None}
    return out


@pytest.fixture(scope="module")
def logs(model_seed0, tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("interop")
    result = run_experiment(RunConfig(seed=0), model_seed0, ("kalman",))
    full = export_experiment(result, "kalman", d / "run.mcap", clock="lockstep")
    data = full.read_bytes()
    (d / "cut.mcap").write_bytes(data[: len(data) // 2])
    recover(d / "cut.mcap", d / "recovered.mcap")
    return {"full": full, "recovered": d / "recovered.mcap"}


@pytest.mark.parametrize("which", ["full", "recovered"])
def test_typescript_reader_agrees_with_python(node_modules, logs, which):
    path = logs[which]
    ts = read_with_node(path)
    log = read_log(path)
    idx, stream = ts["indexed"], ts["streamed"]

    assert sorted(c["topic"] for c in idx["channels"]) == log.topics
    assert {"/plant/uplink", "/plant/truth", "/link", "/cloud", "/twin", "/error", "/control"} <= set(log.topics)
    for ch in idx["channels"]:
        assert ch["message_encoding"] == "json", ch
        assert ch["schema_encoding"] == "jsonschema", ch
        assert ch["schema_type"] == "object", ch  # what Foxglove needs to plot the fields
        assert ch["schema_name"] == log.schemas[ch["topic"]]
    assert idx["header"]["library"] == log.library and "twinsync" in idx["header"]["library"]
    assert idx["chunk_compressions"] == ["zstd"]
    with open(path, "rb") as f:
        n_chunks = len(make_reader(f).get_summary().chunk_indexes)
    assert idx["chunk_count"] == n_chunks and (n_chunks == 51 if which == "full" else n_chunks >= 1)
    assert idx["metadata"] == log.metadata

    counts = {t: v["count"] for t, v in idx["topics"].items()}
    assert counts == log.counts
    assert {t: v["count"] for t, v in stream["topics"].items()} == log.counts
    assert int(idx["statistics_message_count"]) == sum(log.counts.values())
    digest = python_digest(path)
    assert idx["topics"] == digest  # same bytes, no JSON errors, same log-time range on every topic
    assert stream["topics"] == digest
    assert stream["footer"] is True and stream["done"] is True
    assert idx["log_time_ordered"] is True
    if which == "full":
        assert counts["/plant/uplink"] == counts["/twin"] == counts["/cloud"] == 5000
    else:
        assert 0 < counts["/plant/uplink"] < 5000


def test_typescript_reader_refuses_a_cut_file(node_modules, logs, tmp_path):
    """Sanity check that the node side can fail: a log cut short has no footer for the indexed reader."""
    data = logs["full"].read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 3])
    r = subprocess.run([NODE, str(SCRIPT), str(cut)], capture_output=True, text=True, timeout=300, cwd=INTEROP)
    assert r.returncode == 1 and r.stderr.startswith("read_mcap: ")
