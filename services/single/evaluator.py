"""evaluator service: subscribes to the plant's ground truth (a plant without truth, a PLC's edge: its measured y,
``RunConfig.reference``) and the twin's output (and everything else of the run), aligns them by sample index
(:class:`twinsync.nodes.EvaluatorNode`), prints a live line each second and, at the end, the same table as
``twinsync experiment``; logs every message to an MCAP file.

The log is the run's own: an existing file is never replaced (without ``--force``). A log of the same run (its
``run_id`` record: ``--run-id``, or the run's start got from the plant) gets the next segment (``x.seg1.mcap``...,
twinsync.logs.segments): a restarted evaluator's; a log of another run, or one with no run under way, is refused
(one line, exit 2, nothing written). A write that fails (a full disk, an I/O error) ends the evaluator with one line
naming the file, exit 3 (twinsync.errors.LogWriteError). It gets the run's start and end with a ``get`` (the plant
retains them), so one restarted mid-run scores what it sees (an incomplete prefix: counted, exit 3). Uplink samples
that no proxy drew a fate for (it was down) are counted as lost, with the outage windows in the summary
(``outages``, each with the twin's re-sync time after it), as are the twin's gaps (``twin_gaps``: restarted)
and the samples it flagged stale.
"""

from __future__ import annotations

import errno
import json
import sys
import time
from pathlib import Path

import zenoh

from twinsync.errors import LogWriteError, MissingExtra
from twinsync.limits import Refusal
from twinsync.logs.run_log import (
    RUN_ID_RECORD,
    TOPICS,
    RunMeta,
    open_run_log,
    result_of,
    schema_for,
    versions,
)
from twinsync.logs.segment_paths import default_log, is_segment, next_segment, segments_of
from twinsync.nodes import EvaluatorNode
from twinsync.nodes.credit import CreditGrant
from twinsync.nodes.outage import KWindows, OutageTracker
from twinsync.nodes.rejections import counted_only, key_problem
from twinsync.report.table import format_table
from twinsync.scoring.recovery import RecoveryStream
from twinsync.scoring.result import to_json
from twinsync.services.cli.run_args import add_config_arguments
from twinsync.services.runtime.shell import (
    INCOMPLETE_EXIT,
    LATE_JOIN_S,
    BadInput,
    ServiceParser,
    Shell,
    add_common_arguments,
    exit_service,
    finish_run,
    get,
    get_nowait,
    load_model,
    run_service,
)
from twinsync.studies.model_cache import cached_bounds
from twinsync.wire.messages import (
    BATCH_STREAMS,
    MESSAGE_TYPES,
    AlarmEvent,
    CloudFrame,
    Control,
    ErrorSample,
    FaultEvent,
    LinkEvent,
    NetChange,
    Rejection,
    TwinSample,
    UplinkSample,
    decode_all,
    encode,
    encode_credit,
    logged_errors,
    logged_json,
)

UNDER_WAY_WAIT_S = 10.0  # s an evaluator given an existing log waits for the plant, to learn the run under way
CREDIT_SILENCE_S = 2.0  # s: lockstep credit follows the truth instead of the twin's output once that is this silent
OUTAGE_HORIZON_S = 2.0  # s: an uplink sample without a link event this long after newer ones had no fate
DATA_KEYS = {"uplink", "truth", "cloud", "link", "twin", "net"}  # key suffix = message type
CLASS_OF_TYPE = {cls.TYPE: cls for cls in MESSAGE_TYPES}
CHANNELS = {cls: (topic, *schema_for(cls)) for cls, topic in TOPICS.items()}  # the log's (topic, schema name, schema)


# s: real time, the least time from one loop turn to the next (a turn takes everything queued). A turn per arrival
# woke the main thread for each of them: at 1 kHz (five messages a sample) that cost about 0.3 of a CPU more
# (bench_services.py, 8.2 against 5.5 CPU-s a 10 s run); arrivals keep their stamps, taken as they come
REALTIME_TURN_S = 0.002
#: s: once the run is complete, how long the evaluator still takes the rejection reports queued behind a flood (a
#: service's final counts held back behind hostile messages that filled the inbox), at most; none when it is empty
REPORTS_DRAIN_S = 0.5


