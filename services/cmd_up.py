"""Run the whole system: plant, proxy, twin and evaluator as separate processes over Zenoh.

Identifies the model once (or loads --model), picks free loopback ports, starts the services with
prefixed logs, waits for the scenario to end (or Ctrl-C / SIGTERM: everything stops cleanly), then prints
the evaluator's table and the MCAP path.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from common.experiment import identify
from services import cli_args as ca
from services.launcher import run_all, service_commands
from services.run_args import CLOCKS


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--arch", type=ca.architecture, default="kalman", help="twin architecture (default kalman)")
    p.add_argument("--clock", choices=CLOCKS, default="realtime", help="realtime (default) or lockstep")
    p.add_argument("--seed", type=ca.non_negative_int, default=0, help="run seed (default 0)")
    p.add_argument("--scenario", default="paper", help="built-in scenario or TOML file (default paper)")
    p.add_argument("--duration", type=ca.non_negative_float, default=None, help="override the scenario length, s")
    p.add_argument("--delay", type=ca.non_negative_float, default=0.040, help="uplink delay, s (default 0.040)")
    p.add_argument("--loss", type=ca.probability, default=0.025, help="uplink loss (default 0.025)")
    p.add_argument("--model", type=ca.model_file, default=None, help="identified model JSON (default: identify)")
    p.add_argument("--log", type=Path, default=None, help="MCAP path (default runs/<time>-<arch>-<clock>.mcap)")
    p.add_argument("--namespace", default="twinsync", help="key prefix (default twinsync)")
    p.add_argument("--json", action="store_true", help="print the run's result as one JSON object on stdout")
    p.add_argument("--timeout", type=ca.non_negative_float, default=None, help="give up after this many s")


def run(args: argparse.Namespace) -> int:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    log = args.log or Path("runs") / f"{stamp}-{args.arch}-{args.clock}-seed{args.seed}.mcap"
    log.parent.mkdir(parents=True, exist_ok=True)
    model_path = log.with_suffix(".model.json")
    if args.model is None:
        ca.progress(f"up: identifying the model (seed {args.seed}, 300 s closed-loop experiment)...")
        model, _ = identify(args.seed)
    else:
        model = args.model
    model.save(model_path)
    commands = service_commands(arch=args.arch, clock=args.clock, seed=args.seed, model=model_path, log=log,
                                namespace=args.namespace, scenario=args.scenario, duration=args.duration,
                                delay=args.delay, loss=args.loss)
    codes = run_all(commands, args.timeout, out=sys.stderr if args.json else None)
    if codes is None:
        ca.progress(f"up: stopped; the log was finished on shutdown: {log}")
        return 130
    bad = {n: c for n, c in codes.items() if c != 0}
    if bad:
        ca.progress(f"up: services failed: {bad}")
        return 1
    ca.progress(f"up: done; MCAP log {log} (open it in Foxglove, or `twinsync report {log}`)")
    if args.json:
        from services.cli import main as cli_main

        return cli_main(["report", str(log), "--json"])
    return 0
