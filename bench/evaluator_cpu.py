"""The lockstep evaluator's CPU per sample without Zenoh: its loop (``services/single/evaluator._evaluate``) in this
process, fed the batches of recorded lockstep runs (start, then per B samples a batch of each stream, then the end),
its log written to a temporary file. With two logs of different lengths, the marginal CPU per sample (the fixed costs --
opening, scoring at the end, closing the file -- cancel out), as ``bench_services.py --cpu`` measures it over Zenoh.

Make the logs with ``bench_services.py --skip realtime --skip ping --keep --lockstep-duration 50`` (and 10). Run it
with each tree's interpreter to compare them on the same input (the code under test is what that one imports):

    .venv/bin/python bench/evaluator_cpu.py LONG.mcap [SHORT.mcap] [--repeat 3] [--json]

A script, not a test: no assertions on timing; a shared host is noisy (the best of ``--repeat`` is kept).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import queue
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path
from types import SimpleNamespace

from twinsync.config import RunConfig
from twinsync.diagnostics.hooks import BenchHooks
from twinsync.logs.mcap_log import LogScan
from twinsync.logs.run_log import RunMeta, open_run_log, versions
from twinsync.services.runtime.session import RefusedTally
from twinsync.services.runtime.shell import Shell
from twinsync.services.single import evaluator as ev
from twinsync.sysid.model import IdentifiedModel
from twinsync.wire.messages import Keys, encode_batch

STREAMS = {"/plant/uplink": "uplink", "/plant/truth": "truth", "/link": "link", "/cloud": "cloud", "/twin": "twin"}


class _Publisher:
    def put(self, payload) -> None:
        pass


class _Session:
    def declare_publisher(self, *args, **kwargs) -> _Publisher:
        return _Publisher()


class _NoZenoh:
    """The shell's session part without Zenoh: nothing retained, publishing nowhere."""

    def __init__(self, cfg: RunConfig) -> None:
        self.keys = Keys(cfg.namespace, cfg.plant_id)
        self.session = _Session()
        self.closing = threading.Event()
        self.refused = RefusedTally(self.closing)  # (nothing arrives unauthenticated here)

    def signed(self, publisher, key: str):
        return publisher

    def publish(self, key: str, msg) -> None:
        pass

    def retained(self, key: str) -> list:
        return []

    def stop_receiving(self) -> None:
        self.closing.set()

    def close(self) -> None:
        pass


def _shell(cfg: RunConfig) -> Shell:
    """A Shell without Zenoh: no peers to wait for, nothing retained, publishing nowhere."""
    args = SimpleNamespace(stall_timeout=5.0, json=True, segments=False, log=None)
    sh = Shell("evaluator", args, cfg, hooks=BenchHooks("evaluator", env={}), link=_NoZenoh(cfg))
    sh.announce = sh.wait_for = lambda *a, **k: None
    return sh


def inbox_items(path: Path) -> tuple[RunConfig, IdentifiedModel, list, int]:
    """A recorded run as the evaluator's inbox gets it: (key, payload, arrival ns) items; its samples."""
    scan = LogScan(path)
    cfg = RunMeta.from_record(scan.metadata["run"]).config
    model = IdentifiedModel.from_dict(json.loads(scan.metadata["model"]["json"]))
    keys, B = Keys(cfg.namespace, cfg.plant_id), cfg.lockstep.batch
    per: dict[str, list] = {s: [] for s in STREAMS.values()}
    control = []
    for chunk in scan.chunks([*STREAMS, "/control"]):
        for topic, payloads in chunk.items():
            (control if topic == "/control" else per[STREAMS[topic]]).extend(payloads)
    start = next(c for c in control if b'"kind":"start"' in c)
    end = next(c for c in control if b'"kind":"end"' in c)
    t_ns = 1_700_000_000 * 10**9  # (fixed arrival times: two trees write the same log)
    items = [(keys.control("start"), start, t_ns)]
    n = len(per["truth"])
    for i in range(0, n, B):
        for stream in STREAMS.values():
            t_ns += 1000
            items.append((keys.batch(stream), encode_batch(keys.plant, stream, per[stream][i:i + B]), t_ns))
    items.append((keys.control("end"), end, t_ns + 1000))
    return cfg, model, items, n


def evaluate(path: Path, repeat: int, keep: Path | None = None) -> dict:
    """The best CPU seconds of ``repeat`` runs of the evaluator's loop over the log's messages (``keep``: the log
    it wrote copied there, e.g. to compare two trees' logs)."""
    cfg, model, items, n = inbox_items(path)
    best = None
    get = ev.get
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "out.mcap"
        try:
            ev.get = lambda inbox, timeout=0.1: None if inbox.empty() else inbox.get_nowait()
            for _ in range(repeat):
                q: queue.Queue = queue.Queue()
                for item in items:
                    q.put(item)
                meta = RunMeta(config=cfg, arch=cfg.twin.arch, source="")
                out.unlink(missing_ok=True)
                log = open_run_log(out, meta, model, versions())
                t0 = time.process_time()
                with contextlib.redirect_stdout(io.StringIO()):
                    rc = ev._evaluate(_shell(cfg), model, meta, out, log, q, None)
                cpu = time.process_time() - t0
                if rc != 0:
                    raise SystemExit(f"evaluator_cpu: the evaluator ended with {rc} on {path}")
                best = cpu if best is None else min(best, cpu)
            if keep is not None:
                shutil.copyfile(out, keep)
        finally:
            ev.get = get
    return {"log": str(path), "samples": n, "cpu_s": best, "us_per_sample": best / n * 1e6}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("log", type=Path, help="a lockstep run's log")
    p.add_argument("short", type=Path, nargs="?", help="a shorter lockstep run's log (for the marginal cost)")
    p.add_argument("--repeat", type=int, default=3, help="runs of each, the best kept (default 3)")
    p.add_argument("--keep-log", type=Path, default=None, metavar="PATH", help="copy the log the evaluator wrote "
                   "(of the first run) there")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    a = p.parse_args()
    for f in (a.log, a.short):
        if f is not None and not f.is_file():
            print(f"evaluator_cpu: error: no such log {f}", file=sys.stderr)
            raise SystemExit(2)
    runs = [evaluate(a.log, a.repeat, a.keep_log)] + ([evaluate(a.short, a.repeat)] if a.short else [])
    res = {"runs": runs, "load_avg": os.getloadavg()[0]}
    if a.short:
        long, short = runs
        res["marginal_us_per_sample"] = (long["cpu_s"] - short["cpu_s"]) / (long["samples"] - short["samples"]) * 1e6
    if a.json:
        print(json.dumps(res, indent=2))
        return
    for r in runs:
        print(f"{r['log']}: {r['samples']} samples, evaluator loop {r['cpu_s']:.3f} CPU s, {r['us_per_sample']:.1f} us "
              "per sample (whole run)")
    if a.short:
        print(f"marginal: {res['marginal_us_per_sample']:.1f} us per sample")
    print(f"load {res['load_avg']:.2f}")


if __name__ == "__main__":
    main()
