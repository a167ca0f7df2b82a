"""The thin shell every service shares: one object (:class:`Shell`) that a service's body uses, made of the
runtime's parts -- its Zenoh session and keys (:mod:`~twinsync.services.runtime.session`), its liveliness and peers
(:mod:`~twinsync.services.runtime.peers`), its rejection reports and the decoding that refuses
(:mod:`~twinsync.services.runtime.rejections`), its signals and exit codes (:mod:`~twinsync.services.runtime.shutdown`)
and its bench-only diagnostics (:class:`~twinsync.diagnostics.hooks.BenchHooks`) -- and the service's life:
flags, :func:`run_service` (parse, open, run the body, close on every path) and the evaluator's end of a run.

The names a service needs from the runtime are all here (``__all__``), wherever their part defines them.
"""

from __future__ import annotations

import argparse
import gc
import json
import queue
import sys
from collections import Counter
from collections.abc import Callable
from typing import Any

import zenoh

import twinsync.services as _services
from twinsync.config import ConfigError, RunConfig
from twinsync.diagnostics.hooks import BenchHooks
from twinsync.errors import LogWriteError
from twinsync.nodes.rejections import FINAL, RejectionLimiter
from twinsync.scoring.result import to_json
from twinsync.services.cli.run_args import config_from_args
from twinsync.services.runtime.peers import LATE_JOIN_S, PEER_GRACE_S, Peers, PeerWatch, Retained, peer_gone
from twinsync.services.runtime.rejections import Intake, RejectionReporter
from twinsync.services.runtime.session import (
    SPIN_LEAD_NS,
    ServiceSession,
    arrivals_until,
    get,
    get_nowait,
    get_until,
    queued_at,
)
from twinsync.services.runtime.shutdown import (
    INCOMPLETE_EXIT,
    PEER_GONE_EXIT,
    BadInput,
    Interrupts,
    Shutdown,
    exit_service,
)
from twinsync.sysid.model import IdentifiedModel
from twinsync.transport.inbox import Inbox
from twinsync.wire.messages import Batch, Control, Rejection
from twinsync.wire.run_start import RUN_ID_HEX

__all__ = ["INCOMPLETE_EXIT", "LATE_JOIN_S", "PEER_GONE_EXIT", "PEER_GRACE_S", "SPIN_LEAD_NS", "BadInput",
           "Interrupts", "PeerWatch", "Retained", "ServiceParser", "Shell", "Shutdown", "add_common_arguments",
           "arrivals_until", "exit_service", "finish_run", "get", "get_nowait", "get_until", "load_model", "peer_gone",
           "queued_at", "run_service"]

GC_GEN0_REALTIME = 50_000  # real time: allocations between two young collections (Python's default is 700)


def add_common_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("zenoh")
    g.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7451 (repeatable)")
    g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="zenoh endpoint to connect to (repeatable)")
    g.add_argument("--zenoh-config", default=None, metavar="FILE",
                   help="zenoh JSON5 config file (default: $ZENOH_CONFIG, else loopback peer, scouting off)")
    g.add_argument("--ready-timeout", type=float, default=30.0,
                   help="seconds to wait for the other services before naming the missing ones (default 30)")
    g.add_argument("--run-id", type=_run_id, default=None, metavar="ID",
                   help="the run's id (`twinsync up` gives every service one): a start of another run is refused, "
                        "the plant sends it in its start (a plant started without one picks one), the evaluator "
                        "writes it in the log's metadata (without one: the start's)")
    g.add_argument("--peer-grace", type=float, default=PEER_GRACE_S, metavar="S",
                   help=f"seconds a peer this service needs may be gone before it ends, the run incomplete (default "
                        f"{PEER_GRACE_S:g}; `twinsync up --restart on-failure` gives more, time for a restart)")
    a = p.add_argument_group("message authentication")
    a.add_argument("--secret", default=None, metavar="FILE",
                   help="the run secret (64 hex digits, mode 0600): every message is sent with its MAC, and one "
                        "without the run's is refused (`twinsync up` writes one for each run; `twinsync secret FILE` "
                        "makes one for a deployment). Required unless --insecure")
    a.add_argument("--insecure", action="store_true",
                   help="no message authentication: nothing is tagged, nothing checked (any process that reaches "
                        "this service's endpoints can send it the run's messages)")


