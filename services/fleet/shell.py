"""What the fleet services share on top of :class:`twinsync.services.runtime.shell.Shell`: the fleet file, its
publishers
and subscribers of the fleet's batch streams (``<namespace>/fleet/<stage>``, :mod:`twinsync.wire.fleet`), decoding
with counting, and the fleet's start message (checked by the fleet's digest).

A fleet service runs on the fleet's run configuration (plant id :data:`twinsync.fleet.spec.FLEET_ID`, written by the
launcher) and the fleet file (every plant written out); it announces itself under the role it plays (plant, proxy,
twin, evaluator) at ``<namespace>/fleet/alive/<role>``.
"""

from __future__ import annotations

import gc
import os
import queue
import time
from dataclasses import dataclass, field

from twinsync.config import ConfigError
from twinsync.fleet.spec import Fleet, load_fleet
from twinsync.limits import Refusal
from twinsync.services.runtime.shell import BadInput, ServiceParser, Shell, add_common_arguments
from twinsync.wire.fleet import decode, encode, key
from twinsync.wire.messages import WireError


def fleet_parser(prog: str, description: str) -> ServiceParser:
    from twinsync.services.cli.run_args import add_config_arguments

    p = ServiceParser(prog=prog, description=description)
    p.add_argument("--fleet", required=True, metavar="FILE", help="the fleet file (twinsync.fleet.spec: every plant)")
    add_config_arguments(p)
    add_common_arguments(p)
    return p


@dataclass
class FleetShell:
    """A fleet service's connection: the shell, the fleet, its per-stage publishers."""

    sh: Shell
    fleet: Fleet = field(init=False)
    _pubs: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        try:
            self.fleet = load_fleet(self.sh.cfg, self.sh.args.fleet)
        except ConfigError as exc:
            raise BadInput(str(exc)) from None
        if self.sh.cfg.clock == "realtime" and os.environ.get("TWINSYNC_FLEET_GC") != "on":
            # a tick's objects (decoded columns, lists) hold no cycles: reference counting frees them; the cyclic
            # collector's full passes over a fleet's start-up objects only pause the tick (measured in bench_fleet)
            gc.collect()
            gc.freeze()
            gc.disable()

    @property
    def n(self) -> int:
        return self.fleet.n

    @property
    def nonempty_buckets(self) -> frozenset[int]:
        """A sharded fleet's buckets with plants (an empty one has no streams)."""
        from twinsync.fleet.shard import bucket_plants

        if self.fleet.buckets is None:
            return frozenset()
        if not hasattr(self, "_nonempty"):
            self._nonempty = frozenset(b for b, p in enumerate(bucket_plants(self.fleet.ids, self.fleet.buckets)) if p)
        return self._nonempty

    def twin_services(self) -> set[str]:
        """The liveliness names the run waits for as its twin: ``twin``, or (sharded) every initial worker's
        ``twin-t<j>``."""
        if self.fleet.buckets is None:
            return {"twin"}
        return {f"twin-{w}" for w in initial_workers(self.fleet.twins)}

    def key(self, stage: str) -> str:
        return key(self.sh.cfg.namespace, self.sh.cfg.plant_id, stage)

    def declare(self, *stages: str) -> None:
        """Declare the publishers of ``stages`` now (before the run's start: not on a tick's path)."""
        for stage in stages:
            if stage not in self._pubs:
                self._pubs[stage] = self.sh.publisher(self.key(stage))

    def publish(self, stage: str, msg) -> None:
        pub = self._pubs.get(stage)
        if pub is None:
            self.declare(stage)
            pub = self._pubs[stage]
        pub.put(encode(msg))

    def subscribe(self, stage: str, maxsize: int = 4096) -> queue.Queue:
        return self.sh.subscribe(self.key(stage), maxsize=maxsize)

    def decode(self, item: tuple, cls: type):
        """The message of a subscriber item, or None (counted as bad: malformed, or columns not the fleet's)."""
        try:
            return decode(item[1], cls, self.n)
        except WireError as exc:
            self.sh.count_bad(item[0], Refusal("malformed", str(exc)))
            return None

    def start_body(self, t0_ns: int) -> dict:
        """The body of a fleet run's ``control/start`` (its run id: ``--run-id``, else a fresh one)."""
        from twinsync.wire.run_start import new_run_id

        cfg = self.sh.cfg
        return {"t0_ns": t0_ns, "n": cfg.n_samples, "Ts": cfg.plant.Ts, "clock": cfg.clock, "seed": cfg.seed,
                "fleet": self.fleet.digest(), "plants": list(self.fleet.ids), "config": cfg.to_dict(),
                "run_id": self.sh.run_id or new_run_id()}

    def check_start(self, k: str, body: object) -> bool:
        """A fleet start: True if it is this fleet's; another fleet's refuses (BadInput), a malformed one counts."""
        if not (isinstance(body, dict) and isinstance(body.get("fleet"), str) and isinstance(body.get("n"), int)
                and isinstance(body.get("t0_ns"), int)):
            self.sh.count_bad(k, "a fleet start message without fleet, n and t0_ns")
            return False
        if self.sh.run_id is not None and body.get("run_id") != self.sh.run_id:
            self.sh.count_bad(k, Refusal("other-run", f"a fleet start of run {body.get('run_id')!r}, not of this "
                                                      f"run ({self.sh.run_id})"))
            return False
        if body["fleet"] != self.fleet.digest():
            raise BadInput(f"my fleet differs from the run's (digest {self.fleet.digest()} != {body['fleet']}); "
                           "refusing to take part")
        return True


def initial_workers(m: int) -> list[str]:
    """The worker ids of a sharded fleet's twin processes at the start: ``t0..t{m-1}``."""
    return [f"t{j}" for j in range(m)]


def now_ns() -> int:
    return time.time_ns()
