"""twin service: the cloud digital twin. Consumes only the proxied (cloud) stream and publishes y'_k for its
current sample time k with its health and sync alarm (twinsync.monitor.health); the architecture is picked by --arch
from the twin registry.

The tick schedule is :class:`twinsync.nodes.TwinNode` on a clock: lockstep, one step per cloud frame,
strictly in tick order; realtime, a step on its own Ts timer at t0 + (k + 1/2) Ts with whatever has arrived
by then (the half-period phase lets a packet due at tick k's sample time, plus transport latency, count at
tick k), each tick's lateness counted.

Restart: the start is retained (the plant serves it), so a twin started mid-run gets it with a ``get`` and
joins at the current tick -- real time: computed from t0 and the wall clock; lockstep: the first cloud frame's
tick -- with its filter on its prior and the first packets (:meth:`TwinNode.resume`: only what a cloud knows).
It says when its own health test first finds it in sync (its re-sync time). Each output says whether it is
stale: no packet for longer than ``twin.stale_after_s`` (e.g. while the proxy is down). In lockstep a restarted
proxy resumes at its first uplink sample: a frame ahead of the next tick after a silence of ``RESUME_SILENCE_S`` (as the
evaluator's rule for a resuming stream) has the twin step the ticks between without packets, as a real-time twin
ticks through a proxy's outage (those outputs are stale; the evaluator records the outage's unfated samples).
"""

from __future__ import annotations

import sys
import time
from dataclasses import replace

from twinsync.limits import RESUME_SILENCE_S, Limits, Refusal
from twinsync.monitor.fault import FaultDetector
from twinsync.monitor.health import SyncMonitor
from twinsync.nodes import LockstepClock, RealtimeClock, Rejected, TwinNode, TwinTick, fell_behind
from twinsync.services.cli.run_args import add_config_arguments
from twinsync.services.runtime.shell import (
    Retained,
    ServiceParser,
    Shell,
    add_common_arguments,
    exit_service,
    get,
    load_model,
    peer_gone,
    queued_at,
    run_service,
)
from twinsync.studies.model_cache import cached_noise_fit
from twinsync.twins import TwinContext, make_twin
from twinsync.wire.messages import CloudFrame, Control, TwinSample, encode_messages_batch


def parser() -> ServiceParser:
    p = ServiceParser(prog="python -m twinsync.services.single.twin", description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default=None, help="identified model JSON (default: identify for the configuration)")
    add_config_arguments(p)
    add_common_arguments(p)
    return p


def body(sh: Shell) -> int:
    return TwinService(sh).run()


