"""fleet evaluator service: takes every stream of a fleet's run (``<namespace>/fleet/**``) into one MCAP file (one
topic per stage, ``/fleet/truth`` etc., a column per plant; the start message names the plants' order), aligns
truth and twin outputs per tick (:class:`twinsync.nodes.fleet_tally.FleetTally`), prints a live line each second
and at the end the per-plant and fleet-wide metrics (``--json``: one JSON object), also kept in the log's
``summary`` metadata.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from twinsync.fleet.report import format_fleet, result_of
from twinsync.limits import Refusal
from twinsync.logs.mcap_log import RunLogWriter
from twinsync.logs.run_log import RUN_ID_RECORD, RunMeta, versions
from twinsync.logs.run_log import TOPICS as RUN_TOPICS
from twinsync.logs.run_log import schema_for as run_schema_for
from twinsync.logs.segment_paths import default_fleet_log
from twinsync.nodes.fleet_tally import FleetTally
from twinsync.nodes.rejections import RejectionTally, counted_only, key_problem
from twinsync.scoring.result import to_json
from twinsync.services.fleet.shell import FleetShell, fleet_parser
from twinsync.services.runtime.shell import INCOMPLETE_EXIT, Shell, finish_run, get, load_model, run_service
from twinsync.wire.fleet import (
    TOPICS,
    FleetCloud,
    FleetError,
    FleetTwin,
    FleetTwinPart,
    decode,
    encode,
    schema_for,
    stage_of,
)
from twinsync.wire.messages import Control, Rejection
from twinsync.wire.messages import encode as encode_message

SCHEMAS = {cls: schema_for(cls) for cls in TOPICS}
CHUNK_BYTES = 256 * 1024  # MCAP chunk size (see _open_log)
LOG_COMPRESSION = "lz4"  # a fleet's chunks: zstd (level 3) took ~0.8 ms a tick at N = 200, lz4 ~0.3 (larger file)
SHARD_GRACE_S = 1.0  # s without a twin part, every bucket's last tick in, before a sharded run's gaps are gaps
MAX_EARLY = 10_000  # messages kept from before the start message (beyond: counted as bad)


def parser():
    p = fleet_parser("python -m twinsync.services.fleet.evaluator", __doc__.split("\n\n")[0])
    p.add_argument("--log", default=None,
                   help="MCAP file to write (default runs/<time>-fleet<N>-<arch>-<clock>-<run id>.mcap); never an "
                        "existing one")
    p.add_argument("--force", action="store_true", help="replace --log if it exists")
    p.add_argument("--model", default=None, help="identified model JSON (default: identify)")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object at the end")
    p.add_argument("--stall-timeout", type=float, default=5.0,
                   help="s without progress after the plant's end before scoring what arrived (default 5)")
    p.add_argument("--live", default=None, metavar="[HOST:]PORT",
                   help="serve every logged channel and /fleet/live (twinsync.fleet.live) to the Foxglove app")
    p.add_argument("--live-plants", default=None, metavar="ID,ID",
                   help="--live: the plants whose error /fleet/live carries (default the first 4)")
    from twinsync.services.runtime.live_view import add_live_wait

    add_live_wait(p)
    return p


def _live(sh: Shell, fs: FleetShell, log):
    """--live: (the log teed to a Foxglove server that also gets /fleet/live, the server), or (log, None)."""
    from twinsync.fleet.live import LIVE_TOPIC, FleetLiveView, encode_live, live_schema, selected_plants
    from twinsync.services.runtime.live_view import LiveView, Teed, parse_address
    from twinsync.services.runtime.shell import BadInput

    args = sh.args
    if args.live is None:
        return log, None
    try:
        view = FleetLiveView(fs.fleet.ids, selected_plants(fs.fleet.ids, args.live_plants), sh.cfg.plant.Ts)
        host, port = parse_address(args.live)
    except ValueError as exc:
        raise BadInput(str(exc)) from None
    error_topic, (name, schema) = TOPICS[FleetError], live_schema()
    topics = [(TOPICS[c], *SCHEMAS[c]) for c in TOPICS] + [(RUN_TOPICS[Control], *run_schema_for(Control)),
                                                          (LIVE_TOPIC, name, schema)]
    try:
        live = LiveView(host, port, name=f"twinsync fleet {sh.cfg.namespace}", topics=topics)
    except Exception as exc:  # noqa: BLE001 - the port taken, a bad host: one line
        raise BadInput(f"cannot serve the live view on {args.live} ({exc})") from None
    print(f"evaluator: live view on {live.url} (Foxglove: Open connection, Foxglove WebSocket; {LIVE_TOPIC} "
          f"follows {', '.join(view.selected)})", flush=True)
    seen = 0

    def after(topic: str, data: bytes, log_ns: int) -> None:
        nonlocal seen
        if topic != error_topic:
            return
        seen += 1
        if (seen - 1) % view.every == 0:  # errors come a tick each, in order: decoded only when due
            err = decode(data, FleetError)
            live.log(LIVE_TOPIC, name, schema, encode_live(view.summary(err.k, err.t, err.e_true)), log_ns)

    return Teed(log, live, after), live


def body(sh: Shell) -> int:
    fs = FleetShell(sh)
    args, cfg = sh.args, sh.cfg
    model = load_model(args.model, cfg, "evaluator")
    meta = RunMeta(config=cfg, arch=cfg.twin.arch)
    path = _log_path(sh, fs)
    # the fleet's keys, and its plants' own (a pair's keys: nothing of a fleet run is sent there, what is is counted)
    ours, plants = sh.keys.prefix + "/", frozenset(fs.fleet.ids)
    inbox = sh.subscribe(f"{cfg.namespace}/**", maxsize=16384,
                         keep=lambda key: key.startswith(ours) or key.split("/", 2)[1] in plants)
    with sh.critical():
        log = _open_log(path, meta, model, sh.run_id, exclusive=not args.force)
        log.add_metadata("fleet", {"toml": fs.fleet.to_toml(), "plants": ",".join(fs.fleet.ids)})
    try:
        log, live = _live(sh, fs, log)
    except BaseException:
        log.finish()
        raise
    try:
        return _evaluate(sh, fs, model, path, log, inbox, live)
    finally:
        if live is not None:
            live.close()


def _evaluate(sh: Shell, fs: FleetShell, model, path: Path, log, inbox, live) -> int:
    """Take every stream of the fleet's run (``inbox``) into ``log`` (and ``live``) until it is complete; score it."""
    args = sh.args
    try:
        with log:
            run = FleetEvaluation(sh, fs, log)  # (from now on, its own rejections are logged)
            if live is not None and args.live_wait is not None:
                live.hold_start(args.live_wait)
            sh.announce("evaluator")
            sh.wait_for({"plant", "proxy"} | fs.twin_services())
            sh.realtime_settled()
            print(f"evaluator: fleet of {fs.n}, logging to {path}", flush=True)
            complete = run.take_all(inbox)
            result, complete = run.score(model, path, complete)
            finish_run(sh, log, result, path)
    finally:
        sh.on_rejection = counted_only  # (the log is finished)
    if args.json:
        print(json.dumps(to_json(result), indent=2), flush=True)
    else:
        print(format_fleet(result), flush=True)
    return 0 if complete else INCOMPLETE_EXIT


