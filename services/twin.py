"""twin service: the cloud digital twin. Consumes only the proxied (cloud) stream and publishes y'_k for its
current sample time k; the architecture is picked by --arch from the twin registry.

lockstep: one step per cloud frame, strictly in tick order. realtime: steps on its own Ts timer at
t0 + (k + 1/2) Ts with whatever has arrived by then (the half-period phase lets a packet that is due at
tick k's sample time, plus transport latency, count at tick k).
"""

from __future__ import annotations

import sys
import time

from common.impairment import Packet
from common.plant import PlantConfig
from common.twins import TwinContext, make_twin
from common.wire import CloudFrame, Control, TwinSample
from services import cli_args as ca
from services.run_args import add_run_arguments, load_model, scenario_of
from services.runtime import ServiceParser, Shell, add_common_arguments, get, get_nowait, run_service

TICK_PHASE = 0.5  # realtime: the twin's tick k happens at t0 + (k + TICK_PHASE) Ts


def parser() -> ServiceParser:
    p = ServiceParser(prog="python -m services.twin", description=__doc__.splitlines()[0])
    p.add_argument("--arch", type=ca.architecture, default="kalman",
                   help="twin architecture: controller-copy|kalman|pid-tracking|kalman-nowcast or I|II|III")
    p.add_argument("--model", default=None, help="identified model JSON (default: identify with --seed)")
    add_run_arguments(p)
    add_common_arguments(p)
    return p


def body(sh: Shell) -> int:
    args = sh.args
    scenario = scenario_of(args)
    model = load_model(args.model, args.seed, "twin")
    pc = PlantConfig()
    twin = make_twin(args.arch, TwinContext(model=model, scenario=scenario, process_var=pc.process_var,
                                            measurement_var=pc.measurement_var))
    cloud = sh.subscribe(sh.keys.cloud)
    ctl = sh.subscribe(sh.keys.control_all)
    sh.announce()
    sh.wait_for({"evaluator"})
    plant, Ts = sh.keys.plant, model.Ts
    start: dict | None = None
    k = 0
    newest: int | None = None
    print(f"twin: architecture {twin.name}, clock {args.clock}", flush=True)

    def emit(k: int) -> None:
        y = twin.step(k)
        sh.publish(sh.keys.twin, TwinSample(plant, twin.name, k, k * Ts, y, newest, time.time_ns()))

    while True:
        while (c := get(ctl, 0)) is not None:
            msg = sh.decode(c[0], c[1], Control)
            if msg is None:
                continue
            if msg.kind == "start":
                start = msg.body
            elif msg.kind == "done":
                return 0
        n = int(start["n"]) if start else None
        if n is not None and k >= n:
            time.sleep(0.05)  # finished: idle until 'done'
            continue
        if args.clock == "lockstep":
            item = get(cloud, 0.1)
            if item is None:
                continue
            frame = sh.decode(item[0], item[1], CloudFrame)
            if frame is None:
                continue
            if frame.tick is None or frame.tick < k:
                sh.count_bad(item[0], f"unexpected frame tick {frame.tick} (next is {k})")
                continue
            while k < frame.tick:  # should not happen on a reliable link: step the missing ticks empty
                sh.count_bad(item[0], f"frame for tick {k} missing")
                emit(k)
                k += 1
            for p in frame.packets:
                twin.receive(Packet(p.k, p.t, p.u, p.y))
                newest = p.k if newest is None else max(newest, p.k)
            emit(k)
            k += 1
        else:
            if start is None:
                time.sleep(0.01)  # not started yet; cloud items queue up meanwhile
                continue
            period = float(start.get("Ts", Ts))  # wall-clock period (a faster replay shortens it)
            due = int(start["t0_ns"]) + round((k + TICK_PHASE) * period * 1e9)
            while True:  # take what arrives until the tick is due, then whatever is already queued
                wait = (due - time.time_ns()) / 1e9
                item = get(cloud, wait) if wait > 0 else get_nowait(cloud)
                if item is None:
                    if wait <= 0:
                        break
                    continue
                frame = sh.decode(item[0], item[1], CloudFrame)
                if frame is not None:
                    for p in frame.packets:
                        twin.receive(Packet(p.k, p.t, p.u, p.y))
                        newest = p.k if newest is None else max(newest, p.k)
            emit(k)
            k += 1


def main(argv: list[str] | None = None) -> int:
    return run_service("twin", parser(), body, argv)


if __name__ == "__main__":
    sys.exit(main())