def parser() -> ServiceParser:
    p = ServiceParser(prog="python -m twinsync.services.single.evaluator", description=__doc__.split("\n\n")[0])
    p.add_argument("--log", default=None,
                   help="MCAP file to write (default runs/<time>-<arch>-<clock>-seed<seed>-<id>.mcap: --run-id, else "
                        "a random one); if it is a log of this run, the next segment (x.seg1.mcap...) is written, "
                        "never over it")
    p.add_argument("--force", action="store_true", help="replace --log if it exists (of any run)")
    p.add_argument("--model", default=None, help="identified model JSON (for the bound; default: identify)")
    p.add_argument("--source", default="", help="the log a replay comes from (run record)")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object at the end")
    p.add_argument("--quiet", action="store_true", help="print no table at the end (its launcher prints its own)")
    p.add_argument("--live", default=None, metavar="[HOST:]PORT",
                   help="serve every logged channel live to the Foxglove app (a Foxglove WebSocket server, "
                        "loopback unless a host is given; port 0: any free one)")
    from twinsync.services.runtime.live_view import add_live_wait

    add_live_wait(p)
    p.add_argument("--stall-timeout", type=float, default=5.0,
                   help="s without progress after the plant's end before scoring what arrived (default 5; "
                        "without an end, six times that)")
    add_config_arguments(p)
    add_common_arguments(p)
    return p


def body(sh: Shell) -> int:
    args, cfg = sh.args, sh.cfg
    model = load_model(args.model, cfg, "evaluator")
    meta = RunMeta(config=cfg, arch=cfg.twin.arch, source=args.source)
    inbox = sh.subscribe(f"{sh.keys.prefix}/**", maxsize=16384)
    path = log_path(sh)
    live = None
    if args.live is not None:
        from twinsync.services.runtime.live_view import LiveView, parse_address

        try:
            live = LiveView(*parse_address(args.live),
                            topics=[(topic, *schema_for(cls)) for cls, topic in TOPICS.items()])
        except (ValueError, RuntimeError, OSError, MissingExtra) as exc:
            raise BadInput(f"cannot serve the live view on {args.live} ({exc})") from None
        print(f"evaluator: live view on {live.url} (Foxglove: Open connection, Foxglove WebSocket)", flush=True)
    with sh.critical():  # a signal never cuts an MCAP write: it is raised once the write is done
        try:
            log = open_run_log(path, meta, model, versions(), run_id=sh.run_id, exclusive=not args.force)
        except LogWriteError as exc:
            if exc.errno != errno.EEXIST:
                raise
            raise BadInput(f"the log {path} appeared meanwhile (another run's?): it is never overwritten; give "
                           "another --log, or --force to replace it") from None
    try:
        return _evaluate(sh, model, meta, path, log, inbox, live)
    finally:
        sh.on_rejection = counted_only  # the log is finished: what is refused now is only counted (said at exit)
        if live is not None:
            live.close()
        if log.finished and log.failure is None and log.message_count == 0:  # no run came: no empty log is left
            path.unlink(missing_ok=True)
            print(f"evaluator: nothing was logged; the empty log {path} is removed", file=sys.stderr, flush=True)


def _evaluate(sh: Shell, model, meta: RunMeta, path: Path, log, inbox, live) -> int:
    """Take every message of the run into the log (and the live view) until it is complete; score it."""
    args, cfg = sh.args, sh.cfg
    with log:
        if live is not None and args.live_wait is not None:
            live.hold_start(args.live_wait)
        sh.announce()
        sh.wait_for({"plant", "proxy", "twin"})
        sh.realtime_settled()
        print(f"evaluator: logging to {path}", flush=True)
        run = Evaluation(sh, log, inbox, live)
        run.take_all()
        sh.hooks.mark("complete")  # (the bench's end timeline: every message taken)
        complete, result = run.score(model, meta, path)
        if result is None:
            print("evaluator: no aligned samples to score", file=sys.stderr)
            if is_segment(path):  # a later segment: the run goes on
                sh.publish(sh.keys.control("done"), Control(sh.keys.plant, "done", {"log": str(path)}))
                return INCOMPLETE_EXIT
            return 1
        finish_run(sh, log, result, path)
    if args.json:
        print(json.dumps(to_json(result), indent=2), flush=True)
    elif not args.quiet:
        print(format_table(result, title=f"run: {run.tally.arch}, clock {cfg.clock}, {cfg.summary()}, "
                                         f"{result['packets_lost']} packets lost"), flush=True)
        print(run.tally.counts_line(), flush=True)
        print(f"log: {path}", flush=True)
    return 0 if complete else INCOMPLETE_EXIT  # scored and logged either way; the code says which


