"""proxy service: the network impairment between plant and cloud. Takes the plant's uplink, applies the link
(the paper's fixed delay + Bernoulli loss, or a netem profile: jitter, bursty loss, reordering, duplicates,
corruption, a rate, outages; seeded) and republishes what survives on the cloud key; reports every packet's
fate (loss marks and cause, delay, arrival, copies, corruption) on the link key.

The hold-and-deliver logic is :class:`twinsync.nodes.ProxyNode` on a clock: lockstep, the delay counts in
samples and one cloud frame per tick carries the packets due at that tick; realtime, each packet is held for
its delay in wall time from the plant's send time (the transport to the proxy is part of the delay), then published
alone (tick = null), at its due time: the main loop blocks until just before it, then polls the clock.

Run-time control: the proxy serves its link on the queryable ``<namespace>/<plant>/net``. A query without a
payload gets the current profile as JSON (``{"k", "label", "profile", "changes"}``); a query whose payload is
a JSON change (``{"set": {...}}``, ``{"assign": "loss=10% jitter=10ms"}`` or ``{"profile": NAME | {...}}``,
:func:`twinsync.link.netem.requested_profile`) is validated whole -- invalid: an error reply naming the field, the
running profile unchanged -- and applied from the next uplink sample; the reply says from which sample
(``{"ok": true, "k": ...}``), and a :class:`~twinsync.wire.messages.NetChange` on the same key tells the evaluator,
which logs it on ``/net``. ``twinsync net get|set`` is such a query; so is any Zenoh ``get`` on the key.
"""

from __future__ import annotations

import json
import queue
import threading
import time

from twinsync.limits import Limits
from twinsync.link.netem import profile_names, requested_profile, uplink_link
from twinsync.nodes import LockstepClock, ProxyNode, RealtimeClock, Rejected, link_event
from twinsync.services.cli.run_args import add_config_arguments
from twinsync.services.runtime.shell import (
    Retained,
    ServiceParser,
    Shell,
    add_common_arguments,
    exit_service,
    get,
    get_until,
    peer_gone,
    run_service,
)
from twinsync.wire.messages import (
    CloudFrame,
    Control,
    Delivered,
    LinkEvent,
    NetChange,
    UplinkSample,
    encode_messages_batch,
)

APPLY_TIMEOUT_S = 5.0  # a change waits this long for the main loop to apply it before the reply gives up


class NetService:
    """The link's queryable: answers gets from a snapshot and hands validated changes to the main loop, which
    applies them between two uplink samples (:meth:`apply_pending`)."""

    def __init__(self, node: ProxyNode, label: str) -> None:
        self.node = node
        self.pending: queue.Queue = queue.Queue()
        self.state = {"k": 0, "label": label, "profile": node.link.profile.to_dict(), "changes": 0}

    def handle(self, payload: bytes) -> tuple[bool, bytes]:
        """A query (Zenoh thread): get, or validate a change and wait for the main loop to apply it."""
        if not payload.strip():
            return True, json.dumps(self.state).encode()
        try:
            request = json.loads(payload)
            name = request.get("profile") if isinstance(request, dict) else None
            if isinstance(name, str) and name not in profile_names():  # never a path on the proxy's host
                raise ValueError(f"profile: {name!r} is not a built-in profile ({', '.join(profile_names())}); "
                                 "send a file's fields instead (twinsync net set --file F does)")
            profile = requested_profile(self.node.link.profile, request)
        except ValueError as exc:  # JSONDecodeError, NetemError (ConfigError)
            return False, json.dumps({"error": f"change refused, the running profile is unchanged: {exc}"}).encode()
        done: dict = {"event": threading.Event()}
        self.pending.put((profile, done))
        if not done["event"].wait(APPLY_TIMEOUT_S):
            why = "the proxy did not apply the change in time (is the run over?)"
            return False, json.dumps({"error": why}).encode()
        return True, json.dumps({"ok": True, **self.state}).encode()

    def apply_pending(self, sh: Shell, t_of_k) -> None:
        """Main loop: apply every change waiting, publish each as a NetChange."""
        while True:
            try:
                profile, done = self.pending.get_nowait()
            except queue.Empty:
                return
            k = self.node.reconfigure(profile)
            label = profile.to_netem() or "a perfect link"
            self.state = {"k": k, "label": label, "profile": profile.to_dict(), "changes": self.state["changes"] + 1}
            sh.publish(sh.keys.net, NetChange(sh.keys.plant, k, t_of_k(k), label, profile.to_dict(), "set",
                                              time.time_ns()))
            print(f"proxy: link changed from sample {k}: {label}", flush=True)
            done["event"].set()


def parser() -> ServiceParser:
    p = ServiceParser(prog="python -m twinsync.services.single.proxy", description=__doc__.split("\n\n")[0])
    add_config_arguments(p)
    add_common_arguments(p)
    return p


def body(sh: Shell) -> int:
    return ProxyService(sh).run()


