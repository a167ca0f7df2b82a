"""replay service: republishes a recorded run in place of the plant, so the twin and evaluator run against
it unchanged.

--stream uplink (default): the recorded plant uplink and ground truth; a proxy impairs it afresh (any
  impairment and seed). Announces itself as "plant".
--stream cloud: the recorded proxied stream (cloud frames and link events), the uplink (for the new log
  only) and the ground truth, so the impairment is identical; no proxy runs. Announces itself as "plant"
  and "proxy".
Pace: lockstep (as fast as the evaluator's credit allows, in batches of lockstep.batch samples, as the plant and
the proxy send them) or realtime at the recorded pace times --speed, one message a put.
The payloads are republished as logged (each checked by the wire's strict decoder first), not re-encoded.
"""

from __future__ import annotations

import operator
import sys
import time
from dataclasses import dataclass

import numpy as np
import zenoh

from twinsync.logs.mcap_log import LogError, LogScan
from twinsync.logs.run_log import REPLAY_STREAMS, TOPICS, RunMeta
from twinsync.services.cli.run_args import add_config_arguments
from twinsync.services.runtime.credit_sender import CreditSender
from twinsync.services.runtime.shell import BadInput, ServiceParser, Shell, add_common_arguments, run_service
from twinsync.services.single.plant import START_LEAD_S, start_body
from twinsync.wire.messages import (
    MAX_BATCH,
    CloudFrame,
    Control,
    LinkEvent,
    TruthSample,
    UplinkSample,
    WireError,
    decode_many,
    encode_batch,
)


def parser() -> ServiceParser:
    p = ServiceParser(prog="python -m twinsync.services.single.replay", description=__doc__.split("\n\n")[0])
    p.add_argument("file", help="recorded run log (MCAP)")
    p.add_argument("--stream", choices=REPLAY_STREAMS, default="uplink", help="what to republish (default uplink)")
    p.add_argument("--speed", type=float, default=1.0, help="realtime: replay this many times faster (default 1)")
    add_config_arguments(p)
    p.add_argument("--done-timeout", type=float, default=30.0, help="s to wait for the evaluator at the end")
    add_common_arguments(p)
    return p


_SAMPLE_OF = {TruthSample: operator.attrgetter("k"), UplinkSample: operator.attrgetter("k"),
              CloudFrame: operator.attrgetter("tick"), LinkEvent: operator.attrgetter("k")}


@dataclass
class Recording:
    """What a replay republishes: ``messages[starts[i]:starts[i + 1]]`` are sample i's, each (message class,
    payload bytes as logged); ``run`` the log's run metadata."""

    messages: list[tuple[type, bytes]]
    starts: list[int]
    run: dict

    @property
    def n(self) -> int:
        """Samples."""
        return len(self.starts) - 1


def recorded(path: str, stream: str) -> Recording:
    """The recorded messages to replay in sample order: per sample its truth, uplink (and with ``stream`` cloud
    its cloud frame and link events), each in file order. The log is streamed chunk by chunk; every payload is
    checked by the wire's strict decoder of its topic's type (what is republished is what a subscriber accepts),
    and republished as logged."""
    plant_cls = (UplinkSample,) if stream == "uplink" else (UplinkSample, CloudFrame, LinkEvent)
    try:
        scan = LogScan(path, required_topics=[TOPICS[UplinkSample]])
        truth = RunMeta.from_record(scan.metadata.get("run", {})).config.reference == "truth"  # (else: a PLC's)
        classes = (TruthSample, *plant_cls) if truth else plant_cls  # the order of one sample's messages
        for cls in classes:
            if TOPICS[cls] not in scan.schemas:
                raise BadInput(f"{path} has no {TOPICS[cls]} channel to replay")
        cls_of = {TOPICS[cls]: cls for cls in classes}
        ks: dict[type, list] = {cls: [] for cls in classes}
        data: dict[type, list[bytes]] = {cls: [] for cls in classes}
        for chunk in scan.chunks(cls_of):
            for topic, payloads in chunk.items():
                cls = cls_of[topic]
                try:
                    ks[cls].extend(map(_SAMPLE_OF[cls], decode_many(payloads, cls)))
                except WireError as exc:
                    raise BadInput(f"{path}: a {topic} message is not valid ({exc})") from None
                data[cls].extend(payloads)
    except LogError as exc:
        raise BadInput(str(exc)) from None
    if None in ks.get(CloudFrame, ()):
        raise BadInput(f"{path} holds a real-time cloud stream; replay --stream uplink instead")
    try:
        k = np.array([x for cls in classes for x in ks[cls]], dtype=np.int64)
    except OverflowError:
        raise BadInput(f"{path} has a sample index beyond 64 bits") from None
    rank = np.repeat(np.arange(len(classes)), [len(ks[cls]) for cls in classes])
    order = np.lexsort((rank, k))  # by sample, then class, then (stable) file order
    k = k[order]
    samples, starts = np.unique(k, return_index=True)
    if not len(samples) or int(samples[-1]) - int(samples[0]) + 1 != len(samples):
        raise BadInput(f"{path} has gaps in its sample sequence; run `twinsync recover` or replay uplink")
    flat = [(cls, p) for cls in classes for p in data[cls]]
    return Recording([flat[i] for i in order.tolist()], [*starts.tolist(), len(k)], scan.metadata.get("run", {}))