class Evaluation:
    """One run as the evaluator takes it: each subscriber item checked by the tally
    (:class:`~twinsync.nodes.EvaluatorNode`), logged (and served live) with what it derives (error samples, alarm
    changes), the outages and the twin's stale samples followed; in lockstep, the plant's credit granted. Every
    method that writes the log is called in a critical section (a signal never cuts an MCAP write)."""

    def __init__(self, sh: Shell, log, inbox, live) -> None:
        self.sh, self.log, self.inbox, self.live = sh, log, inbox, live
        cfg = self.cfg = sh.cfg
        self.prefix_len = len(sh.keys.prefix) + 1
        self.plant = sh.keys.plant
        self.tally = tally = EvaluatorNode.of_run(cfg, authenticated=sh.link.auth is not None)
        Ts = cfg.plant.Ts
        horizon = max(cfg.twin.window, round(OUTAGE_HORIZON_S / Ts))
        if cfg.clock == "lockstep":  # the plant's uplink may be up to a window (and a batch) ahead of the link fates
            horizon = max(horizon, cfg.lockstep.window + cfg.lockstep.batch)
        self.outages = OutageTracker(horizon)
        tally.recovery = RecoveryStream(Ts, 2 * horizon, self.outages.unfated)  # re-syncs, once outages are known
        self.stale = KWindows()  # twin samples flagged stale
        self.taken: set[bytes] = set()  # control payloads taken (a retained one may come by the subscription too)
        # lockstep: an end or a link's /net come before the start (their keys may overtake it, via a router), held to
        # be logged after it on the run's time: (payload, message, arrival ns)
        self.early: list[tuple] = []
        self.run_id = sh.run_id  # the run's id (None: not given; the start's, once it comes, goes into the log)
        self.pending: list = []  # the log records of the loop turn, not yet written (one write_many per turn)
        sh.on_rejection = self.log_rejection  # (before the get: what it refuses is logged, never published)
        self.retained = sh.retained(sh.keys.control_all)  # the start and end, if the run is under way (a restart)
        self.trace = sh.hooks.stage_trace(("k", "cb", "pickup")) if cfg.clock == "realtime" else None
        self.grants = CreditGrant(cfg.lockstep.window)  # lockstep: the plant's credit (twinsync.nodes.credit)
        self.credit_key = sh.keys.credit
        # to the plant only (never into this evaluator's own full inbox: its put would wait on itself), and a grant
        # dropped under congestion is superseded by the next (absolute indices, repeated on a timer)
        self.credit_pub = sh.link.signed(sh.session.declare_publisher(
            self.credit_key, encoding=zenoh.Encoding.APPLICATION_JSON, reliability=zenoh.Reliability.RELIABLE,
            congestion_control=zenoh.CongestionControl.DROP, allowed_destination=zenoh.Locality.REMOTE),
            self.credit_key) if cfg.clock == "lockstep" else None
        self.next_line = time.monotonic() + 1.0
        self.drain = cfg.clock == "realtime"  # real time: take everything queued in one loop turn (one log write)

    def take_all(self) -> None:
        """The loop: a turn per item (real time: every item queued then), the plant's credit, a live line each
        second, until the run is complete or stalled."""
        tally, outages, retained, pending, trace = self.tally, self.outages, self.retained, self.pending, self.trace
        clock, stall_timeout = self.cfg.clock, self.sh.args.stall_timeout
        while True:
            from_get = bool(retained)  # the run was under way when this evaluator came (a restart)
            item = retained.pop(0) if retained else get(self.inbox, 0.1)
            pickup = time.time_ns() if trace is not None else 0
            now = time.monotonic()
            if item is not None:
                with self.sh.critical():  # one section for the turn, its records written at once
                    self.handle(item, from_get, pickup, now, pending)
                    # real time: what else is queued now, in the same turn, until the run is complete
                    while self.drain and not retained and not tally.complete(clock, outages.lost) \
                            and (item := get_nowait(self.inbox)) is not None:
                        self.handle(item, False, time.time_ns() if trace is not None else 0, now, pending)
                    if pending:
                        self.log.write_many(pending)
                        pending.clear()
            if self.credit_pub is not None and tally.ended_at is None and (
                    upto := self.grants.due(tally.credit_progress(now, CREDIT_SILENCE_S), now)) is not None:
                self.credit_pub.put(encode_credit(self.plant, upto))
            if now >= self.next_line:
                self.next_line = now + 1.0
                print(tally.live_line(), flush=True)
            if tally.complete(clock, outages.lost) or tally.stalled(now, stall_timeout):
                with self.sh.critical():
                    self._log_early(None)  # (no start came: at their arrival)
                    self.drain_reports()
                return
            if self.drain and item is not None:
                time.sleep(REALTIME_TURN_S)  # what arrives meanwhile is stamped by the callback and queued

    def drain_reports(self) -> None:
        """The run is over: the services' rejection reports still queued (behind a flood that filled the inbox, a
        final count may come after the data it preceded) are taken, for at most :data:`REPORTS_DRAIN_S` and until
        the inbox is empty; anything else queued is not the run's any more and is left."""
        prefix = self.sh.keys.prefix + "/rejected/"
        end = time.monotonic() + REPORTS_DRAIN_S
        item = get_nowait(self.inbox)
        while item is not None:
            if item[0].startswith(prefix):
                self.handle(item, False, 0, time.monotonic(), self.pending)
            if time.monotonic() >= end:
                break
            item = get(self.inbox, 0.01)  # (a report put as room frees: at once)
        if self.pending:
            self.log.write_many(self.pending)
            self.pending.clear()

    def handle(self, item, from_get: bool, pickup: int, now: float, records: list) -> None:
        """One subscriber item (key, payload, arrival ns): taken, its log records appended to ``records`` (one
        :meth:`~twinsync.logs.mcap_log.RunLogWriter.write_many` per loop turn)."""
        key, payload, arrival_ns = item
        suffix = key[self.prefix_len:]
        if key == self.credit_key:
            return  # its own grants (the plant's to read)
        sh = self.sh
        if suffix.startswith("batch/"):  # lockstep: a stream's messages B at a time, each taken alone
            stream = suffix[len("batch/"):]
            cls = CLASS_OF_TYPE.get(stream) if stream in BATCH_STREAMS else None
            if cls is None:
                sh.count_bad(key, Refusal("not-a-key", "not a twinsync key"))
            elif (batch := sh.decode_batch(key, payload, stream)) is not None:
                if records:  # (the batch's columns follow the records already taken)
                    self.log.write_many(records)
                    records.clear()
                if not self.take_batch(batch, cls, arrival_ns, now):  # each item alone
                    for data, msg in sh.decode_items(key, batch, cls):
                        self.take(key, suffix, data, msg, arrival_ns, now, False, records)
            return
        mtype = ("control" if suffix.startswith("control/") else "rejected"
                 if suffix.startswith("rejected/") else suffix if suffix in DATA_KEYS else None)
        if suffix in ("control/start", "control/end") and payload in self.taken:
            return  # the same message again (the get's and the subscription's copies)
        if mtype is None:
            sh.count_bad(key, Refusal("not-a-key", "not a twinsync key"))
        elif (msg := sh.decode(key, payload, CLASS_OF_TYPE[mtype])) is not None:
            if self.trace is not None and type(msg) is CloudFrame and msg.packets:
                self.trace.add(msg.packets[0].k, arrival_ns, pickup)
            self.take(key, suffix, payload, msg, arrival_ns, now, from_get, records)

    def take(self, key: str, suffix: str, payload: bytes, msg, arrival_ns: int, now: float, from_get: bool,
             out: list | None = None) -> None:
        """One decoded message (alone, or an item of a batch): checked, then logged and recorded. ``out``: its log
        records (and those it derives) are appended there, for one
        :meth:`~twinsync.logs.mcap_log.RunLogWriter.write_many` of a batch."""
        tally, sh = self.tally, self.sh
        why = tally.check(msg, now)
        cls = type(msg)  # (the wire's message classes have no subclasses)
        if why is None and cls is Rejection:
            why = key_problem(msg, key, suffix[len("rejected/"):])
        if why is not None:  # well-formed but not part of this run: counted, never logged as data
            sh.count_bad(key, why)
            return
        if cls is Rejection:
            self.log_rejection(msg, payload, arrival_ns)
            return
        if cls is UplinkSample:
            self.outages.uplink(msg.k)
        elif cls is LinkEvent:
            self.outages.link(msg.k)
        elif cls is TwinSample:
            if msg.stale:
                self.stale.add(msg.k)
        elif cls is Control:
            if msg.kind == "start" and not sh.check_start(key, msg.body):
                return
            if msg.kind == "start" and self.run_id is None and isinstance(msg.body.get("run_id"), str):
                self.run_id = msg.body["run_id"]
                self.log.add_metadata(RUN_ID_RECORD, {"run_id": self.run_id})
            if msg.kind in ("start", "end"):
                self.taken.add(payload)
                if from_get and msg.kind == "start" and _under_way(msg.body):
                    tally.joined(_current_sample(msg.body))
        if tally.awaits_grid and (cls is NetChange or (cls is Control and msg.kind == "end")):
            self.early.append((payload, msg, arrival_ns))  # (neither makes a record of its own: none is lost)
            tally.record(msg, now, arrival_ns)
            return
        self._write(CHANNELS[cls], payload, payload, tally.log_time_ns(msg, arrival_ns), arrival_ns, out)
        for d in tally.record(msg, now, arrival_ns):  # error samples, alarm changes
            # (logged_json: the bytes json_bytes(to_obj(d)) would give; the live view gets encode's)
            self._write(CHANNELS[type(d)], logged_json(d), None if self.live is None else encode(d),
                        tally.log_time_ns(d, arrival_ns), arrival_ns, out)
        if cls is Control and msg.kind == "start":
            self._log_early(out)

    def _log_early(self, out: list | None) -> None:
        """What was held until the start came (lockstep: :attr:`early`), logged now; a link change the start puts
        outside the run is refused (counted) instead."""
        early, self.early = self.early, []
        refused, self.tally.refused_at_start = self.tally.refused_at_start, []
        for _net, why in refused:
            self.sh.count_bad(self.sh.keys.net, why)
        for data, msg, arrival_ns in early:
            if any(msg is net for net, _ in refused):
                continue
            self._write(CHANNELS[type(msg)], data, data, self.tally.log_time_ns(msg, arrival_ns), arrival_ns, out)

    def _write(self, channel: tuple, data: bytes, live_data: bytes | None, log_ns: int, arrival_ns: int,
               out: list | None) -> None:
        """One record into the log (``out``: appended there, written with the turn's) and the live view."""
        topic, name, schema = channel
        if out is None:
            self.log.write_json(topic, name, schema, data, log_ns, arrival_ns)
        else:
            out.append((topic, name, schema, data, log_ns, arrival_ns))
        if self.live is not None:
            self.live.log(topic, name, schema, live_data, log_ns)

    def take_batch(self, batch, cls: type, arrival_ns: int, now: float) -> bool:
        """A lockstep batch taken as a whole (:meth:`~twinsync.nodes.EvaluatorNode.take_batch`: every item
        passes, the same verdicts and numbers as :meth:`take` of each), logged at once; False (nothing taken)
        if it is not such a batch: take each item alone then."""
        payloads = batch.items  # (msgspec.Raw: the bytes each item came as, logged as they are)
        msgs = decode_all(payloads, cls)
        if msgs is None or [m.plant for m in msgs].count(self.plant) != len(msgs):
            return False
        got = self.tally.take_batch(msgs, now, arrival_ns)
        if got is None:
            return False
        times, errors, alarms = got
        k0, k1 = (msgs[0].tick, msgs[-1].tick) if cls is CloudFrame else (msgs[0].k, msgs[-1].k)
        if cls is UplinkSample:
            self.outages.uplinks(k0, k1)
        elif cls is LinkEvent:
            self.outages.links(k0, k1)
        elif cls is TwinSample:
            for m in msgs:
                if m.stale:
                    self.stale.add(m.k)
        channel = CHANNELS[cls]
        if errors is None:
            self.log.write_columns([channel], None, payloads, times, arrival_ns)
            if self.live is not None:
                for p, t in zip(payloads, times, strict=True):
                    self.live.log(*channel, bytes(p), t)
            return True
        self._write_scored_columns(channel, payloads, times, errors, alarms, arrival_ns)
        if self.live is not None:
            j = 0
            for i, (p, t, d_ns) in enumerate(zip(payloads, times, errors.times, strict=True)):
                self.live.log(*channel, bytes(p), t)
                self.live.log(*CHANNELS[ErrorSample], encode(ErrorSample(
                    self.plant, errors.k[i], errors.t[i], errors.e_true[i], errors.e_measured[i], errors.band[i])),
                    d_ns)
                while j < len(alarms) and alarms[j][0] == i:
                    self.live.log(*CHANNELS[type(alarms[j][1])], encode(alarms[j][1]), alarms[j][2])
                    j += 1
        return True

    def _write_scored_columns(self, channel: tuple, payloads, times, errors, alarms, arrival_ns: int) -> None:
        """A scored batch into the log: each item, then its error sample, then the alarm and fault changes it made."""
        data = logged_errors(self.plant, errors.k, errors.t, errors.e_true, errors.e_measured, errors.band)
        if not alarms:  # each item, then its error sample
            datas = [x for pair in zip(payloads, data, strict=True) for x in pair]
            log_times = [x for pair in zip(times, errors.times, strict=True) for x in pair]
            self.log.write_columns([channel, CHANNELS[ErrorSample]], [0, 1] * len(payloads), datas, log_times,
                                   arrival_ns)
            return
        which, datas, log_times = [], [], []
        j = 0
        for i, (p, t, d, d_ns) in enumerate(zip(payloads, times, data, errors.times, strict=True)):
            which += (0, 1)
            datas += (p, d)
            log_times += (t, d_ns)
            while j < len(alarms) and alarms[j][0] == i:
                which.append(2 if type(alarms[j][1]) is AlarmEvent else 3)
                datas.append(logged_json(alarms[j][1]))
                log_times.append(alarms[j][2])
                j += 1
        self.log.write_columns([channel, CHANNELS[ErrorSample], CHANNELS[AlarmEvent], CHANNELS[FaultEvent]], which,
                               datas, log_times, arrival_ns)

    def log_rejection(self, msg: Rejection, payload: bytes | None = None, arrival_ns: int | None = None) -> None:
        """A rejection on /rejected (a service's, or the evaluator's own: the shell's ``on_rejection``); it changes
        nothing else."""
        arrival_ns = time.time_ns() if arrival_ns is None else arrival_ns
        data = encode(msg) if payload is None else payload
        with self.sh.critical():
            if self.pending:  # (after the records of the turn taken before it)
                self.log.write_many(self.pending)
                self.pending.clear()
            log_ns = self.tally.log_time_ns(msg, arrival_ns)
            self.log.write_json(TOPICS[Rejection], *schema_for(Rejection), data, log_ns, arrival_ns)
            if self.live is not None:
                self.live.log(TOPICS[Rejection], *schema_for(Rejection), data, log_ns)
        self.tally.record(msg, time.monotonic())

    def score(self, model, meta: RunMeta, path: Path) -> tuple[bool, dict | None]:
        """Whether the run is complete, and its result (None: no aligned samples to score): the scores, counts,
        outages, re-syncs, stale windows and lateness; the evaluator's own final rejection counts logged."""
        sh, tally, outages, Ts = self.sh, self.tally, self.outages, self.cfg.plant.Ts
        outages.settle(final=True)
        complete = tally.complete(self.cfg.clock, outages.lost)
        if not complete:
            ref = tally.ref_stream
            print(f"evaluator: warning: scoring an incomplete run ({tally.logged[ref]} {ref}, "
                  f"{tally.logged['twin']} twin samples of {tally.n})", file=sys.stderr, flush=True)
        scored = tally.finish()
        if scored is None:
            return complete, None
        result = result_of(meta, model, tally.arch, scored, tally.lost + outages.lost, complete=complete,
                           samples_expected=tally.n, bounds_for=cached_bounds)  # the bound: without scipy
        for own in sh.own_finals(tally.rejections.latest):  # the evaluator's own, exactly
            self.log_rejection(own)
        result["log"] = str(path)
        if tally.rejections.latest:  # as `twinsync report` reads them from /rejected
            result["rejected"] = tally.rejections.summary()
        result["counts"] = tally.counts()
        result["packets_unfated"] = outages.lost  # of packets_lost: no proxy drew their fate (it was down)
        result.update(tally.recovery.result(outages.unfated.summary(Ts)))
        result["twin_stale"] = {"samples": len(self.stale), "windows": self.stale.summary(Ts)}
        if result["outages"] or result["twin_gaps"]:
            print(f"evaluator: recovery: {_recovery_line(result)}", flush=True)
        if (lateness := tally.lateness_summary()) is not None:
            result["lateness"] = lateness
        return complete, result


