"""Make a run secret for services started by hand or by a deployment (compose, systemd): 32 random bytes as 64 hex
digits in a new file of mode 0600 (never over an existing one), to give every service of the run as ``--secret
FILE``. Each message of the run then carries its MAC, and a message without the run's is refused
(:mod:`twinsync.wire.auth`). ``twinsync up`` makes its own for each run; keep a deployment's beside its certificates,
readable by the services' user only. Prints the file and the run id (which a new secret changes: a fresh one per run
keeps an earlier run's messages out).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from twinsync.services.cli import args as ca


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", type=Path, help="the secret file to create (it must not exist)")


def run(args: argparse.Namespace) -> int:
    from twinsync.wire.auth import new_secret, run_id_of, write_secret

    secret = new_secret()
    try:
        write_secret(args.file, secret)
    except FileExistsError:
        raise ca.UsageError(f"{args.file} exists: a run secret is never replaced; give a new file") from None
    except OSError as exc:
        raise ca.UsageError(f"cannot write {args.file} ({exc.strerror or exc})") from None
    print(f"run secret {args.file} (mode 0600), run id {run_id_of(secret).hex()}")
    return 0
