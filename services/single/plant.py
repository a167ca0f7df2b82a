"""plant service: the ball and beam under its local controller; publishes (k, u, y_measured) on the uplink key
and the ground truth on the truth key. The local loop never depends on the cloud.

Start order: waits for proxy, twin and evaluator, publishes ``control/start`` (t0, n, Ts and the whole run
configuration, which the other services check against their own), then runs n samples on the wall clock
(realtime) or as fast as backpressure allows (lockstep), publishes ``control/end`` and waits for the
evaluator's ``control/done`` before closing.

The start and end are *retained*: the plant also serves each on a queryable on its own key, so a service that
starts late or is restarted mid-run gets them with a ``get`` (:meth:`~twinsync.services.runtime.shell.Shell.retained`).
The local loop never waits for the cloud: a cloud service that dies changes nothing here. At the end the wait
for ``done`` is bounded (``--done-timeout``, shorter once the evaluator's liveliness has been gone for the
grace period); without it the plant ends with exit 3 (the run is incomplete).
"""

from __future__ import annotations

import time

from twinsync.plant.loop import LocalLoop
from twinsync.services.cli.run_args import add_config_arguments
from twinsync.services.runtime.credit_sender import CreditSender
from twinsync.services.runtime.shell import (
    INCOMPLETE_EXIT,
    ServiceParser,
    Shell,
    add_common_arguments,
    exit_service,
    run_service,
)
from twinsync.wire.messages import Control, TruthSample, UplinkSample, encode, encode_messages_batch

START_LEAD_S = 0.2  # realtime: t0 is this far after the start message, so everyone is ticking by then


def parser() -> ServiceParser:
    p = ServiceParser(prog="python -m twinsync.services.single.plant", description=__doc__.split("\n\n")[0])
    add_config_arguments(p)
    add_common_arguments(p)
    p.add_argument("--done-timeout", type=float, default=30.0, help="s to wait for the evaluator at the end")
    p.add_argument("--wait-also", action="append", default=[], metavar="SERVICE",
                   help="a service to wait for besides the proxy, twin and evaluator (e.g. opcua: its OPC UA server)")
    return p


def start_body(sh: Shell, t0_ns: int, n: int, **extra) -> dict:
    """The body of a run's ``control/start``: timing, the whole configuration for the others to check, and the
    run's id (``--run-id``, else a fresh one: :func:`~twinsync.wire.run_start.new_run_id`)."""
    from twinsync.wire.run_start import new_run_id

    cfg = sh.cfg
    return {"t0_ns": t0_ns, "n": n, "Ts": cfg.plant.Ts, "clock": cfg.clock, "seed": cfg.seed,
            "scenario": cfg.scenario.name, "config": cfg.to_dict(), "run_id": sh.run_id or new_run_id(), **extra}


def serve_retained(sh: Shell) -> dict[str, bytes]:
    """The run's start and end, retained: served on ``control/<kind>`` once put in the dict returned (kind ->
    payload)."""
    retained: dict[str, bytes] = {}
    for kind in ("start", "end"):
        sh.serve(sh.keys.control(kind), lambda _q, kind=kind: (kind in retained, retained.get(
            kind, b'{"error": "not yet"}')))
    return retained


def body(sh: Shell) -> int:
    cfg = sh.cfg
    loop = LocalLoop.of_run(cfg)
    n, Ts = cfg.n_samples, cfg.plant.Ts
    ctl = sh.subscribe(sh.keys.control("done"))
    retained = serve_retained(sh)
    evaluator = sh.watch("evaluator")
    realtime = cfg.clock == "realtime"
    credit = None if realtime else CreditSender(sh, evaluator)  # lockstep: the evaluator's grants
    sh.announce()
    sh.wait_for({"proxy", "twin", "evaluator", *sh.args.wait_also})
    sh.realtime_settled()
    t0_ns = time.time_ns() + (int(START_LEAD_S * 1e9) if realtime else 0)
    start = Control(sh.keys.plant, "start", start_body(sh, t0_ns, n))
    retained["start"] = encode(start)
    sh.publish(sh.keys.control("start"), start)
    sh.hooks.mark("start")
    print(f"plant: {n} samples, Ts {Ts * 1000:g} ms, clock {cfg.clock}", flush=True)
    plant = sh.keys.plant
    if realtime:
        for k in range(n):
            wait = t0_ns + round(k * Ts * 1e9) - time.time_ns()
            if wait > 0:
                time.sleep(wait / 1e9)
            s = loop.step()
            now = time.time_ns()
            sh.publish(sh.keys.uplink, UplinkSample(plant, s.k, s.t, s.u, s.y, now))
            sh.publish(sh.keys.truth, TruthSample(plant, s.k, s.t, s.r, s.rdot, s.u, s.y, s.setpoint, s.off_beam))
    else:
        _lockstep(sh, loop, n, credit)
    beam = loop.beam()
    end = Control(plant, "end", {"n": n, **beam})
    retained["end"] = encode(end)
    sh.report_final()  # before the end: the evaluator completes the run on it
    sh.publish(sh.keys.control("end"), end)
    print(f"plant: sent {n} samples", flush=True)  # (off the beam: the evaluator says it, once)
    return 0 if sh.wait_done(ctl, sh.args.done_timeout, evaluator) else INCOMPLETE_EXIT


def _lockstep(sh: Shell, loop: LocalLoop, n: int, credit: CreditSender) -> None:
    """Lockstep: the samples B at a time (one uplink and one truth batch each), each batch once the evaluator's
    credit covers it (:class:`~twinsync.services.runtime.credit_sender.CreditSender`; not while the evaluator is
    gone)."""
    plant, B = sh.keys.plant, sh.cfg.lockstep.batch
    time_ns = time.time_ns
    up_pub, truth_pub = sh.publisher(sh.keys.batch("uplink")), sh.publisher(sh.keys.batch("truth"))
    k = 0
    while k < n:
        b = min(B, n - k)
        credit.wait_for_credit(k + b)
        ups, truths = [], []
        for _ in range(b):
            s = loop.step()
            ups.append(UplinkSample(plant, s.k, s.t, s.u, s.y, time_ns()))
            truths.append(TruthSample(plant, s.k, s.t, s.r, s.rdot, s.u, s.y, s.setpoint, s.off_beam))
        up_pub.put(encode_messages_batch(plant, "uplink", ups))
        truth_pub.put(encode_messages_batch(plant, "truth", truths))
        k += b
    if (note := credit.stall_note("plant")) is not None:
        print(note, flush=True)


def main(argv: list[str] | None = None) -> int:
    return run_service("plant", parser(), body, argv, open_at_once=True)


if __name__ == "__main__":
    exit_service(main())