def _run_id(text: str) -> str:
    """``--run-id``: a run id (:func:`twinsync.wire.run_start.check_run_id`)."""
    from twinsync.wire.run_start import check_run_id

    try:
        return check_run_id(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


class Shell:
    """One service's connection to the system: its name, flags (``args``) and run configuration (``cfg``), and its
    parts -- ``link`` (the session and ``keys``), ``peers``, ``reports`` (what it refused, told the evaluator),
    ``intake`` (decoding that refuses), ``interrupts`` and ``hooks`` -- whose methods a service calls on the shell.
    ``link``: a session opened already (default: one opened for this service; ``open_at_once``: without waiting for
    connect endpoints that are not up yet, :data:`~twinsync.services.runtime.session.OPEN_AT_ONCE_DELAY_MS`)."""

    def __init__(self, name: str, args: argparse.Namespace, cfg: RunConfig, interrupts: Interrupts | None = None, *,
                 hooks: BenchHooks | None = None, open_at_once: bool = False,
                 link: ServiceSession | None = None) -> None:
        self.name, self.args, self.cfg = name, args, cfg
        self.interrupts = Interrupts() if interrupts is None else interrupts
        self.hooks = BenchHooks(name) if hooks is None else hooks
        self.link = ServiceSession(name, args, cfg, self.hooks, open_at_once) if link is None else link
        self.keys = self.link.keys
        self.session: zenoh.Session = self.link.session
        self._closing = self.link.closing  # set once the subscriber callbacks drop what arrives (a shard reads it)
        self.peers = Peers(name, self.link, args, self.hooks)
        self.reports = RejectionReporter(name, self.keys.plant,
                                         lambda msg: self.publish(self.keys.rejected(self.reports.reporter), msg))
        auth = getattr(self.link, "auth", None)  # the run's id: --run-id, else its secret's (run_start.run_id_for)
        run_id = getattr(args, "run_id", None) or (auth.run_id[:RUN_ID_HEX] if auth is not None else None)
        self.intake = Intake(self.keys, cfg, self.reports.count_bad, self.hooks, run_id)
        self.link.refused.sink = lambda key, why, n: self.reports.count_bad(key, why, times=n)

    @property
    def run_id(self) -> str | None:
        """The run's id: ``--run-id``, else the run secret's (None: neither, an ``--insecure`` service alone)."""
        return self.intake.run_id

    # -- session and keys (twinsync.services.runtime.session) ----------------------------------------------------
    def subscribe(self, key: str, maxsize: int = 4096, into: Inbox | queue.Queue | None = None,
                  wake: Inbox | queue.Queue | None = None, keep: Callable[[str], bool] | None = None) -> Inbox:
        """A bounded queue of (key, payload, arrival ns) for ``key`` (:meth:`ServiceSession.subscribe`)."""
        return self.link.subscribe(key, maxsize, into, wake, keep)

    def serve(self, key: str, handler: Callable[[bytes], tuple[bool, bytes]]) -> None:
        """A queryable on ``key`` (:meth:`ServiceSession.serve`)."""
        self.link.serve(key, handler)

    def publisher(self, key: str) -> zenoh.Publisher:
        """The lossless publisher of ``key``, declared once."""
        return self.link.publisher(key)

    def publish(self, key: str, msg) -> None:
        self.link.publish(key, msg)

    def retained(self, key: str) -> list[tuple[str, bytes, int]]:
        """What is retained on ``key``, as subscriber items (:meth:`ServiceSession.retained`)."""
        return self.link.retained(key)

    def stop_receiving(self) -> None:
        """The subscriber callbacks drop what arrives from now on (:meth:`ServiceSession.stop_receiving`)."""
        self.link.stop_receiving()

    # -- liveliness and peers (twinsync.services.runtime.peers) ---------------------------------------------------
    def watch(self, service: str) -> PeerWatch:
        """Follow ``service``'s liveliness from now on; the evaluator's, seen alive, releases the held reports."""
        w = self.peers.watch(service)
        if service == "evaluator":
            self.reports.evaluator = w
        return w

    def announce(self, service: str | None = None) -> None:
        """Declare this service (or the role it stands in for) alive, after its subscribers exist."""
        self.peers.announce(service)

    def wait_for(self, services: set[str]) -> None:
        """Return once ``services`` are alive (:meth:`Peers.wait_for`)."""
        self.peers.wait_for(services)
        if "evaluator" in services:  # its subscribers are declared before its token: what is sent now reaches it
            self.reports.release()

    def wait_done(self, ctl: queue.Queue, timeout_s: float, evaluator: PeerWatch | None = None) -> bool:
        """Wait for the evaluator's ``control/done`` on ``ctl`` (:meth:`Peers.wait_done`)."""
        return self.peers.wait_done(ctl, timeout_s, self.intake.decode, evaluator)

    # -- rejection reporting and decoding (twinsync.services.runtime.rejections) ----------------------------------
    @property
    def bad(self) -> Counter:
        """Dropped messages per key."""
        return self.reports.bad

    @property
    def rejections(self) -> RejectionLimiter:
        """Dropped messages per (key, reason), exactly, and which of them are reported."""
        return self.reports.limiter

    @property
    def on_rejection(self) -> Callable[[Rejection], None] | None:
        """Where this service's Rejection messages go (None: published on ``<prefix>/rejected/<name>``)."""
        return self.reports.on_rejection

    @on_rejection.setter
    def on_rejection(self, handler: Callable[[Rejection], None] | None) -> None:
        self.reports.on_rejection = handler

    def count_bad(self, key: str, why: str, k: int | None = None) -> None:
        """Count a dropped message, warn, tell the evaluator (:meth:`RejectionReporter.count_bad`)."""
        self.reports.count_bad(key, why, k)

    def take_refused(self) -> None:
        """Count what the session refused unauthenticated and not yet counted (:class:`RefusedTally`): before final
        counts are read."""
        self.link.refused.take()

    def own_finals(self, latest: dict[tuple[str, str, str], int]) -> list[Rejection]:
        """The evaluator's own counts (exactly: the session's unauthenticated refusals taken first) that ``latest``
        (:attr:`~twinsync.nodes.rejections.RejectionTally.latest`, what its log holds) does not hold yet, each as a
        final report to log."""
        self.take_refused()
        return [Rejection(self.keys.plant, "evaluator", key, reason, FINAL, None, count)
                for (key, reason), count in self.rejections.counts.items()
                if latest.get(("evaluator", key, reason)) != count]

    def report_final(self) -> None:
        """At the run's end (its ``end`` message): every count not yet told the evaluator, told now as final
        (:meth:`RejectionReporter.report_final`), so that its summary holds the exact counts."""
        self.take_refused()
        self.reports.report_final()

    def reject(self, msg: Rejection) -> None:
        """Tell the evaluator of a rejection (:meth:`RejectionReporter.reject`)."""
        self.reports.reject(msg)

    def decode(self, key: str, payload: bytes, expected: type | None = None):
        """The message, or None, counted (:meth:`Intake.decode`)."""
        return self.intake.decode(key, payload, expected)

    def decode_batch(self, key: str, payload: bytes, stream: str) -> Batch | None:
        """A lockstep batch envelope of ``stream``, or None, counted (:meth:`Intake.decode_batch`)."""
        return self.intake.decode_batch(key, payload, stream)

    def decode_items(self, key: str, batch: Batch, expected: type) -> list[tuple[bytes, Any]]:
        """The items of a batch that decode, as (bytes, message) (:meth:`Intake.decode_items`)."""
        return self.intake.decode_items(key, batch, expected)

    def check_start(self, key: str, body: object) -> bool:
        """A run's start message carries this service's configuration (:meth:`Intake.check_start`)."""
        return self.intake.check_start(key, body)

    # -- signals, real time, closing -------------------------------------------------------------------------------
    def critical(self) -> Interrupts:
        """A section that a SIGINT/SIGTERM does not cut (the signal is raised as it ends)."""
        return self.interrupts.critical()

    def realtime_settled(self) -> None:
        """Real time, once set up (before the run's loop): what start-up allocated is frozen out of the cyclic
        collector (``gc.freeze``) and young collections are rarer, so the collector's passes -- a full one over the
        start-up heap takes milliseconds -- do not make ticks late; reference counting still frees what a tick
        allocates (its messages hold no cycles). Nothing in lockstep."""
        if self.cfg.clock != "realtime":
            return
        gc.collect()
        gc.freeze()
        _, gen1, gen2 = gc.get_threshold()
        gc.set_threshold(GC_GEN0_REALTIME, gen1, gen2)

    def close(self) -> None:
        """Send what is held, stop receiving, write the stage traces, close the session, then the timeline."""
        self.report_final()
        self.reports.release()  # (a service that never waited for the evaluator: what it holds, sent now)
        self.link.stop_receiving()
        self.hooks.write_traces()
        self.link.close()
        self.hooks.mark("closed")
        self.hooks.close()


def load_model(path: str | None, cfg: RunConfig, who: str) -> IdentifiedModel:
    """The model file given, or (none given) the one identified for ``cfg`` (from the model cache)."""
    if path:
        try:
            return IdentifiedModel.load(path)
        except ValueError as exc:
            raise BadInput(str(exc)) from None
    from twinsync.studies.model_cache import cached_model

    model, _, _ = cached_model(cfg, lambda: print(f"{who}: no --model, identifying one (seed {cfg.seed})",
                                                  flush=True))
    return model


def finish_run(sh: Shell, log, result: dict, path) -> None:
    """The evaluator's end of a run: the result into the log's summary, then ``done`` to the others (after it
    stops receiving: its own ``done`` must not wait behind its full queue)."""
    with sh.critical():
        log.add_metadata("summary", {"json": json.dumps(to_json(result))})
    sh.stop_receiving()
    sh.publish(sh.keys.control("done"), Control(sh.keys.plant, "done", {"log": str(path)}))
    sh.hooks.mark("finished")


def run_service(name: str, parser: argparse.ArgumentParser, body, argv: list[str] | None = None, *,
                open_at_once: bool = False) -> int:
    """Parse flags, open the shell, run ``body(shell)``; close everything on any exit path. ``open_at_once``: the
    session's open does not wait for peers (:data:`~twinsync.services.runtime.session.OPEN_AT_ONCE_DELAY_MS`)."""
    hooks = BenchHooks(name)
    hooks.mark("python", _services.PYTHON_UP_NS)  # (read now: a forked service sets its own)
    hooks.mark("imported")
    args = parser.parse_args(argv)
    try:
        cfg = config_from_args(args)
    except ConfigError as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        return 2
    hooks.mark("configured")
    interrupts = Interrupts()
    interrupts.install()
    try:  # (outer: a SIGTERM while a failed set-up is said -- the launcher stopping the run -- ends it quietly)
        try:
            shell = Shell(name, args, cfg, interrupts, hooks=hooks, open_at_once=open_at_once)
        except BadInput as exc:
            print(f"{name}: error: {exc}", file=sys.stderr)
            return 2
        except zenoh.ZError as exc:  # a router that is down, a certificate it refuses: the set-up is wrong
            why = str(exc).split(" at /")[0].strip()
            hint = (" (is the router up, and is this service's certificate one of the run's?)"
                    if args.zenoh_config else "")
            print(f"{name}: error: cannot open a zenoh session: {why}{hint}", file=sys.stderr)
            return 2
    except Shutdown:
        return 143
    try:
        return int(hooks.run(body, shell) or 0)
    except BadInput as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        return 2
    except LogWriteError as exc:  # a full disk, an I/O error: one line, and not restarted (exit 3)
        kept = (f"its {exc.chunks} complete chunks stay, at least {exc.messages} of the {exc.taken} messages taken "
                f"(all but the last second's at most): `twinsync recover {exc.path} -o OUT` reads them" if exc.chunks
                else "nothing was kept (the file is removed)")
        print(f"{name}: error: {exc}; the run is incomplete; {kept}", file=sys.stderr, flush=True)
        return INCOMPLETE_EXIT
    except Shutdown as sig:
        print(f"{name}: {sig}, shutting down", file=sys.stderr, flush=True)
        return 0
    finally:
        interrupts.ignore()
        shell.hooks.mark("returned")
        shell.close()
        if shell.bad:
            counts = ", ".join(f"{key} {n}" for key, n in shell.bad.items())
            print(f"{name}: dropped bad messages: {counts}", file=sys.stderr, flush=True)


class ServiceParser(argparse.ArgumentParser):
    """Bad flags: one line and exit code 2."""

    def error(self, message: str):
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(2)
