"""evaluator service: subscribes to the plant's ground truth and the twin's output (and everything else of
the run), aligns them by sample index (:class:`twinsync.nodes.EvaluatorNode`), prints a live line each second
and, at the end, the same table as ``twinsync experiment``; logs every message to an MCAP file.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from twinsync.experiment import versions
from twinsync.limits import Limits, Refusal
from twinsync.nodes import EvaluatorNode
from twinsync.rejections import excerpt
from twinsync.run_log import (
    TOPIC_OF_TYPE,
    TOPICS,
    RunMeta,
    open_run_log,
    run_result,
    schema_for,
)
from twinsync.services.run_args import add_config_arguments
from twinsync.services.runtime import (
    INCOMPLETE_EXIT,
    BadInput,
    ServiceParser,
    Shell,
    add_common_arguments,
    get,
    load_model,
    run_service,
)
from twinsync.table import format_table
from twinsync.wire import (
    MESSAGE_TYPES,
    Control,
    Rejection,
    encode,
    to_obj,
)

DATA_KEYS = {"uplink", "truth", "cloud", "link", "twin", "net"}  # key suffix = message type
CLASS_OF_TYPE = {cls.TYPE: cls for cls in MESSAGE_TYPES}


def parser() -> ServiceParser:
    p = ServiceParser(prog="python -m twinsync.services.evaluator", description=__doc__.split("\n\n")[0])
    p.add_argument("--log", default=None, help="MCAP file to write (default runs/<time>-<arch>-<clock>.mcap)")
    p.add_argument("--model", default=None, help="identified model JSON (for the bound; default: identify)")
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
    inbox = sh.subscribe(f"{sh.keys.prefix}/**", maxsize=16384)
    live = None
    if args.live is not None:
        from twinsync.services.live_view import LiveView, parse_address

        try:
            live = LiveView(*parse_address(args.live),
                            topics=[(topic, *schema_for(cls)) for cls, topic in TOPICS.items()])
        except (ValueError, RuntimeError, OSError) as exc:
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
        print(f"evaluator: logging to {path}", flush=True)
        tally = EvaluatorNode(cfg.plant.Ts, clock=cfg.clock, limits=Limits.of(cfg), arch=cfg.twin.arch)

        def log_rejection(msg: Rejection, payload: bytes | None = None, arrival_ns: int | None = None) -> None:
            """A rejection on /rejected (a service's, or the evaluator's own); it changes nothing else."""
            arrival_ns = time.time_ns() if arrival_ns is None else arrival_ns
            data = encode(msg) if payload is None else payload
            with sh.critical():
                log_ns = tally.log_time_ns(msg, arrival_ns)
                log.write_json(TOPICS[Rejection], *schema_for(Rejection), data, log_ns, arrival_ns)
                if live is not None:
                    live.log(TOPICS[Rejection], *schema_for(Rejection), data, log_ns)
            tally.record(msg, time.monotonic())

        sh.on_rejection = log_rejection
        next_line = time.monotonic() + 1.0
        while True:
            item = get(inbox, 0.1)
            now = time.monotonic()
            if item is not None:
                key, payload, arrival_ns = item
                suffix = key[prefix_len:]
                mtype = ("control" if suffix.startswith("control/") else "rejected" if suffix.startswith("rejected/")
                         else suffix if suffix in DATA_KEYS else None)
                if mtype is None:
                    sh.count_bad(key, Refusal("not-a-key", "not a twinsync key"))
                elif (msg := sh.decode(key, payload, CLASS_OF_TYPE[mtype])) is not None:
                    why = tally.check(msg, now)
                    if why is None and isinstance(msg, Rejection) and msg.service != suffix[len("rejected/"):]:
                        why = Refusal("bad-rejection", f"a rejection by {excerpt(msg.service, 32)!r} on {key}")
                    if why is not None:  # well-formed but not part of this run: counted, never logged as data
                        sh.count_bad(key, why)
                    elif isinstance(msg, Rejection):
                        log_rejection(msg, payload, arrival_ns)
                    elif not (isinstance(msg, Control) and msg.kind == "start" and not sh.check_start(key, msg.body)):
                        with sh.critical():
                            log_ns = tally.log_time_ns(msg, arrival_ns)
                            log.write_json(TOPIC_OF_TYPE[msg.TYPE], *schema_for(type(msg)), payload, log_ns,
                                           arrival_ns)
                            if live is not None:
                                live.log(TOPIC_OF_TYPE[msg.TYPE], *schema_for(type(msg)), payload, log_ns)
                            for derived in tally.record(msg, now, arrival_ns):  # error samples, alarm changes
                                d_ns = tally.log_time_ns(derived, arrival_ns)
                                log.write(TOPICS[type(derived)], *schema_for(type(derived)), to_obj(derived), d_ns,
                                          arrival_ns)
                                if live is not None:
                                    live.log(TOPICS[type(derived)], *schema_for(type(derived)), encode(derived),
                                             d_ns)
            if now >= next_line:
                next_line = now + 1.0
                print(tally.live_line(), flush=True)
            complete = tally.complete(cfg.clock)
            if complete or tally.stalled(now, args.stall_timeout):
                break
        if not complete:
            print(f"evaluator: warning: scoring an incomplete run ({len(tally.truth)} truth, {len(tally.twin)} twin "
                  f"samples of {tally.n})", file=sys.stderr, flush=True)
        t, r, y, u, off, y_twin, alarm = tally.arrays()
        if len(t) == 0:
            print("evaluator: no aligned samples to score", file=sys.stderr)
            return 1
        result = run_result(meta, model, tally.arch, t, r, y, u, off, y_twin, tally.lost, complete=complete,
                            samples_expected=tally.n, alarm=alarm, net_changes=tally.net_changes)
        for (key, reason), count in sh.rejections.counts.items():  # the evaluator's own, exactly
            if tally.rejections.latest.get(("evaluator", key, reason)) != count:
                log_rejection(Rejection(sh.keys.plant, "evaluator", key, reason, "the final count", None, count))
        result["log"] = str(path)
        if tally.rejections.latest:  # as `twinsync report` reads them from /rejected
            result["rejected"] = tally.rejections.summary()
        if (lateness := tally.lateness_summary()) is not None:
            result["lateness"] = lateness
        with sh.critical():
            log.add_metadata("summary", {"json": json.dumps(result)})
        sh.stop_receiving()  # nothing more is read: the done must not wait on our own full queue
        sh.publish(sh.keys.control("done"), Control(sh.keys.plant, "done", {"log": str(path)}))
    if args.json:
        print(json.dumps(result, indent=2), flush=True)
    else:
        print(format_table(result, title=f"run: {tally.arch}, clock {cfg.clock}, {cfg.summary()}, "
                                         f"{result['packets_lost']} packets lost"), flush=True)
        print(f"log: {path}", flush=True)
    return 0 if complete else INCOMPLETE_EXIT  # scored and logged either way; the code says which


def main(argv: list[str] | None = None) -> int:
    return run_service("evaluator", parser(), body, argv)


if __name__ == "__main__":
    sys.exit(main())
