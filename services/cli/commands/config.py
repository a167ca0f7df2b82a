"""Show the resolved run configuration: the defaults, a --config file and any flags, printed as TOML.

``twinsync config show`` prints every key with its value (the defaults when nothing is given); the output
is itself a valid --config file. ``twinsync config show --config F --set plant.L=2.0`` shows what a run with
those arguments would use; a bad file or key is refused with one line naming it (exit 2).
"""

from __future__ import annotations

import argparse

from twinsync.config import ConfigError
from twinsync.services.cli import args as ca
from twinsync.services.cli.run_args import add_config_arguments, config_from_args


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("action", choices=("show",), help="show: print the resolved configuration as TOML")
    add_config_arguments(p)
    p.add_argument("--json", action="store_true", help="print it as JSON instead")


def run(args: argparse.Namespace) -> int:
    try:
        cfg = config_from_args(args)
    except ConfigError as exc:
        raise ca.UsageError(str(exc)) from None
    if args.json:
        ca.print_json(cfg.to_dict())
    else:
        print(cfg.to_toml(), end="")
    return 0