class TwinService:
    """The twin service's state around its node (:class:`~twinsync.nodes.TwinNode`, made at the start in real
    time): the subscriptions, the run's start (retained, for a restart) and whether it joined the run under way."""

    def __init__(self, sh: Shell) -> None:
        self.sh = sh
        cfg = sh.cfg
        model = load_model(sh.args.model, cfg, "twin")
        # an honest twin's (q, r) from the model cache: the same numbers, without the fit's imports (scipy.optimize)
        ctx = replace(TwinContext.of_run(cfg, model), noise_fits=cached_noise_fit)
        self.twin = make_twin(cfg.twin.arch, ctx)
        self.cloud = sh.subscribe(sh.keys.cloud)
        self.batch_key = sh.keys.batch("cloud")
        self.lockstep = lockstep = cfg.clock == "lockstep"
        if lockstep:  # the proxy's batches, in the same queue (a replay sends frames one by one)
            sh.subscribe(self.batch_key, into=self.cloud)
        ctl = sh.subscribe(sh.keys.control_all, wake=self.cloud)  # a control message ends the wait for frames at once
        self.evaluator = sh.watch("evaluator")
        sh.announce()
        sh.wait_for({"evaluator"})
        sh.realtime_settled()
        self.plant, self.Ts = sh.keys.plant, cfg.plant.Ts
        self.window = cfg.twin.window
        self.monitor = SyncMonitor.of_context(ctx)
        self.detector = FaultDetector.of_context(ctx, cfg.twin.fault_threshold)  # beside the sync alarm
        self.stale_after = max(1, round(cfg.twin.stale_after_s / self.Ts))
        self.limits = Limits.of(cfg)
        self.node = (TwinNode(self.twin, LockstepClock(self.Ts), self.window, self.monitor,
                              stale_after=self.stale_after, limits=self.limits, detector=self.detector) if lockstep
                     else None)  # realtime: at the start
        print(f"twin: architecture {self.twin.name}, clock {cfg.clock}", flush=True)
        self.control = Retained(sh, ctl, sh.keys.control("start"))  # the start, if the run is under way (a restart)
        # the start came from the get / the twin skipped ticks / its re-sync time was said
        self.late_start = self.joined_late = self.resync_said = False
        self.trace = sh.hooks.stage_trace(("k", "due", "wake", "done")) if not lockstep else None
        self.rx = sh.hooks.stage_trace(("k", "cb"), "twin-rx") if not lockstep else None  # each cloud packet's receipt
        self.twin_batch_key = sh.keys.batch("twin")
        self.last_rx_ns: int | None = None  # lockstep: when the previous cloud message arrived
        self.held: tuple | None = None  # real time: a frame ahead of a twin behind its clock (frames_until)

    def run(self) -> int:
        """The loop: control first (start, done), then a lockstep turn or a real-time tick, until ``done`` (0) or
        the evaluator is gone for longer than the grace."""
        sh = self.sh
        while True:
            if (gone := self.evaluator.gone_for()) is not None and gone > sh.args.peer_grace:
                return peer_gone("twin", "evaluator", gone)
            if self.take_control():
                _report_lateness(self.node)
                return 0
            node = self.node
            if node is None or node.n is None:
                time.sleep(0.01)  # not started yet (a restarted twin: the retained start not yet got); cloud queues up
            elif node.done:
                get(self.cloud, 0.05)  # finished: idle until 'done' (its wake-up; a frame now would change nothing)
            elif self.lockstep:
                self.lockstep_turn()
            else:
                self.realtime_tick()

    def take_control(self) -> bool:
        """Every control message queued: the start (a second one counted), the end (the final rejection counts
        told), ``done`` (True: the run is over)."""
        sh, control = self.sh, self.control
        while (c := control.next()) is not None:
            msg = sh.decode(c[0], c[1], Control)
            if msg is None:
                continue
            if msg.kind == "start" and self.node is not None and self.node.n is not None:
                if not control.taken_again(c[1]):
                    sh.count_bad(c[0], "a second start message (ignored)")
            elif msg.kind == "start" and sh.check_start(c[0], msg.body):
                control.take(c[1])
                self.late_start = control.joined_late(c, msg.body)
                self.start(msg.body)
            elif msg.kind == "end":
                if self.node is not None:
                    self.count_gate()
                sh.report_final()  # the exact counts, into the evaluator's summary
            elif msg.kind == "done":
                return True
        return False

    def start(self, body: dict) -> None:
        """The run's start: the node started (made now in real time, and joining at the current tick if late)."""
        if self.node is None:
            self.node = TwinNode(self.twin, RealtimeClock.from_start(body, self.Ts), self.window, self.monitor,
                                 stale_after=self.stale_after, limits=self.limits, detector=self.detector)
        node = self.node
        node.start(int(body["n"]))
        if self.late_start and not self.lockstep and (k_now := node.clock.tick_at(time.time_ns())) > 0:  # type: ignore
            node.resume(k_now)
            self.joined_late = True
            print(f"twin: joined the run under way at tick {node.k}", flush=True)

    def lockstep_turn(self) -> None:
        """Lockstep: the next cloud message (a frame, or a batch answered by one batch of outputs), stepped."""
        sh = self.sh
        item = get(self.cloud, 0.1)
        if item is None:
            return
        silent_s = 0.0 if self.last_rx_ns is None else (item[2] - self.last_rx_ns) / 1e9
        self.last_rx_ns = item[2]
        if item[0] != self.batch_key:
            if (frame := sh.decode(item[0], item[1], CloudFrame)) is not None:
                self.step_frame(item[0], frame, silent_s=silent_s)
        elif (batch := sh.decode_batch(item[0], item[1], "cloud")) is not None:  # one batch of outputs
            outputs: list[TwinSample] = []
            for i, (_, frame) in enumerate(sh.decode_items(item[0], batch, CloudFrame)):
                self.step_frame(item[0], frame, outputs, silent_s if i == 0 else 0.0)
            if outputs:  # each item as encode writes it, the lot encoded and checked at once
                sh.publisher(self.twin_batch_key).put(encode_messages_batch(self.plant, "twin", outputs))
        self.count_gate()

    def step_frame(self, key: str, frame: CloudFrame, into: list[TwinSample] | None = None,
                   silent_s: float = 0.0) -> None:
        """Lockstep: one cloud frame received and stepped; the outputs of the ticks it lets the twin step.
        ``silent_s``: how long the cloud stream had been silent before this frame's message."""
        node, sh = self.node, self.sh
        if (self.late_start and node.k == node.first_k == 0 and frame.tick is not None and node.n is not None
                and 0 < frame.tick < node.n):  # never beyond the run: a hostile tick must not move the twin
            node.resume(frame.tick)  # lockstep, restarted: from the first frame on
            self.joined_late = True
            print(f"twin: joined the run under way at tick {node.k}", flush=True)
        elif (frame.tick is not None and node.n is not None and node.k < frame.tick < node.n
              and silent_s >= RESUME_SILENCE_S):  # a restarted proxy resumes at its first uplink sample
            first = node.k
            while node.k < frame.tick:  # the ticks it never served: stepped without packets (stale), as in real time
                ticks = node.on_frame(node.k, ())
                for t in ticks if not isinstance(ticks, Rejected) else ():
                    self.publish(t, into)
            print(f"twin: the cloud stream resumed at tick {frame.tick} after {silent_s:.1f} s of silence (a restarted "
                  f"proxy): ticks {first}..{frame.tick - 1} stepped without packets", flush=True)
        ticks = node.on_frame(frame.tick, frame.packets)
        for why in node.drain_refusals():  # packets of the frame outside the run's limits
            sh.count_bad(key, why)
        if isinstance(ticks, Rejected):
            sh.count_bad(key, ticks.reason)
            return
        for t in ticks:
            self.publish(t, into)

    def realtime_tick(self) -> None:
        """Real time: what arrived until the tick is due (then what is queued) taken in, the tick stepped."""
        sh, node, rx = self.sh, self.node, self.rx
        due = node.due()
        for item, frame in self.frames_until(due):
            if rx is not None:
                for p in frame.packets:
                    rx.add(p.k, item[2])
            node.receive(frame.packets)
            for why in node.drain_refusals():
                sh.count_bad(item[0], why)
        self.count_gate()
        wake = time.time_ns()
        sent = self.publish(node.tick()).sent_ns
        if node.lateness is not None:  # when its output was sent, as the evaluator counts it (one late-tick count)
            node.lateness.record(sent - due)
        if self.trace is not None:
            self.trace.add(node.k - 1, due, wake, time.time_ns())

    def frames_until(self, due: int):
        """Real time: the cloud frames (item, frame) that arrived until ``due`` (Unix ns), then those queued; one
        for a tick ahead that the twin, behind its clock, has not reached (:meth:`TwinNode.early`) is held, with
        everything queued behind it, for the tick that gets there."""
        node, sh, held = self.node, self.sh, self.held
        if held is not None:
            if node.early(held[1].packets, time.time_ns()):
                if (wait_ns := due - time.time_ns()) > 0:
                    time.sleep(wait_ns / 1e9)
                return
            self.held = None
            yield held
        for item in queued_at(self.cloud, due):
            if (frame := sh.decode(item[0], item[1], CloudFrame)) is not None:
                if node.early(frame.packets, time.time_ns()):
                    self.held = (item, frame)
                    return
                yield item, frame

    def count_gate(self) -> None:
        """Count what the twin's own gate refused since the last call (:meth:`TwinNode.gate_refusals`)."""
        for reason, n in self.node.gate_refusals():
            self.sh.reports.count_bad(self.sh.keys.cloud, Refusal(reason, f"the twin refused {n} delivered "
                                                                          f"packet(s): {reason}"), times=n)

    def publish(self, t: TwinTick, into: list[TwinSample] | None = None) -> TwinSample:
        """Publish tick t's output (``into``: append it, for a batch), and return it; once rejoined and in sync,
        say so."""
        node, Ts = self.node, self.Ts
        if node is not None and node.n is not None and t.k == node.n - 1:  # the run's last output: the final counts
            self.count_gate()  # first (the evaluator completes the run on it; the end's come later)
            self.sh.report_final()
        out = TwinSample(self.plant, self.twin.name, t.k, t.k * Ts, t.y, t.newest, time.time_ns(), t.health,
                         t.sync_est, t.alarm, t.stale, t.fault)
        if into is None:
            self.sh.publish(self.sh.keys.twin, out)
        else:
            into.append(out)
        if self.joined_late and not self.resync_said and node is not None and node.synced_k is not None:
            self.resync_said = True
            print(f"twin: rejoined at tick {node.first_k}; in sync by its own health test from tick {node.synced_k}: "
                  f"re-sync time {(node.synced_k - node.first_k) * Ts:.2f} s", flush=True)
        return out


def _report_lateness(node: TwinNode | None) -> None:
    """Realtime: one plain line if the twin fell behind (its late ticks are the evaluator's count: the same
    outputs' send times against the same due times)."""
    if node is None or node.lateness is None:
        return
    if (line := fell_behind(node.lateness.summary())) is not None:
        print(f"twin: warning: {line}", file=sys.stderr, flush=True)


def main(argv: list[str] | None = None) -> int:
    return run_service("twin", parser(), body, argv, open_at_once=True)


if __name__ == "__main__":
    exit_service(main())
