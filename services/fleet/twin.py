"""fleet twin service: the cloud twins of every plant of a fleet in one process: per plant its own twin (the run's
architecture, from the registry) and sync monitor on a :class:`twinsync.nodes.TwinNode` -- the single twin's core,
so each plant's y' is its single run's -- stepped together, one :class:`~twinsync.wire.fleet.FleetTwin` per tick
for the fleet.

Lockstep: a tick per cloud frame, strictly in tick order. Realtime: every twin ticks at t0 + (k + 1/2) Ts with
whatever has arrived by then; the process's lateness is one record per tick.
"""

from __future__ import annotations

import sys
import time

from twinsync.fastpath import fast_paths
from twinsync.limits import Limits, Refusal
from twinsync.monitor.health import SyncMonitor
from twinsync.nodes import LockstepClock, RealtimeClock, Rejected, TwinNode, fell_behind
from twinsync.services.fleet.shell import FleetShell, fleet_parser
from twinsync.services.runtime.shell import (
    PEER_GRACE_S,
    BadInput,
    Shell,
    arrivals_until,
    get,
    load_model,
    peer_gone,
    run_service,
)
from twinsync.twins import TwinContext, make_twin, twin_class
from twinsync.twins.online import OnlineKalmanFleet
from twinsync.wire.fleet import FleetCloud, FleetTwin
from twinsync.wire.messages import Control

SHARD_LEASE_MS = 1000  # ms: Zenoh's default is 10 s; a sharded fleet's twin process gone silent is noticed within it


def parser():
    p = fleet_parser("python -m twinsync.services.fleet.twin", __doc__.split("\n\n")[0])
    p.add_argument("--model", default=None, help="identified model JSON (default: identify for the configuration)")
    g = p.add_argument_group("a sharded fleet (twinsync.fleet.shard; the fleet file's buckets)")
    g.add_argument("--worker", default=None, metavar="ID",
                   help="this twin process's worker id (default t0; with --join j<pid>)")
    g.add_argument("--join", action="store_true",
                   help="join a run under way: take the buckets this worker wins from their owners (hand-over)")
    g.add_argument("--join-after", type=float, default=0.0, metavar="S",
                   help="with --join: wait S s after this process is up before joining (default 0)")
    g.add_argument("--join-from", type=int, default=0, metavar="K",
                   help="with --join: take the buckets over from tick K at the earliest (a hand-over at a tick "
                        "chosen ahead: tests and benchmarks)")
    g.add_argument("--lease-ms", type=int, default=None, metavar="MS",
                   help=f"the Zenoh lease of this process's links (ms; default Zenoh's 10 s, `twinsync up --twins`: "
                        f"{SHARD_LEASE_MS}): a silent (hung) twin process is noticed gone within it, its token with it")
    g.add_argument("--die-at", type=int, default=None, metavar="K",
                   help="fault injection (tests, benchmarks): SIGKILL this process once it published its tick K")
    return p


def _nodes(fs: FleetShell, model, clock) -> tuple[list[TwinNode], str]:
    nodes, name = [], ""
    for c in fs.fleet.configs():
        ctx = TwinContext.of_run(c, model)
        twin = make_twin(c.twin.arch, ctx)
        name = twin.name
        nodes.append(TwinNode(twin, clock, c.twin.window, SyncMonitor.of_context(ctx), limits=Limits.of(c)))
    return nodes, name


class _Vectorised:
    """The fleet's twins and monitors as one :class:`OnlineKalmanFleet` (the ``online_twin`` fast path of
    :func:`twinsync.fastpath.fast_paths`: one architecture, honest, in-order links)."""

    def __init__(self, fs: FleetShell, model) -> None:
        from twinsync.twins.noise_model import noise_from_model

        fit = noise_from_model(model)
        twins, monitors = [], []
        for c in fs.fleet.configs():
            ctx = TwinContext.of_run(c, model)
            twins.append(twin_class(c.twin.arch)(ctx, noise_fit=fit))
            monitors.append(SyncMonitor.of_context(ctx, noise_fit=fit))
        self.arch = twins[0].name
        self.core = OnlineKalmanFleet(twins, monitors, Limits.widest(fs.fleet.configs()))

    def receive(self, frame: FleetCloud) -> Refusal | None:
        """Take a frame's packets, or refuse it whole (:meth:`OnlineKalmanFleet.frame_problem`)."""
        c = frame.arrays()
        if (why := self.core.frame_problem(c.plant, c.k, c.t, c.u, c.y)) is not None:
            return why
        self.core.receive_frame(c.plant, c.k, c.u, c.y)
        return None

    def publish(self, fs: FleetShell, arch: str, k: int, Ts: float) -> None:
        t = self.core.tick(k)  # (NaN, cannot tell: encoded as null, msgspec's JSON for a non-finite float)
        fs.publish("twin", FleetTwin(arch, k, k * Ts, time.time_ns(), t.y.tolist(), t.newest.tolist(),
                                     t.health.tolist(), t.sync_est.tolist(), t.alarm.tolist()))