class ProxyService:
    """The proxy service's state around its node (:class:`~twinsync.nodes.ProxyNode`): the subscriptions, the link's
    queryable, the run's start (retained, for a restart) and, traced, each packet's stamps until it is released."""

    def __init__(self, sh: Shell) -> None:
        self.sh = sh
        cfg = sh.cfg
        self.Ts = cfg.plant.Ts
        self.realtime = realtime = cfg.clock == "realtime"
        self.clock = RealtimeClock(0, self.Ts) if realtime else LockstepClock(self.Ts)
        self.node = ProxyNode(uplink_link(cfg), self.clock, cfg.twin.window, Limits.of(cfg))
        self.uplink = sh.subscribe(sh.keys.uplink)
        self.batch_key, self.link_key, self.cloud_key = (sh.keys.batch(s) for s in ("uplink", "link", "cloud"))
        if not realtime:  # lockstep: the plant's (or a replay's) batches, in the same queue
            sh.subscribe(self.batch_key, into=self.uplink)
        ctl = sh.subscribe(sh.keys.control_all, wake=self.uplink)  # a control message ends the wait for uplink at once
        net = cfg.network
        self.net = NetService(self.node, net.label())
        sh.serve(sh.keys.net, self.net.handle)
        self.evaluator = sh.watch("evaluator")
        sh.announce()
        sh.wait_for({"twin", "evaluator"})
        sh.realtime_settled()
        self.plant = plant = sh.keys.plant
        print(f"proxy: {net.label()}, clock {cfg.clock}; link control on {sh.keys.net}", flush=True)
        sh.publish(sh.keys.net, NetChange(plant, 0, 0.0, net.label(), net.link().to_dict(), "start", time.time_ns()))
        self.trace = sh.hooks.stage_trace(("k", "sent", "cb", "pickup", "due", "wake", "put", "put_done")) \
            if realtime else None
        self.seen: dict[int, tuple] = {}  # traced: k -> (sent, callback, pickup) until its copies are released
        self.started = self.late_start = self.replay = False
        self.run_n = 0  # the run's samples (from the start)
        self.last_taken = time.monotonic()  # when an uplink sample within the window last came (its silence)
        self.control = Retained(sh, ctl, sh.keys.control("start"))  # the start, if the run is under way (a restart)

    def run(self) -> int:
        """The loop: control first (start, done), then the next uplink item (real time: by the next due time), a
        link change applied between two uplink samples, and in real time the packets due released."""
        sh, node, realtime = self.sh, self.node, self.realtime
        while True:
            if (gone := self.evaluator.gone_for()) is not None and gone > sh.args.peer_grace:
                return peer_gone("proxy", "evaluator", gone)
            if self.take_control():
                return 0
            item = get_until(self.uplink, node.next_due()) if realtime else get(self.uplink, 0.1)
            pickup = time.time_ns() if self.trace is not None else 0
            self.net.apply_pending(sh, lambda k: k * self.Ts)  # a change takes effect from the next uplink sample
            if item is not None and not realtime:
                self.lockstep_item(item)
            elif item is not None and (s := sh.decode(item[0], item[1], UplinkSample)) is not None:
                self.realtime_sample(item, s, pickup)
            if realtime:
                self.release()

    def take_control(self) -> bool:
        """Every control message queued: the start (a faster replay scales delays; a second one counted), the end
        (the final rejection counts told), ``done`` (True: the run is over)."""
        sh, control = self.sh, self.control
        while (c := control.next()) is not None:
            msg = sh.decode(c[0], c[1], Control)
            if msg is None:
                continue
            if msg.kind == "start" and self.started:
                if not control.taken_again(c[1]):
                    sh.count_bad(c[0], "a second start message (ignored)")
            elif msg.kind == "start" and sh.check_start(c[0], msg.body):
                self.started = True
                self.run_n = int(msg.body["n"])
                self.replay = "replay_of" in msg.body
                control.take(c[1])
                self.late_start = control.joined_late(c, msg.body)
                if self.realtime:
                    self.clock.apply_start(msg.body, self.Ts)
                    if self.late_start and (k_now := self.clock.sample_at(time.time_ns())) > 0:
                        self.node.resume(k_now)  # restarted: the samples before now got no fate from this proxy
                        print(f"proxy: joined the run under way at sample {k_now}", flush=True)
            elif msg.kind == "end":
                sh.report_final()  # the exact counts, into the evaluator's summary
            elif msg.kind == "done":
                return True
        return False

    def lockstep_item(self, item) -> None:
        """Lockstep: an uplink sample, or a batch answered by one batch of link events and one of frames."""
        sh, plant = self.sh, self.plant
        if item[0] == self.batch_key:
            if (batch := sh.decode_batch(item[0], item[1], "uplink")) is not None:
                links, frames = [], []
                for _, s in sh.decode_items(item[0], batch, UplinkSample):
                    if (out := self.lockstep_sample(item[0], s)) is not None:
                        links.append(out[0])
                        frames += out[1]
                if links:  # each item as encode writes it, the lot encoded and checked at once
                    self.before(links[-1].k)
                    sh.publisher(self.link_key).put(encode_messages_batch(plant, "link", links))
                    sh.publisher(self.cloud_key).put(encode_messages_batch(plant, "cloud", frames))
        elif (s := sh.decode(item[0], item[1], UplinkSample)) is not None and (
                out := self.lockstep_sample(item[0], s)) is not None:
            self.before(s.k)
            sh.publish(sh.keys.link, out[0])
            for frame in out[1]:
                sh.publish(sh.keys.cloud, frame)

    def lockstep_sample(self, key: str, s: UplinkSample) -> tuple[LinkEvent, list[CloudFrame]] | None:
        """Lockstep: one uplink sample's fate and the cloud frames up to its tick (None: refused, counted) -- one
        frame per tick, maybe empty: its own, and before it one for each tick the plant never sent (an edge's gap:
        the cloud's time goes on, the copies due then delivered then, the twin stepping on as in real time)."""
        node, plant = self.node, self.plant
        if self.late_start and node.newest < 0 < s.k < self.run_n:  # never beyond the run
            node.resume(s.k)  # lockstep, restarted: from the first uplink sample on
            print(f"proxy: joined the run under way at sample {s.k}", flush=True)
        first = node.newest + 1  # (0 at the start; a restarted proxy's: where it joined)
        sent = node.on_uplink(s, s.k, go_on=self.go_on(s.k))
        if isinstance(sent, Rejected):
            self.sh.count_bad(key, sent.reason)
            return None
        now = time.time_ns()
        held = sent.held
        # link_event's LinkEvent, built here (the wire is imported already)
        event = LinkEvent(plant, s.k, s.t, sent.fate.lost, sent.fate.delay_s, s.sent_ns,
                          None if held is None else held.arrival_ns, sent.cause, len(sent.copies), sent.corrupted)
        ticks = range(first, s.k + 1) if s.k >= first else (s.k,)  # (a sample out of order: its own tick, as ever)
        return event, [CloudFrame(plant, tick, tuple([Delivered(h.k, h.t, h.u, h.y, h.sent_ns, now, h.crc)
                                                      for h in node.release(tick)])) for tick in ticks]

    def go_on(self, k: int) -> int | None:
        """How far the plant's stream may go on beyond the window for sample k (:meth:`ProxyNode.go_on_to`: an
        edge's source back after a gap), said in a line when it does; the silence is since the last sample taken."""
        node, now = self.node, time.monotonic()
        if k <= node.newest + node.window:  # (within the window: the usual case, nothing to decide)
            self.last_taken = now
            return None
        upto = node.go_on_to(self.run_n, self.sh.link.auth is not None, now - self.last_taken)
        if upto is not None and node.newest >= 0 and k <= upto:
            print(f"proxy: the plant's stream goes on at sample {k} after a gap (samples {node.newest + 1}..{k - 1} "
                  "never came)", flush=True)
            self.last_taken = now
        return upto

    def realtime_sample(self, item, s: UplinkSample, pickup: int) -> None:
        """Real time: an uplink sample's fate drawn and published; its copies held until they are due. The link's
        delay counts from the plant's send time (the transport to here is part of it), but not in a replay: its
        samples carry the recording's send times."""
        sent = self.node.on_uplink(s, item[2], None if self.replay else s.sent_ns, self.go_on(s.k))
        if self.trace is not None:
            self.seen[s.k] = (s.sent_ns, item[2], pickup)
        if isinstance(sent, Rejected):
            self.sh.count_bad(item[0], sent.reason)
        else:
            arrival = None if sent.held is None else sent.held.arrival_ns
            self.before(s.k)
            self.sh.publish(self.sh.keys.link, link_event(self.plant, s.k, s.t, sent, s.sent_ns, arrival))

    def before(self, k: int) -> None:
        """Before the link event of sample k: if it is the run's last, the final rejection counts (the evaluator
        completes the run on what follows them; the end's come later)."""
        if k == self.run_n - 1:
            self.sh.report_final()

    def release(self) -> None:
        """Real time: each copy due by now, published alone on the cloud key."""
        sh, plant, trace = self.sh, self.plant, self.trace
        wake = time.time_ns()
        for h in self.node.release(wake):
            put = time.time_ns() if trace is not None else 0
            sh.publish(sh.keys.cloud, CloudFrame(plant, None, (Delivered(h.k, h.t, h.u, h.y, h.sent_ns, h.due,
                                                                         h.crc),)))
            if trace is not None:
                trace.add(h.k, *self.seen.get(h.k, (None, None, None)), h.due, wake, put, time.time_ns())


def main(argv: list[str] | None = None) -> int:
    return run_service("proxy", parser(), body, argv, open_at_once=True)


if __name__ == "__main__":
    exit_service(main())
