"""``twinsync``: one command, a subcommand per job. Bad input: one line on stderr, exit code 2."""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from twinsync.diagnostics.bytecode import use_bytecode_cache

#: subcommand name -> (module under ``twinsync.services.cli.commands`` exposing ``add_arguments(parser)`` and
#: ``run(args) -> int`` and a docstring, summary).
#: Only the module of the command being run is imported, so ``twinsync --help`` starts fast.
COMMANDS: dict[str, tuple[str, str]] = {
    "up": ("up", "run the whole system: plant, proxy, twin, evaluator over Zenoh"),
    "experiment": ("experiment", "the paper's experiment in one process: table and figures"),
    "identify": ("identify", "identify the twin's model (ARMAX by PEM), checked, to JSON"),
    "report": ("report", "score run logs (MCAP): the experiment's table from logs alone"),
    "replay": ("replay", "replay a recorded run into twins of any architecture, compare"),
    "recover": ("recover", "rebuild a valid MCAP file from a log cut short"),
    "config": ("config", "show the resolved run configuration as TOML"),
    "sweep": ("sweep", "sweep delay x loss (x netem fields) x seeds on Dask: table, curves"),
    "net": ("net", "see or change a running system's uplink (netem profile) over Zenoh"),
    "secret": ("secret", "make a run secret file for services started by hand or a deployment"),
    "cache": ("cache", "the model cache: its folder, entries and bound; --prune, --clear"),
    "edge": ("edge", "run the system with an edge for its plant: an OPC UA server's nodes ([edge.opcua])"),
    "deploy": ("deploy", "deploy init DIR: a secure deployment's certificates, run secret and Zenoh configs"),
}


def _version() -> str:
    import importlib.metadata as md

    try:
        return md.version("twinsync")
    except md.PackageNotFoundError:
        return "unknown"


class _Version(argparse.Action):
    """``--version``: the installed version, looked up only when asked for (importlib.metadata: ~25 ms of every
    command's start otherwise)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help=None):
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        print(f"twinsync {_version()}")  # (on stdout, as argparse's own version action)
        parser.exit()


class Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, not usage + message
        from twinsync.services.cli.args import UsageError

        raise UsageError(f"{self.prog}: {message}")


def build_parser(command: str | None = None) -> Parser:
    """The parser; the subcommand ``command`` in full (its module imported), the others by their summary."""
    parser = Parser(prog="twinsync", description="Digital-twin synchronization testbed (ball and beam, Zenoh, MCAP).")
    parser.add_argument("--version", action=_Version, help="show program's version number and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    for name, (modname, summary) in COMMANDS.items():
        if name != command:
            sub.add_parser(name, help=summary)
            continue
        mod = importlib.import_module(f"twinsync.services.cli.commands.{modname}")
        p = sub.add_parser(name, help=summary, description=(mod.__doc__ or "").strip(),
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    if argv is None:  # the command itself (its console script), not a caller in its own process
        use_bytecode_cache()  # (twinsync.diagnostics.bytecode: no recompiling of every module at every start)
    from twinsync.errors import MissingExtra
    from twinsync.services.cli.args import UsageError  # (imported after: its imports use the bytecode cache)

    argv = sys.argv[1:] if argv is None else argv
    command = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(command if command in COMMANDS else None)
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
    except MissingExtra as exc:  # (its message names the command or flag that needs the extra)
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # the reader of our output went away (``twinsync report --json | head``): quietly
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # the interpreter's final flush finds no pipe
        return 0


if __name__ == "__main__":
    sys.exit(main())
