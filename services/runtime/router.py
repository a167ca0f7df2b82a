"""router service: a Zenoh router (a Python session in router mode: no separate binary needed) for the secure
deployment -- every other service is its client over mutual TLS, and its access control decides who may put
what (twinsync.transport.deploy). ``zenohd -c FILE`` with the same configuration file is its drop-in replacement.

    python -m twinsync.services.runtime.router --zenoh-config deploy-dir/router.json5
"""

from __future__ import annotations

import signal
import sys
import threading

import zenoh


def main(argv: list[str] | None = None) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="python -m twinsync.services.runtime.router", description=__doc__.split("\n\n")[0])
    p.add_argument("--zenoh-config", required=True, metavar="FILE", help="the router's zenoh JSON5 configuration")
    args = p.parse_args(argv)
    try:
        conf = zenoh.Config.from_file(args.zenoh_config)
    except Exception as exc:  # noqa: BLE001 - a bad file is the user's input: one line, exit 2
        print(f"router: cannot read {args.zenoh_config} ({exc})", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        session = zenoh.open(conf)
    except Exception as exc:  # noqa: BLE001 - e.g. the port is taken, a certificate is missing
        print(f"router: cannot start ({exc})", file=sys.stderr)
        return 2
    try:
        print("router: up", flush=True)
        stop.wait()
    finally:
        session.close()
    print("router: stopped", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
