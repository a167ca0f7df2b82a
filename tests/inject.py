"""A hostile injector, as its own process (a put that blocks under backpressure must not stall the test's
threads reading the services' output): puts the (key, payload) pairs of a JSON file, again and again, until
SIGTERM; prints one line once its session is open. ``--secret FILE``: each put with the run's MAC (an insider, or a
stolen secret: what then stands is the decoders' refusal of what no run produces); without it, none (all of it
refused as ``bad-mac`` first).
Usage: python -m tests.inject FILE ENDPOINT_TO_LISTEN ENDPOINT_TO_CONNECT... [--secret FILE]"""

from __future__ import annotations

import base64
import json
import signal
import sys
import time


def main(argv: list[str]) -> int:
    import zenoh

    from twinsync.transport.zenoh_session import SessionSettings, open_session
    from twinsync.wire.auth import RunAuth

    auth = None
    if "--secret" in argv:
        i = argv.index("--secret")
        auth = RunAuth.from_file(argv[i + 1])
        argv = argv[:i] + argv[i + 2:]
    path, listen, *connect = argv
    puts = [(key, p, None if auth is None else auth.tag(key, p))
            for key, p in ((key, base64.b64decode(p)) for key, p in json.loads(open(path).read()))]
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    s = open_session(SessionSettings(listen=[listen], connect=connect))
    print("injector: ready", flush=True)  # the test starts the run now (a run may end in well under a second)
    sent = 0
    try:
        while not stop:
            for key, payload, attachment in puts:
                s.put(key, payload, attachment=attachment, congestion_control=zenoh.CongestionControl.BLOCK)
                sent += 1
            time.sleep(0.02)
    finally:
        s.close()
        print(f"injector: sent {sent}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
