"""evaluator service: subscribes to the plant's ground truth and the twin's output (and everything else of
the run), aligns them by sample index, prints a live line each second and, at the end, the same table as
``twinsync experiment``; logs every message to an MCAP file (Foxglove-ready JSON + jsonschema).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from common.experiment import versions
from common.mcap_log import RunLogWriter
from common.plant import PlantConfig
from common.run_log import ERROR_SCHEMA, ERROR_TOPIC, TOPIC_OF_TYPE, RunMeta, open_run_log, run_result, schema_for
from common.table import format_table
from common.wire import MESSAGE_TYPES, CloudFrame, Control, LinkEvent, TruthSample, TwinSample, UplinkSample
from services import cli_args as ca
from services.run_args import add_run_arguments, load_model, scenario_of
from services.runtime import ServiceParser, Shell, add_common_arguments, get, run_service

DATA_KEYS = {"uplink", "truth", "cloud", "link", "twin"}  # key suffix = message type
CLASS_OF_TYPE = {cls.TYPE: cls for cls in MESSAGE_TYPES}


def parser() -> ServiceParser:
    p = ServiceParser(prog="python -m services.evaluator", description=__doc__.splitlines()[0])
    p.add_argument("--log", default=None, help="MCAP file to write (default runs/<time>.mcap)")
    p.add_argument("--model", default=None, help="identified model JSON (for the bound; default: identify)")
    p.add_argument("--arch", type=ca.architecture, default="kalman", help="architecture (for the run record)")
    p.add_argument("--impairment", default="bernoulli", help="impairment model (for the run record)")
    p.add_argument("--delay", type=ca.non_negative_float, default=0.040, help="uplink delay, s (run record, bound)")
    p.add_argument("--loss", type=ca.probability, default=0.025, help="uplink loss (run record)")
    p.add_argument("--source", default="", help="the log a replay comes from (run record)")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object at the end")
    p.add_argument("--stall-timeout", type=float, default=5.0,
                   help="s without progress after the plant's end before scoring what arrived (default 5; "
                        "without an end, six times that)")
    add_run_arguments(p)
    add_common_arguments(p)
    return p


class Tally:
    """Aligned per-sample data of a run (by sample index k) and the progress of its streams."""

    def __init__(self) -> None:
        self.truth: dict[int, TruthSample] = {}
        self.twin: dict[int, float] = {}
        self.arch = ""
        self.links = 0
        self.lost = 0
        self.uplinks = 0
        self.frames = 0
        self.delivered = 0
        self.abs_err_sum = 0.0
        self.scored = 0
        self.lag: list[float] = []
        self.n: int | None = None  # samples in the run, from the plant's start message
        self.ended_at: float | None = None  # monotonic s when the plant's end arrived
        self.last_progress = self.last_truth = time.monotonic()

    def complete(self, clock: str) -> bool:
        """Everything of the run is in: the plant's end, truth, uplink, link fates, twin output and the cloud
        stream (lockstep: one frame per tick; realtime: every packet that was not lost)."""
        n = self.n
        if n is None or self.ended_at is None:
            return False
        cloud_done = self.frames >= n if clock == "lockstep" else self.delivered >= self.links - self.lost
        return (len(self.truth) >= n and len(self.twin) >= n and self.uplinks >= n and self.links >= n
                and cloud_done)

    def stalled(self, now: float, timeout_s: float) -> bool:
        """After the plant's end: nothing new for ``timeout_s``; without an end (the plant died): no ground
        truth for six times as long."""
        if self.ended_at is not None:
            return now - self.last_progress > timeout_s
        return self.n is not None and now - self.last_truth > 6 * timeout_s

    def arrays(self):
        ks = sorted(self.truth.keys() & self.twin.keys())
        tr = [self.truth[k] for k in ks]
        col = lambda name, dt=float: np.array([getattr(s, name) for s in tr], dtype=dt)  # noqa: E731
        return col("t"), col("r"), col("y"), col("u"), col("off_beam", bool), np.array([self.twin[k] for k in ks])

    def record(self, msg, log: RunLogWriter, now: float, arrival_ns: int, Ts: float) -> None:
        """Take one decoded message (already logged) into the tally; log the error once both sides are in."""
        self.last_progress = now
        if isinstance(msg, TruthSample):
            self.truth[msg.k] = msg
            self.last_truth = now
            self._score(log, msg.k, arrival_ns)
        elif isinstance(msg, TwinSample):
            self.twin[msg.k] = msg.y
            self.arch = msg.arch
            if msg.latest_k is not None:
                self.lag.append((msg.k - msg.latest_k) * Ts)
            self._score(log, msg.k, arrival_ns)
        elif isinstance(msg, LinkEvent):
            self.links += 1
            self.lost += bool(msg.lost)
        elif isinstance(msg, UplinkSample):
            self.uplinks += 1
        elif isinstance(msg, CloudFrame):
            self.frames += 1
            self.delivered += len(msg.packets)
        elif isinstance(msg, Control):
            if msg.kind == "start":
                self.n = int(msg.body.get("n", 0))
            elif msg.kind == "end":
                self.ended_at = now

    def _score(self, log: RunLogWriter, k: int, arrival_ns: int) -> None:
        if k in self.truth and k in self.twin:
            s = self.truth[k]
            e = s.r - self.twin[k]
            self.abs_err_sum += abs(e)
            self.scored += 1
            log.write(ERROR_TOPIC, "twinsync.ErrorSample", ERROR_SCHEMA,
                      {"k": k, "t": s.t, "e_true": e, "e_measured": s.y - self.twin[k], "band": 0.02 * abs(s.r)},
                      arrival_ns, arrival_ns)


def body(sh: Shell) -> int:
    args = sh.args
    scenario = scenario_of(args)
    model = load_model(args.model, args.seed, "evaluator")
    pc = PlantConfig()
    meta = RunMeta(seed=args.seed, clock=args.clock, arch=args.arch, scenario=scenario.name,
                   impairment=args.impairment, delay_s=args.delay, loss=args.loss, namespace=sh.keys.namespace,
                   plant=sh.keys.plant, Ts=pc.Ts, process_var=pc.process_var, measurement_var=pc.measurement_var,
                   source=args.source)
    path = Path(args.log or f"runs/{time.strftime('%Y%m%d-%H%M%S')}-{args.arch}-{args.clock}.mcap")
    inbox = sh.subscribe(f"{sh.keys.prefix}/**", maxsize=16384)
    prefix_len = len(sh.keys.prefix) + 1
    with sh.critical():  # a signal never cuts an MCAP write: it is raised once the write is done
        log = open_run_log(path, meta, model, versions())
    with log:
        sh.announce()
        sh.wait_for({"plant", "proxy", "twin"})
        print(f"evaluator: logging to {path}", flush=True)
        tally = Tally()
        next_line = time.monotonic() + 1.0
        while True:
            item = get(inbox, 0.1)
            now = time.monotonic()
            if item is not None:
                key, payload, arrival_ns = item
                suffix = key[prefix_len:]
                mtype = "control" if suffix.startswith("control/") else suffix if suffix in DATA_KEYS else None
                if mtype is None:
                    sh.count_bad(key, "not a twinsync key")
                elif (msg := sh.decode(key, payload, CLASS_OF_TYPE[mtype])) is not None:
                    with sh.critical():
                        cls = type(msg)
                        log.write_json(TOPIC_OF_TYPE[cls.TYPE], *schema_for(cls), payload, arrival_ns,
                                       getattr(msg, "sent_ns", None) or arrival_ns)
                        tally.record(msg, log, now, arrival_ns, pc.Ts)
            if now >= next_line:
                next_line = now + 1.0
                _live_line(tally)
            complete = tally.complete(args.clock)
            if complete or tally.stalled(now, args.stall_timeout):
                break
        if not complete:
            print(f"evaluator: warning: scoring an incomplete run ({len(tally.truth)} truth, {len(tally.twin)} twin "
                  f"samples of {tally.n})", file=sys.stderr, flush=True)
        t, r, y, u, off, y_twin = tally.arrays()
        if len(t) == 0:
            print("evaluator: no aligned samples to score", file=sys.stderr)
            return 1
        result = run_result(meta, model, tally.arch, t, r, y, u, off, y_twin, tally.lost)
        result["log"] = str(path)
        with sh.critical():
            log.add_metadata("summary", {"json": json.dumps(result)})
        sh.publish(sh.keys.control("done"), Control(sh.keys.plant, "done", {"log": str(path)}))
    if args.json:
        print(json.dumps(result, indent=2), flush=True)
    else:
        print(format_table(result, title=f"run: {tally.arch}, clock {args.clock}, seed {args.seed}, "
                                         f"{result['packets_lost']} packets lost"), flush=True)
        print(f"log: {path}", flush=True)
    return 0


def _live_line(tally: Tally) -> None:
    mean = tally.abs_err_sum / tally.scored if tally.scored else float("nan")
    loss = tally.lost / tally.links if tally.links else 0.0
    lag = 1000 * float(np.mean(tally.lag[-100:])) if tally.lag else float("nan")
    total = f"/{tally.n}" if tally.n else ""
    print(f"evaluator: samples {tally.scored}{total} | mean|e| {mean:.4f} m | loss seen {loss:.1%} | "
          f"twin lag {lag:.0f} ms", flush=True)


def main(argv: list[str] | None = None) -> int:
    return run_service("evaluator", parser(), body, argv)


if __name__ == "__main__":
    sys.exit(main())
