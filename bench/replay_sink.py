"""A counting subscriber for ``bench_replay.py``: stands in for the twin, the evaluator and (``--stream uplink``) the
proxy of a replay, so the replay service runs unchanged and its republishing is measured on its own.

It listens on one endpoint, subscribes to the plant's uplink, truth, cloud and link keys and to their lockstep batch
keys (a callback that counts each message, or each item of a batch, and notes its arrival), announces the roles'
liveliness tokens, grants lockstep credit as an evaluator would (the truth counted plus the window), and after the
replay's ``control/end`` (and once the counts stop growing) answers ``control/done`` (its puts with the run's MAC,
``--secret``) and prints one JSON object:
messages per key, the first and last arrival (``time.perf_counter_ns``) and messages/s between them.

    python bench/replay_sink.py --listen tcp/127.0.0.1:PORT --namespace NS --secret FILE [--plant p0]
        [--roles twin,evaluator]
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time

import zenoh

from twinsync.config import LockstepConfig
from twinsync.nodes.credit import CreditGrant
from twinsync.transport.zenoh_session import SessionSettings, announce, publisher_for
from twinsync.wire.auth import RunAuth
from twinsync.wire.messages import Control, Keys, decode_batch, encode, encode_credit


class Counter:
    """Messages of one key and the first / last arrival (perf_counter ns); thread-safe."""

    def __init__(self) -> None:
        self.n = 0
        self.first: int | None = None
        self.last: int | None = None
        self._lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        now = time.perf_counter_ns()
        self.count(1, now)

    def batch(self, sample: zenoh.Sample) -> None:
        """A lockstep batch: its items counted (the envelope decoded strictly, as a service would)."""
        now = time.perf_counter_ns()
        self.count(len(decode_batch(sample.payload.to_bytes()).items), now)

    def count(self, n: int, now: int) -> None:
        with self._lock:
            self.n += n
            self.last = now
            if self.first is None:
                self.first = now


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--listen", required=True, help="zenoh endpoint to listen on")
    p.add_argument("--namespace", required=True)
    p.add_argument("--plant", default="p0")
    p.add_argument("--secret", required=True, help="the run secret (the replay's --secret)")
    p.add_argument("--roles", default="twin,evaluator", help="liveliness tokens to announce, comma-separated")
    p.add_argument("--window", type=int, default=LockstepConfig().window,
                   help="lockstep: the credit window granted beyond the truth counted (default the configuration's)")
    p.add_argument("--timeout", type=float, default=300.0, help="s to wait for the replay's end")
    args = p.parse_args(argv)
    keys = Keys(args.namespace, args.plant)
    auth = RunAuth.from_file(args.secret)
    session = zenoh.open(SessionSettings(listen=[args.listen]).to_config())
    try:
        counters = {name: Counter() for name in ("truth", "uplink", "cloud", "link")}
        subs = [session.declare_subscriber(getattr(keys, name), c) for name, c in counters.items()]  # real time
        subs += [session.declare_subscriber(keys.batch(name), c.batch) for name, c in counters.items()]  # lockstep
        ended = threading.Event()
        subs.append(session.declare_subscriber(keys.control("end"), lambda _s: ended.set()))
        tokens = [announce(session, keys, role) for role in args.roles.split(",")]
        print("ready", file=sys.stderr, flush=True)
        # lockstep: as the evaluator, grant credit as the truth comes in (every item counted is taken at once)
        credit, grant = publisher_for(session, keys.credit, lossless=True), CreditGrant(args.window)
        deadline = time.monotonic() + args.timeout
        while not ended.wait(0.001):
            if (upto := grant.due(counters["truth"].n, time.monotonic())) is not None:
                payload = encode_credit(keys.plant, upto)
                credit.put(payload, attachment=auth.tag(keys.credit, payload))
            if time.monotonic() > deadline:
                print("replay_sink: no end from the replay", file=sys.stderr)
                return 1
        total = -1
        while total != (total := sum(c.n for c in counters.values())):  # until the counts stop growing
            time.sleep(0.2)
        done = encode(Control(keys.plant, "done", {"messages": total}))
        publisher_for(session, keys.control("done"), lossless=True).put(done, attachment=auth.tag(
            keys.control("done"), done))
        firsts = [c.first for c in counters.values() if c.first is not None]
        lasts = [c.last for c in counters.values() if c.last is not None]
        span = (max(lasts) - min(firsts)) / 1e9 if firsts else 0.0
        print(json.dumps({"counts": {k: c.n for k, c in counters.items()}, "messages": total, "span_s": span,
                          "messages_per_s": total / span if span > 0 else None}), flush=True)
        time.sleep(0.5)  # let the done reach the replay before the session closes
        del subs, tokens
        return 0
    finally:
        session.close()


if __name__ == "__main__":
    sys.exit(main())