def _publish(fs: FleetShell, arch: str, k: int, Ts: float, ticks) -> None:
    fs.publish("twin", FleetTwin(arch, k, k * Ts, time.time_ns(), [t.y for t in ticks],
                                 [-1 if t.newest is None else t.newest for t in ticks], [t.health for t in ticks],
                                 [t.sync_est for t in ticks], [t.alarm for t in ticks]))


def _final_counts(sh: Shell, k: int, n: int) -> None:
    """Before the run's last output (k = n - 1): the final rejection counts, into the evaluator's summary."""
    if k == n - 1:
        sh.report_final()


def body(sh: Shell) -> int:
    fs = FleetShell(sh)
    cfg = sh.cfg
    model = load_model(sh.args.model, cfg, "twin")
    if fs.fleet.buckets is not None:
        from twinsync.services.fleet import shard as fleet_shard

        return fleet_shard.body(sh, fs, model)
    if sh.args.join or sh.args.worker is not None:
        raise BadInput("--join and --worker are for a sharded fleet (a fleet file with buckets, or --twins)")
    Ts, N = cfg.plant.Ts, fs.n
    lockstep = cfg.clock == "lockstep"
    clock = LockstepClock(Ts) if lockstep else RealtimeClock(0, Ts)
    vec = _Vectorised(fs, model) if fast_paths(fs.fleet.configs()).online_twin is None else None
    nodes, arch = ([], vec.arch) if vec is not None else _nodes(fs, model, clock)
    cloud = fs.subscribe("cloud")
    ctl = sh.subscribe(sh.keys.control_all)
    evaluator = sh.watch("evaluator")
    fs.declare("twin")
    sh.announce("twin")
    sh.wait_for({"evaluator"})
    sh.realtime_settled()
    how = "vectorised" if vec is not None else "one twin core per plant"
    print(f"twin: fleet of {N} twins ({how}), architecture {arch}, clock {cfg.clock}", flush=True)
    n: int | None = None
    k = 0
    lateness = None
    while True:
        if (gone := evaluator.gone_for()) is not None and gone > PEER_GRACE_S:
            return peer_gone("twin", "evaluator", gone)
        while (c := get(ctl, 0)) is not None:
            msg = sh.decode(c[0], c[1], Control)
            if msg is None:
                continue
            if msg.kind == "start" and n is None and fs.check_start(c[0], msg.body):
                n = int(msg.body["n"])
                if not lockstep:
                    clock.apply_start(msg.body, Ts)
                    lateness = clock.lateness()
                for node in nodes:
                    node.start(n)
            elif msg.kind == "done":
                if lateness is not None:
                    s = lateness.summary()
                    print(f"twin: lateness ticks {s['ticks']} late {s['late_ticks']} median {s['median_ms']:.2f} ms "
                          f"p99 {s['p99_ms']:.2f} ms max {s['max_ms']:.2f} ms", flush=True)
                    if (line := fell_behind(s)) is not None:
                        print(f"twin: warning: {line}", file=sys.stderr, flush=True)
                return 0
        if n is None or k >= n:
            time.sleep(0.01 if n is None else 0.05)
            continue
        if lockstep and vec is not None:
            item = get(cloud, 0.1)
            if item is None or (frame := fs.decode(item, FleetCloud)) is None:
                continue
            if frame.tick != k:  # a reliable link brings the frames in order: anything else is not this run's
                sh.count_bad(item[0], f"unexpected frame tick {frame.tick} (next is {k})")
                continue
            if (why := vec.receive(frame)) is not None:
                sh.count_bad(item[0], why)
                continue
            _final_counts(sh, k, n)
            vec.publish(fs, arch, k, Ts)
            k += 1
        elif lockstep:
            item = get(cloud, 0.1)
            if item is None or (frame := fs.decode(item, FleetCloud)) is None:
                continue
            per: list[list] = [[] for _ in range(N)]
            for i, p in zip(frame.plant, frame.packets(), strict=True):
                per[i].append(p)
            out = [nodes[i].on_frame(frame.tick, per[i]) for i in range(N)]
            if isinstance(out[0], Rejected):  # every node refuses a frame alike (the same tick for all)
                sh.count_bad(item[0], out[0].reason)
                continue
            for j in range(len(out[0])):
                _final_counts(sh, k, n)
                _publish(fs, arch, k, Ts, [o[j] for o in out])
                k += 1
        else:
            due = clock.tick_due(k)
            for item in arrivals_until(cloud, due):  # what arrives until the tick is due, then what is queued
                if (frame := fs.decode(item, FleetCloud)) is not None:
                    if vec is not None:
                        if (why := vec.receive(frame)) is not None:
                            sh.count_bad(item[0], why)
                    else:
                        for i, p in zip(frame.plant, frame.packets(), strict=True):
                            nodes[i].receive((p,))
            lateness.record(time.time_ns() - due)
            _final_counts(sh, k, n)
            if vec is not None:
                vec.publish(fs, arch, k, Ts)
            else:
                _publish(fs, arch, k, Ts, [node.tick() for node in nodes])
            k += 1


def main(argv: list[str] | None = None) -> int:
    return run_service("twin", parser(), body, argv)


if __name__ == "__main__":
    sys.exit(main())