def log_path(sh: Shell) -> Path:
    """The file this evaluator writes (:func:`~twinsync.services.cli.run_args.resolved`): ``--log`` (default
    :func:`~twinsync.logs.segment_paths.default_log`) if it does not exist (or ``--force``); the next segment if it
    is a log of this run (its ``run_id`` record against ``--run-id``, else the run's start got from the plant);
    BadInput (one line, nothing written) otherwise."""
    from twinsync.logs.run_log import log_run_id
    from twinsync.services.cli.run_args import as_named, resolved
    from twinsync.wire.run_start import new_run_id

    args, cfg = sh.args, sh.cfg
    given = Path(args.log) if args.log else default_log(cfg.twin.arch, cfg.clock, cfg.seed, sh.run_id or new_run_id())
    try:
        path = as_named(given, resolved(given, "log"))
    except ValueError as exc:
        raise BadInput(str(exc)) from None
    if path.is_dir():
        raise BadInput(f"the log {given} is a folder; give a file")
    if args.force or not (path.exists() or len(segments_of(path)) > 1):
        return path
    never = "it is never overwritten; give another --log, or --force to replace it"
    theirs = log_run_id(path)
    if theirs is None:
        raise BadInput(f"the log {given} exists and records no run id: {never}")
    ours = sh.run_id or _run_under_way(sh)
    if ours is None:
        raise BadInput(f"the log {given} exists (run {theirs}) and no run is under way to add a segment to: {never}")
    if ours != theirs:
        raise BadInput(f"the log {given} is run {theirs}'s, not this run's ({ours}): {never}")
    seg = next_segment(path)
    print(f"evaluator: {given} exists (run {ours}: an earlier evaluator's); writing the next segment {seg}", flush=True)
    return seg


