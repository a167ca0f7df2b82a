"""evaluator service: subscribes to the plant's ground truth and the twin's output (and everything else of
the run), aligns them by sample index (:class:`twinsync.nodes.EvaluatorNode`), prints a live line each second
and, at the end, the same table as ``twinsync experiment``; logs every message to an MCAP file.

Restart: with ``--segments`` an existing log is never overwritten: the evaluator writes the next segment
(``x.seg1.mcap``..., twinsync.logs.segments). It gets the run's start and end with a ``get`` (the plant retains
them), so one restarted mid-run scores what it sees (an incomplete prefix: counted, exit 3). Uplink samples
that no proxy drew a fate for (it was down) are counted as lost, with the outage windows in the summary
(``outages``, each with the twin's re-sync time after it), as are the twin's gaps (``twin_gaps``: restarted)
and the samples it flagged stale.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import zenoh

from twinsync.errors import MissingExtra
from twinsync.limits import Refusal
from twinsync.logs.run_log import (
    TOPICS,
    RunMeta,
    open_run_log,
    result_of,
    schema_for,
    versions,
)
from twinsync.nodes import EvaluatorNode
from twinsync.nodes.credit import CreditGrant
from twinsync.nodes.outage import KWindows, OutageTracker
from twinsync.nodes.rejections import excerpt
from twinsync.report.table import format_table
from twinsync.scoring.recovery import RecoveryStream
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
    LinkEvent,
    Rejection,
    TwinSample,
    UplinkSample,
    decode_all,
    encode,
    encode_credit,
    logged_errors,
    logged_json,
)

CREDIT_SILENCE_S = 2.0  # s: lockstep credit follows the truth instead of the twin's output once that is this silent
OUTAGE_HORIZON_S = 2.0  # s: an uplink sample without a link event this long after newer ones had no fate
DATA_KEYS = {"uplink", "truth", "cloud", "link", "twin", "net"}  # key suffix = message type
CLASS_OF_TYPE = {cls.TYPE: cls for cls in MESSAGE_TYPES}
CHANNELS = {cls: (topic, *schema_for(cls)) for cls, topic in TOPICS.items()}  # the log's (topic, schema name, schema)


# s: real time, the least time from one loop turn to the next (a turn takes everything queued). A turn per arrival
# woke the main thread for each of them: at 1 kHz (five messages a sample) that cost about 0.3 of a CPU more
# (bench_services.py, 8.2 against 5.5 CPU-s a 10 s run); arrivals keep their stamps, taken as they come
REALTIME_TURN_S = 0.002


def parser() -> ServiceParser:
    p = ServiceParser(prog="python -m twinsync.services.single.evaluator", description=__doc__.split("\n\n")[0])
    p.add_argument("--log", default=None, help="MCAP file to write (default runs/<time>-<arch>-<clock>.mcap)")
    p.add_argument("--model", default=None, help="identified model JSON (for the bound; default: identify)")
    p.add_argument("--segments", action="store_true",
                   help="never overwrite: if the log exists, write the next segment (x.seg1.mcap...; what a "
                        "restarted evaluator does under `twinsync up`)")
    p.add_argument("--source", default="", help="the log a replay comes from (run record)")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object at the end")
    p.add_argument("--live", default=None, metavar="[HOST:]PORT",
                   help="serve every logged channel live to the Foxglove app (foxglove-sdk WebSocket server, "
                        "loopback unless a host is given; port 0: any free one)")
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
    path = Path(args.log or f"runs/{time.strftime('%Y%m%d-%H%M%S')}-{cfg.twin.arch}-{cfg.clock}.mcap")
    if args.segments:
        from twinsync.logs.segment_paths import next_segment

        if (seg := next_segment(path)) != path:
            print(f"evaluator: {path} exists (an earlier evaluator's); writing the next segment {seg}", flush=True)
            path = seg
    inbox = sh.subscribe(f"{sh.keys.prefix}/**", maxsize=16384)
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
        log = open_run_log(path, meta, model, versions())
    try:
        return _evaluate(sh, model, meta, path, log, inbox, live)
    finally:
        if live is not None:
            live.close()


def _evaluate(sh: Shell, model, meta: RunMeta, path: Path, log, inbox, live) -> int:
    """Take every message of the run into the log (and the live view) until it is complete; score it."""
    args, cfg = sh.args, sh.cfg
    prefix_len = len(sh.keys.prefix) + 1
    with log:
        sh.announce()
        sh.wait_for({"plant", "proxy", "twin"})
        sh.realtime_settled()
        print(f"evaluator: logging to {path}", flush=True)
        tally = EvaluatorNode.of_run(cfg)
        Ts = cfg.plant.Ts
        horizon = max(cfg.twin.window, round(OUTAGE_HORIZON_S / Ts))
        if cfg.clock == "lockstep":  # the plant's uplink may be up to a window (and a batch) ahead of the link fates
            horizon = max(horizon, cfg.lockstep.window + cfg.lockstep.batch)
        outages = OutageTracker(horizon)
        tally.recovery = RecoveryStream(Ts, 2 * horizon, outages.unfated)  # re-syncs, once outages are known
        stale = KWindows()  # twin samples flagged stale
        retained = sh.retained(sh.keys.control_all)  # the start and end, if the run is under way (a restart)
        taken: set[bytes] = set()  # control payloads taken (a retained one may come by the subscription too)
        pending: list = []  # the log records of the loop turn, not yet written (one write_many per turn)

        def log_rejection(msg: Rejection, payload: bytes | None = None, arrival_ns: int | None = None) -> None:
            """A rejection on /rejected (a service's, or the evaluator's own); it changes nothing else."""
            arrival_ns = time.time_ns() if arrival_ns is None else arrival_ns
            data = encode(msg) if payload is None else payload
            with sh.critical():
                if pending:  # (after the records of the turn taken before it)
                    log.write_many(pending)
                    pending.clear()
                log_ns = tally.log_time_ns(msg, arrival_ns)
                log.write_json(TOPICS[Rejection], *schema_for(Rejection), data, log_ns, arrival_ns)
                if live is not None:
                    live.log(TOPICS[Rejection], *schema_for(Rejection), data, log_ns)
            tally.record(msg, time.monotonic())

        sh.on_rejection = log_rejection
        trace = sh.stage_trace(("k", "cb", "pickup")) if cfg.clock == "realtime" else None

        check, record, log_time_ns = tally.check, tally.record, tally.log_time_ns
        on_uplink, on_link, on_stale = outages.uplink, outages.link, stale.add

        def take(key: str, suffix: str, payload: bytes, msg, arrival_ns: int, now: float, from_get: bool,
                 out: list | None = None) -> None:
            """One decoded message (alone, or an item of a batch): checked, then logged and recorded. Called in a
            critical section (a signal never cuts an MCAP write). ``out``: its log records (and those it derives)
            are appended there, for one :meth:`~twinsync.logs.mcap_log.RunLogWriter.write_many` of a batch."""
            why = check(msg, now)
            cls = type(msg)  # (the wire's message classes have no subclasses)
            if why is None and cls is Rejection and msg.service != suffix[len("rejected/"):]:
                why = Refusal("bad-rejection", f"a rejection by {excerpt(msg.service, 32)!r} on {key}")
            if why is not None:  # well-formed but not part of this run: counted, never logged as data
                sh.count_bad(key, why)
                return
            if cls is Rejection:
                log_rejection(msg, payload, arrival_ns)
                return
            if cls is UplinkSample:
                on_uplink(msg.k)
            elif cls is LinkEvent:
                on_link(msg.k)
            elif cls is TwinSample:
                if msg.stale:
                    on_stale(msg.k)
            elif cls is Control:
                if msg.kind == "start" and not sh.check_start(key, msg.body):
                    return
                if msg.kind in ("start", "end"):
                    taken.add(payload)
                    if from_get and msg.kind == "start" and _under_way(msg.body):
                        tally.joined(_current_sample(msg.body))
            log_ns = log_time_ns(msg, arrival_ns)
            topic, name, schema = CHANNELS[cls]
            if out is None:
                log.write_json(topic, name, schema, payload, log_ns, arrival_ns)
            else:
                out.append((topic, name, schema, payload, log_ns, arrival_ns))
            if live is not None:
                live.log(topic, name, schema, payload, log_ns)
            derived = record(msg, now, arrival_ns)  # error samples, alarm changes
            for d in derived:
                d_ns = log_time_ns(d, arrival_ns)
                topic, name, schema = CHANNELS[type(d)]
                data = logged_json(d)  # the bytes json_bytes(to_obj(d)) would give
                if out is None:
                    log.write_json(topic, name, schema, data, d_ns, arrival_ns)
                else:
                    out.append((topic, name, schema, data, d_ns, arrival_ns))
                if live is not None:
                    live.log(topic, name, schema, encode(d), d_ns)

        plant = sh.keys.plant

        def take_batch(batch, cls: type, arrival_ns: int, now: float) -> bool:
            """A lockstep batch taken as a whole (:meth:`~twinsync.nodes.EvaluatorNode.take_batch`: every item
            passes, the same verdicts and numbers as :func:`take` of each), logged at once; False (nothing taken)
            if it is not such a batch: take each item alone then."""
            payloads = batch.items  # (msgspec.Raw: the bytes each item came as, logged as they are)
            msgs = decode_all(payloads, cls)
            if msgs is None or [m.plant for m in msgs].count(plant) != len(msgs):
                return False
            got = tally.take_batch(msgs, now, arrival_ns)
            if got is None:
                return False
            times, errors, alarms = got
            k0, k1 = (msgs[0].tick, msgs[-1].tick) if cls is CloudFrame else (msgs[0].k, msgs[-1].k)
            if cls is UplinkSample:
                outages.uplinks(k0, k1)
            elif cls is LinkEvent:
                outages.links(k0, k1)
            elif cls is TwinSample:
                for m in msgs:
                    if m.stale:
                        on_stale(m.k)
            channel = CHANNELS[cls]
            if errors is None:
                log.write_columns([channel], None, payloads, times, arrival_ns)
                if live is not None:
                    for p, t in zip(payloads, times, strict=True):
                        live.log(*channel, bytes(p), t)
                return True
            data = logged_errors(plant, errors.k, errors.t, errors.e_true, errors.e_measured, errors.band)
            if not alarms:  # each item, then its error sample
                datas = [x for pair in zip(payloads, data, strict=True) for x in pair]
                log_times = [x for pair in zip(times, errors.times, strict=True) for x in pair]
                log.write_columns([channel, CHANNELS[ErrorSample]], [0, 1] * len(msgs), datas, log_times, arrival_ns)
            else:
                which, datas, log_times = [], [], []
                j = 0
                for i, (p, t, d, d_ns) in enumerate(zip(payloads, times, data, errors.times, strict=True)):
                    which += (0, 1)
                    datas += (p, d)
                    log_times += (t, d_ns)
                    while j < len(alarms) and alarms[j][0] == i:
                        which.append(2)
                        datas.append(logged_json(alarms[j][1]))
                        log_times.append(alarms[j][2])
                        j += 1
                log.write_columns([channel, CHANNELS[ErrorSample], CHANNELS[AlarmEvent]], which, datas, log_times,
                                  arrival_ns)
            if live is not None:
                j = 0
                for i, (p, t, d_ns) in enumerate(zip(payloads, times, errors.times, strict=True)):
                    live.log(*channel, bytes(p), t)
                    live.log(*CHANNELS[ErrorSample], encode(ErrorSample(
                        plant, errors.k[i], errors.t[i], errors.e_true[i], errors.e_measured[i], errors.band[i])), d_ns)
                    while j < len(alarms) and alarms[j][0] == i:
                        live.log(*CHANNELS[AlarmEvent], encode(alarms[j][1]), alarms[j][2])
                        j += 1
            return True

        lockstep = cfg.clock == "lockstep"
        grants = CreditGrant(cfg.lockstep.window)  # lockstep: the plant's credit (twinsync.nodes.credit)
        credit_key = sh.keys.credit
        # to the plant only (never into this evaluator's own full inbox: its put would wait on itself), and a grant
        # dropped under congestion is superseded by the next (absolute indices, repeated on a timer)
        credit_pub = sh.session.declare_publisher(
            credit_key, encoding=zenoh.Encoding.APPLICATION_JSON, reliability=zenoh.Reliability.RELIABLE,
            congestion_control=zenoh.CongestionControl.DROP, allowed_destination=zenoh.Locality.REMOTE) \
            if lockstep else None
        next_line = time.monotonic() + 1.0
        drain = cfg.clock == "realtime"  # real time: take everything queued in one loop turn (one log write)

        def handle(item, from_get: bool, pickup: int, now: float, records: list) -> None:
            """One subscriber item (key, payload, arrival ns): taken, its log records appended to ``records`` (one
            :meth:`~twinsync.logs.mcap_log.RunLogWriter.write_many` per loop turn). Called in a critical section."""
            key, payload, arrival_ns = item
            suffix = key[prefix_len:]
            if key == credit_key:
                return  # its own grants (the plant's to read)
            if suffix.startswith("batch/"):  # lockstep: a stream's messages B at a time, each taken alone
                stream = suffix[len("batch/"):]
                cls = CLASS_OF_TYPE.get(stream) if stream in BATCH_STREAMS else None
                if cls is None:
                    sh.count_bad(key, Refusal("not-a-key", "not a twinsync key"))
                elif (batch := sh.decode_batch(key, payload, stream)) is not None:
                    if records:  # (the batch's columns follow the records already taken)
                        log.write_many(records)
                        records.clear()
                    if not take_batch(batch, cls, arrival_ns, now):  # each item alone
                        for data, msg in sh.decode_items(key, batch, cls):
                            take(key, suffix, data, msg, arrival_ns, now, False, records)
                return
            mtype = ("control" if suffix.startswith("control/") else "rejected"
                     if suffix.startswith("rejected/") else suffix if suffix in DATA_KEYS else None)
            if suffix in ("control/start", "control/end") and payload in taken:
                return  # the same message again (the get's and the subscription's copies)
            if mtype is None:
                sh.count_bad(key, Refusal("not-a-key", "not a twinsync key"))
            elif (msg := sh.decode(key, payload, CLASS_OF_TYPE[mtype])) is not None:
                if trace is not None and type(msg) is CloudFrame and msg.packets:
                    trace.add(msg.packets[0].k, arrival_ns, pickup)
                take(key, suffix, payload, msg, arrival_ns, now, from_get, records)

        while True:
            from_get = bool(retained)  # the run was under way when this evaluator came (a restart)
            item = retained.pop(0) if retained else get(inbox, 0.1)
            pickup = time.time_ns() if trace is not None else 0
            now = time.monotonic()
            if item is not None:
                with sh.critical():  # one section for the turn, its records written at once
                    handle(item, from_get, pickup, now, pending)
                    # real time: what else is queued now, in the same turn, until the run is complete
                    while drain and not retained and not tally.complete(cfg.clock, outages.lost) \
                            and (item := get_nowait(inbox)) is not None:
                        handle(item, False, time.time_ns() if trace is not None else 0, now, pending)
                    if pending:
                        log.write_many(pending)
                        pending.clear()
            if credit_pub is not None and tally.ended_at is None and (
                    upto := grants.due(tally.credit_progress(now, CREDIT_SILENCE_S), now)) is not None:
                credit_pub.put(encode_credit(sh.keys.plant, upto))
            if now >= next_line:
                next_line = now + 1.0
                print(tally.live_line(), flush=True)
            complete = tally.complete(cfg.clock, outages.lost)
            if complete or tally.stalled(now, args.stall_timeout):
                break
            if drain and item is not None:
                time.sleep(REALTIME_TURN_S)  # what arrives meanwhile is stamped by the callback and queued
        sh.timeline.mark("complete")  # (the bench's end timeline: every message taken)
        outages.settle(final=True)
        complete = tally.complete(cfg.clock, outages.lost)
        if not complete:
            print(f"evaluator: warning: scoring an incomplete run ({tally.logged['truth']} truth, "
                  f"{tally.logged['twin']} twin samples of {tally.n})", file=sys.stderr, flush=True)
        scored = tally.finish()
        if scored is None:
            print("evaluator: no aligned samples to score", file=sys.stderr)
            if args.segments and path.name != Path(args.log or path).name:  # a later segment: the run goes on
                sh.publish(sh.keys.control("done"), Control(sh.keys.plant, "done", {"log": str(path)}))
                return INCOMPLETE_EXIT
            return 1
        result = result_of(meta, model, tally.arch, scored, tally.lost + outages.lost, complete=complete,
                           samples_expected=tally.n, bounds_for=cached_bounds)  # the bound: without scipy
        for (key, reason), count in sh.rejections.counts.items():  # the evaluator's own, exactly
            if tally.rejections.latest.get(("evaluator", key, reason)) != count:
                log_rejection(Rejection(sh.keys.plant, "evaluator", key, reason, "the final count", None, count))
        result["log"] = str(path)
        if tally.rejections.latest:  # as `twinsync report` reads them from /rejected
            result["rejected"] = tally.rejections.summary()
        result["counts"] = tally.counts()
        result["packets_unfated"] = outages.lost  # of packets_lost: no proxy drew their fate (it was down)
        result.update(tally.recovery.result(outages.unfated.summary(Ts)))
        result["twin_stale"] = {"samples": len(stale), "windows": stale.summary(Ts)}
        if result["outages"] or result["twin_gaps"]:
            print(f"evaluator: recovery: {_recovery_line(result)}", flush=True)
        if (lateness := tally.lateness_summary()) is not None:
            result["lateness"] = lateness
        finish_run(sh, log, result, path)
    if args.json:
        print(json.dumps(result, indent=2), flush=True)
    else:
        print(format_table(result, title=f"run: {tally.arch}, clock {cfg.clock}, {cfg.summary()}, "
                                         f"{result['packets_lost']} packets lost"), flush=True)
        print(tally.counts_line(), flush=True)
        print(f"log: {path}", flush=True)
    return 0 if complete else INCOMPLETE_EXIT  # scored and logged either way; the code says which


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
