"""UDP probes for the kernel cross-checks (tests/test_kernel_link.py), run inside network namespaces with
``ip netns exec NS python tests/kernel_probe.py ...``.

``recv HOST PORT SECONDS``: receive until the sender's end marker (or SECONDS of silence); print one JSON
object ``{"packets": [[seq, sent_ns, kernel_rx_ns], ...]}``; kernel_rx_ns is the kernel's receive timestamp
(SO_TIMESTAMPNS, taken as the packet arrives, not when this process reads it), sent_ns the sender's
CLOCK_REALTIME when it sent (namespaces share the clocks).

``send HOST PORT COUNT PAYLOAD_BYTES INTERVAL_S``: COUNT packets of PAYLOAD_BYTES (seq, send time, padding),
INTERVAL_S apart (0: back to back), then end markers.
"""

from __future__ import annotations

import json
import socket
import struct
import sys
import time

HEADER = struct.Struct("<qq")  # seq (-1: end marker), send time (ns)
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)


def recv(host: str, port: int, quiet_s: float) -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, 64 << 20)  # root: hold a whole run, no drops here
    except OSError:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 64 << 20)
    s.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    s.bind((host, port))
    s.settimeout(quiet_s)
    print("ready", flush=True, file=sys.stderr)
    out = []
    while True:
        try:
            data, anc, _, _ = s.recvmsg(65536, socket.CMSG_SPACE(16))
        except TimeoutError:
            break
        seq, sent = HEADER.unpack_from(data)
        if seq < 0:
            break
        rx = time.time_ns()
        for level, kind, cdata in anc:
            if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS:
                sec, nsec = struct.unpack("qq", cdata[:16])
                rx = sec * 1_000_000_000 + nsec
        out.append([seq, sent, rx])
    print(json.dumps({"packets": out}))
    return 0


def send(host: str, port: int, count: int, payload: int, interval_s: float) -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 16 << 20)
    pad = bytes(max(0, payload - HEADER.size))
    t0 = time.perf_counter()
    for i in range(count):
        if interval_s:
            while time.perf_counter() < t0 + i * interval_s:
                pass
        s.sendto(HEADER.pack(i, time.time_ns()) + pad, (host, port))
    time.sleep(0.2 + (0.0 if not interval_s else 10 * interval_s))
    for _ in range(5):
        s.sendto(HEADER.pack(-1, 0), (host, port))
        time.sleep(0.05)
    return 0


if __name__ == "__main__":
    cmd, host, port, *rest = sys.argv[1:]
    if cmd == "recv":
        sys.exit(recv(host, int(port), float(rest[0])))
    sys.exit(send(host, int(port), int(rest[0]), int(rest[1]), float(rest[2])))