def _run_under_way(sh: Shell) -> str | None:
    """The run id of the start the plant retains (a run under way: the plant seen alive within
    :data:`UNDER_WAY_WAIT_S`, or ``--ready-timeout`` if shorter), None if there is none."""
    from twinsync.transport.zenoh_session import MissingServices, wait_for

    try:
        wait_for(sh.session, sh.keys, {"plant"}, min(sh.args.ready_timeout, UNDER_WAY_WAIT_S))
    except MissingServices:
        return None
    for key, payload, _ in sh.retained(sh.keys.control("start")):
        msg = sh.decode(key, payload, Control)
        rid = msg.body.get("run_id") if msg is not None and msg.kind == "start" else None
        if isinstance(rid, str):
            return rid
    return None


def _under_way(start: dict) -> bool:
    """A start got by the get was sent longer than LATE_JOIN_S ago: this evaluator joins the run under way."""
    return time.time_ns() - int(start.get("t0_ns", 0)) > LATE_JOIN_S * 1e9


def _current_sample(start: dict) -> int | None:
    """Real time: the sample the plant is at now (from the start's t0 and period); lockstep: None (unknown)."""
    if start.get("clock") != "realtime":
        return None
    return max(0, (time.time_ns() - int(start["t0_ns"])) // round(float(start["Ts"]) * 1e9))


def _recovery_line(result: dict) -> str:
    """The outages and twin gaps of a run in one line."""
    def s(v):
        return "never" if v is None else f"{v:.2f} s"

    parts = [f"proxy outage k {w['first_k']}..{w['last_k']} ({w['seconds']:.2f} s, {w['samples']} lost), twin "
             f"re-sync after it {s(w['resync_s'])}" for w in result["outages"]]
    parts += [f"twin gap k {g['first_k']}..{g['last_k']} ({g['seconds']:.2f} s), re-sync {s(g['resync_s'])}"
              for g in result["twin_gaps"]]
    return "; ".join(parts)


def main(argv: list[str] | None = None) -> int:
    return run_service("evaluator", parser(), body, argv, open_at_once=True)


if __name__ == "__main__":
    exit_service(main())