class FleetEvaluation:
    """A fleet's run as the evaluator takes it: each subscriber item checked by the tally
    (:class:`~twinsync.nodes.fleet_tally.FleetTally`), logged with its error columns; a sharded fleet's twin parts
    joined into rows (:class:`~twinsync.fleet.shard.TwinRows`); what comes before the start message kept until it
    comes (another process's path may be quicker)."""

    def __init__(self, sh: Shell, fs: FleetShell, log) -> None:
        self.sh, self.fs, self.log = sh, fs, log
        cfg = sh.cfg
        self.prefix = sh.keys.prefix + "/"
        self.prefix_len = len(self.prefix)
        self.control_schema = run_schema_for(Control)
        self.tally = FleetTally(fs.n, cfg.plant.Ts, cfg.clock)
        self.rows = None
        if fs.fleet.buckets is not None:
            from twinsync.fleet.shard import TwinRows

            self.rows = TwinRows(fs.fleet.ids, fs.fleet.buckets, cfg.n_samples)
            self.tally.cloud_frames = len(fs.nonempty_buckets)
        self.lockstep = cfg.clock == "lockstep"
        self.Ts_ns = round(cfg.plant.Ts * 1e9)
        self.early: list[tuple] = []  # data before the start message
        #: every service's rejections logged (a sharded fleet's twin processes each apart), and the evaluator's own
        self.rejections = RejectionTally(workers=fs.fleet.buckets is not None)
        sh.on_rejection = self.own_rejection

    def take_all(self, inbox) -> bool:
        """The loop: every item taken, a live line each second, until the run is complete (True) or stalled, or a
        sharded run's twins' output has gaps that stay (a worker gone)."""
        tally, rows, stall_timeout = self.tally, self.rows, self.sh.args.stall_timeout
        next_line = time.monotonic() + 1.0
        while True:
            item = get(inbox, 0.1)
            now = time.monotonic()
            if item is not None:
                self.take(*item, now)
            if now >= next_line:
                next_line = now + 1.0
                print(tally.live_line(), flush=True)
            complete = tally.complete()
            if complete or tally.stalled(now, stall_timeout):
                return complete
            if rows is not None and tally.complete(twin=False) and rows.settled(now, SHARD_GRACE_S):
                return False  # a sharded run with gaps in its twins' output (a worker gone): recorded, incomplete

    def take(self, key: str, payload: bytes, arrival_ns: int, now: float) -> None:
        """One subscriber item: a control message, or a stage's columns checked, logged and recorded."""
        sh, tally, rows = self.sh, self.tally, self.rows
        if not key.startswith(self.prefix):
            sh.count_bad(key, Refusal("plant-key", "a message on a plant's own key in a fleet run (the fleet's "
                                                   f"streams are {self.prefix}...)"))
            return
        suffix = key[self.prefix_len:]
        if suffix.startswith("control/"):
            self.take_control(key, payload, arrival_ns, now)
            return
        if suffix.startswith("rejected/"):
            self.take_rejection(key, suffix[len("rejected/"):], payload, arrival_ns, now)
            return
        cls, where = stage_of(suffix)
        if cls is None or (cls is FleetTwinPart and rows is None) or (cls is FleetTwin and rows is not None):
            if not suffix.startswith("alive/"):
                sh.count_bad(key, "not a fleet key")
            return
        if tally.n is None and len(self.early) < MAX_EARLY:
            self.early.append((key, payload, arrival_ns))
            return
        if (msg := self.fs.decode((key, payload), cls)) is None:
            return
        if cls is FleetTwinPart:  # a sharded fleet's worker's buckets: logged as it came, the row once whole
            if (row := self.take_twin_part(key, payload, msg, where, arrival_ns, now)) is None:
                return
            msg, cls, payload = row, FleetTwin, encode(row)
        if (why := tally.check(msg)) is not None:
            sh.count_bad(key, why)
            return
        k = msg.tick if cls is FleetCloud else msg.k
        log_ns = self._grid_ns(k) if self.lockstep and k is not None else arrival_ns
        with sh.critical():
            self.log.write_json(TOPICS[cls], *SCHEMAS[cls], payload, log_ns, arrival_ns)
            if (err := tally.record(msg, now, arrival_ns)) is not None:
                self.log.write_json(TOPICS[FleetError], *SCHEMAS[FleetError], encode(err),
                                    self._grid_ns(err.k) if self.lockstep else arrival_ns, arrival_ns)

    def _grid_ns(self, k: int) -> int:
        """Lockstep: sample k's log time (Unix ns) on the run's virtual grid, t0 + k Ts."""
        return self.tally.t0_ns + k * self.Ts_ns

    def take_rejection(self, key: str, service: str, payload: bytes, arrival_ns: int, now: float) -> None:
        """A service's rejection report (on ``rejected/<service>``; a sharded fleet's twin processes each as
        ``twin-<worker>``): checked (:class:`~twinsync.nodes.rejections.RejectionTally`), logged on ``/rejected``,
        summed into the run's summary."""
        msg = self.sh.decode(key, payload, Rejection)
        if msg is None:
            return
        why = key_problem(msg, key, service) or self.rejections.problem(msg, now)
        if why is not None:
            self.sh.count_bad(key, why)
            return
        self.log_rejection(msg, payload, arrival_ns)

    def log_rejection(self, msg: Rejection, payload: bytes, arrival_ns: int) -> None:
        """A rejection on ``/rejected``, at its sample's place on the grid in lockstep (the run's end for a final
        count), when it arrived in real time."""
        log_ns = arrival_ns
        if self.lockstep and self.tally.n is not None:
            k = msg.k if msg.k is not None and 0 <= msg.k < self.tally.n else self.tally.n
            log_ns = self._grid_ns(k)
        with self.sh.critical():
            self.log.write_json(RUN_TOPICS[Rejection], *run_schema_for(Rejection), payload, log_ns, arrival_ns)
        self.rejections.add(msg, time.monotonic())

    def own_rejection(self, msg: Rejection) -> None:
        """The evaluator's own rejection report (the shell's ``on_rejection``): logged, never published."""
        self.log_rejection(msg, encode_message(msg), time.time_ns())

    def final_counts(self) -> dict:
        """The evaluator's own counts logged as final ones where the rate held them back, then every service's
        summed (:meth:`~twinsync.nodes.rejections.RejectionTally.summary`); what it refuses after this is counted
        only (the log is finishing)."""
        sh = self.sh
        for own in sh.own_finals(self.rejections.latest):
            self.own_rejection(own)
        sh.on_rejection = counted_only
        return self.rejections.summary()

    def take_control(self, key: str, payload: bytes, arrival_ns: int, now: float) -> None:
        """A control message: the start (the fleet's; then what came before it is taken) or the end, logged."""
        sh, tally = self.sh, self.tally
        msg = sh.decode(key, payload, Control)
        if msg is None:
            return
        if msg.kind == "start":
            if tally.n is not None or not self.fs.check_start(key, msg.body):
                return
            tally.start(msg.body, now)
            if sh.run_id is None and isinstance(msg.body.get("run_id"), str):
                with sh.critical():
                    self.log.add_metadata(RUN_ID_RECORD, {"run_id": msg.body["run_id"]})
        elif msg.kind == "end":
            tally.end(now)
        with sh.critical():
            self.log.write_json(RUN_TOPICS[Control], *self.control_schema, payload,
                                tally.t0_ns if self.lockstep and tally.n is not None else arrival_ns, arrival_ns)
        if msg.kind == "start":
            for e in self.early:
                self.take(*e, now)
            self.early.clear()

    def take_twin_part(self, key: str, payload: bytes, part: FleetTwinPart, worker: str, arrival_ns: int,
                       now: float) -> FleetTwin | None:
        """A sharded fleet's twin part: checked, logged as it came; the tick's whole row once every bucket is in."""
        rows = self.rows
        if (why := rows.check(part)) is not None or (why := _worker_problem(part, worker)) is not None:
            self.sh.count_bad(key, why)
            return None
        with self.sh.critical():
            self.log.write_json(TOPICS[FleetTwinPart], *SCHEMAS[FleetTwinPart], payload,
                                self._grid_ns(part.k) if self.lockstep else arrival_ns, arrival_ns)
        row, dups = rows.take(part, now)
        if dups:
            self.sh.count_bad(key, f"duplicate twin part of buckets {dups[:8]} at k={part.k} (from {part.worker})")
        return row

    def score(self, model, path: Path, complete: bool) -> tuple[dict, bool]:
        """The fleet's result (nothing to score: the counts only, incomplete), and whether the run is complete."""
        fs, tally, cfg = self.fs, self.tally, self.sh.cfg
        rejected = self.final_counts()
        samples = tally.samples()
        if not complete:
            print(f"evaluator: warning: scoring an incomplete fleet run ({samples})", file=sys.stderr, flush=True)
        try:
            result = result_of(tally, fs.fleet, model, cfg.clock, complete, rejected, str(path))
        except ValueError as exc:  # no tick with both truth and twin output (e.g. every twin process gone)
            print(f"evaluator: warning: nothing to score ({exc})", file=sys.stderr, flush=True)
            complete = False
            result = result_of(tally, fs.fleet, None, cfg.clock, False, rejected, str(path), score=False)
        finally:
            tally.close()
        if self.rows is not None:
            result["shard"], per_plant = self.rows.summary(fs.fleet.ids)
            for pid, rec in per_plant.items():
                result["plants"].setdefault(pid, {}).update(rec)
        return result, complete


