"""``twinsync``: one command, a subcommand per job. Bad input: one line on stderr, exit code 2."""

from __future__ import annotations

import argparse
import importlib
import sys

from services.cli_args import UsageError

#: subcommand name -> module exposing ``add_arguments(parser)`` and ``run(args) -> int`` (+ a docstring)
COMMANDS: dict[str, str] = {
    "up": "services.cmd_up",
    "experiment": "services.cmd_experiment",
    "identify": "services.cmd_identify",
    "report": "services.cmd_report",
    "replay": "services.cmd_replay",
    "recover": "services.cmd_recover",
}


class Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, not usage + message
        raise UsageError(f"{self.prog}: {message}")


def build_parser() -> Parser:
    parser = Parser(prog="twinsync", description="Digital-twin synchronization testbed (ball and beam, Zenoh, MCAP).")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    for name, modname in COMMANDS.items():
        mod = importlib.import_module(modname)
        doc = (mod.__doc__ or "").strip()
        p = sub.add_parser(name, help=doc.splitlines()[0] if doc else None, description=doc,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)  # argparse's own messages already name the command
    except UsageError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except UsageError as exc:
        print(f"error: twinsync {args.command}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