def body(sh: Shell) -> int:
    args = sh.args
    if not args.speed > 0:
        raise BadInput("--speed must be > 0")
    rec = recorded(args.file, args.stream)
    Ts = sh.cfg.plant.Ts
    plant = sh.keys.plant
    realtime = sh.cfg.clock == "realtime"
    published = len(rec.messages)
    # every payload ahead of time, so the loops below only put: real time, one message a put on the stream's
    # own key; lockstep, per B samples one batch a stream (as the plant and the proxy send them) under credit
    sends = _realtime_sends(sh, rec) if realtime else _lockstep_sends(sh, rec, sh.cfg.lockstep.batch)
    n = rec.n
    del rec
    ctl = sh.subscribe(sh.keys.control("done"))
    credit = None if realtime else CreditSender(sh, sh.watch("evaluator"))
    sh.announce()  # as "plant"
    if args.stream == "cloud":
        sh.announce("proxy")  # it replaces the proxy too
    sh.wait_for({"twin", "evaluator"} | ({"proxy"} if args.stream == "uplink" else set()))
    t0_ns = time.time_ns() + (int(START_LEAD_S * 1e9) if realtime else 0)
    sh.publish(sh.keys.control("start"), Control(plant, "start", start_body(
        sh, t0_ns, n, Ts=Ts / args.speed if realtime else Ts, replay_of=args.file, stream=args.stream,
        speed=args.speed)))
    print(f"replay: {n} samples of {args.file} ({args.stream} stream), clock {sh.cfg.clock}"
          + (f", speed x{args.speed:g}" if realtime else ""), flush=True)
    t0 = time.perf_counter()
    if realtime:
        for i, puts in enumerate(sends):
            wait = t0_ns + round(i * Ts / args.speed * 1e9) - time.time_ns()
            if wait > 0:
                time.sleep(wait / 1e9)
            for put, payload, tag in puts:
                put(payload, attachment=tag)
    else:
        for upto, puts in sends:
            credit.wait_for_credit(upto)
            for put, payload, tag in puts:
                put(payload, attachment=tag)
        if (note := credit.stall_note("replay")) is not None:
            print(note, flush=True)
    took = time.perf_counter() - t0
    sh.report_final()  # before the end: the evaluator completes the run on it
    sh.publish(sh.keys.control("end"), Control(plant, "end", {"n": n}))
    print(f"replay: republished {published} messages in {took:.3f} s ({published / max(took, 1e-9):,.0f} msg/s)",
          flush=True)
    return 0 if sh.wait_done(ctl, args.done_timeout) else 1


_STREAM_OF = {UplinkSample: "uplink", TruthSample: "truth", LinkEvent: "link", CloudFrame: "cloud"}


def _sender(sh: Shell, key: str):
    """A prepared put on ``key``: payload bytes -> (the publisher's put, the payload, its attachment: the run's MAC,
    or None with ``--insecure``), so that the loop only puts."""
    pub = sh.publisher(key)
    put, tag = getattr(pub, "publisher", pub).put, sh.link.tagger(key)
    return lambda payload: (put, zenoh.ZBytes(payload), tag(payload))


def _realtime_sends(sh: Shell, rec: Recording) -> list[list[tuple]]:
    """Per sample, its prepared puts (:func:`_sender`): each message alone on its stream's key, in recorded order."""
    key_of = {UplinkSample: sh.keys.uplink, TruthSample: sh.keys.truth, CloudFrame: sh.keys.cloud,
              LinkEvent: sh.keys.link}
    send_of = {cls: _sender(sh, key) for cls, key in key_of.items()}
    msgs, starts = rec.messages, rec.starts
    return [[send_of[cls](p) for cls, p in msgs[starts[i]:starts[i + 1]]] for i in range(rec.n)]


def _lockstep_sends(sh: Shell, rec: Recording, B: int) -> list[tuple[int, list[tuple]]]:
    """Per B samples, (the sample index the batch reaches, its prepared puts of batches, :func:`_sender`): one
    :class:`Batch` a stream, the items the logged payloads in recorded order, the streams in the order the plant and
    the proxy send them (uplink, truth; link, cloud). A stream with more than MAX_BATCH items in B samples is split."""
    send_of = {cls: _sender(sh, sh.keys.batch(stream)) for cls, stream in _STREAM_OF.items()}
    msgs, starts, plant, n = rec.messages, rec.starts, sh.keys.plant, rec.n
    sends = []
    for a in range(0, n, B):
        b = min(a + B, n)
        items: dict[type, list[bytes]] = {cls: [] for cls in _STREAM_OF}
        for cls, p in msgs[starts[a]:starts[b]]:
            items[cls].append(p)
        puts = [send_of[cls](encode_batch(plant, stream, items[cls][j:j + MAX_BATCH]))
                for cls, stream in _STREAM_OF.items() for j in range(0, len(items[cls]), MAX_BATCH)]
        sends.append((b, puts))
    return sends


def main(argv: list[str] | None = None) -> int:
    return run_service("plant", parser(), body, argv)


if __name__ == "__main__":
    sys.exit(main())