def _worker_problem(part: FleetTwinPart, key_worker: str) -> str | None:
    """Why a twin part on ``.../twin/<key_worker>`` is not that worker's (None: it is)."""
    return None if part.worker == key_worker else f"a twin part of worker {part.worker!r} on {key_worker!r}'s key"


def _log_path(sh: Shell, fs: FleetShell) -> Path:
    """``--log`` (default ``runs/<time>-fleet<N>-<arch>-<clock>-<run id>.mcap``), resolved; BadInput (one line) if it
    exists (without ``--force``) or is a symbolic link to nothing."""
    from twinsync.services.cli.run_args import as_named, resolved
    from twinsync.services.runtime.shell import BadInput
    from twinsync.wire.run_start import new_run_id

    args, cfg = sh.args, sh.cfg
    given = Path(args.log) if args.log else default_fleet_log(fs.n, cfg.twin.arch, cfg.clock,
                                                                sh.run_id or new_run_id())
    try:
        path = as_named(given, resolved(given, "log"))
    except ValueError as exc:
        raise BadInput(str(exc)) from None
    if path.is_dir() or (path.exists() and not args.force):
        raise BadInput(f"the log {given} {'is a folder' if path.is_dir() else 'exists'}: it is never overwritten; "
                       "give another --log, or --force to replace it")
    return path


def _open_log(path: Path, meta: RunMeta, model, run_id: str | None, exclusive: bool) -> RunLogWriter:
    """The run's log (:func:`twinsync.logs.run_log.open_run_log`'s records) in chunks of :data:`CHUNK_BYTES`: a fleet
    writes ~100 kB a tick, and compressing a default 4 MB chunk at once holds up the receipt of what arrives
    meanwhile (its arrival time, the proxy's measured lateness) by tens of ms."""
    path.parent.mkdir(parents=True, exist_ok=True)
    first = {RUN_ID_RECORD: {"run_id": run_id}} if run_id is not None else {}
    return RunLogWriter(str(path), chunk_size=CHUNK_BYTES, compression=LOG_COMPRESSION, exclusive=exclusive,
                        metadata={**first, "run": meta.to_record(), "model": {"json": model.to_json()},
                                  "versions": versions()})


def main(argv: list[str] | None = None) -> int:
    return run_service("evaluator", parser(), body, argv)


if __name__ == "__main__":
    sys.exit(main())
