"""Flags that describe the run (shared by the services and the launcher)."""

from __future__ import annotations

import argparse

from common.experiment import identify
from common.scenario import Scenario, load_scenario
from common.sysid import IdentifiedModel
from services import cli_args as ca
from services.runtime import BadInput

CLOCKS = ("realtime", "lockstep")


def add_run_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("run")
    g.add_argument("--clock", choices=CLOCKS, default="realtime",
                   help="realtime: wall-clock Ts; lockstep: virtual time, deterministic, as fast as possible")
    g.add_argument("--seed", type=ca.non_negative_int, default=0, help="run seed (default 0)")
    g.add_argument("--scenario", default="paper", help="built-in scenario or TOML file (default paper)")
    g.add_argument("--duration", type=ca.non_negative_float, default=None,
                   help="override the scenario's duration, s")


def scenario_of(args: argparse.Namespace) -> Scenario:
    try:
        sc = load_scenario(args.scenario)
    except ValueError as exc:
        raise BadInput(str(exc)) from None
    if args.duration is not None:
        if args.duration <= 0:
            raise BadInput("--duration must be > 0")
        sc = sc.with_duration(args.duration)
    return sc


def load_model(path: str | None, seed: int, who: str) -> IdentifiedModel:
    """The model file given, or (none given) one identified afresh for ``seed``."""
    if path:
        try:
            return IdentifiedModel.load(path)
        except ValueError as exc:
            raise BadInput(str(exc)) from None
    print(f"{who}: no --model, identifying one (seed {seed})", flush=True)
    return identify(seed)[0]
