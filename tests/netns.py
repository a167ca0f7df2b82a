"""Two network namespaces joined by a veth pair, for the tests that need a real link between "hosts": the
kernel cross-checks (tests/test_kernel_link.py) and the system spread over two namespaces. The ``pair``
fixture makes them and always removes them; it skips, naming why, without root or iproute2."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

PROBE = Path(__file__).with_name("kernel_probe.py")
PORT = 9999


def _run(*argv: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(list(argv), capture_output=True, text=True, check=check, timeout=30)


class Pair:
    """Namespaces ``a`` (sender) and ``b`` (receiver), veth ``va`` (10.x.y.1) -- ``vb`` (10.x.y.2)."""

    def __init__(self) -> None:
        tag = uuid.uuid4().hex[:6]
        self.a, self.b = f"tsa-{tag}", f"tsb-{tag}"
        self.va, self.vb = f"va{tag}", f"vb{tag}"
        octet = int(tag[:2], 16)
        self.ip_a, self.ip_b = f"10.231.{octet}.1", f"10.231.{octet}.2"

    def up(self) -> None:
        for ns in (self.a, self.b):
            _run("ip", "netns", "add", ns)
            _run("ip", "-n", ns, "link", "set", "lo", "up")
        _run("ip", "link", "add", self.va, "netns", self.a, "type", "veth", "peer", "name", self.vb, "netns", self.b)
        _run("ip", "-n", self.a, "addr", "add", f"{self.ip_a}/30", "dev", self.va)
        _run("ip", "-n", self.b, "addr", "add", f"{self.ip_b}/30", "dev", self.vb)
        for ns, dev in ((self.a, self.va), (self.b, self.vb)):
            _run("ip", "-n", ns, "link", "set", dev, "up")

    def down(self) -> None:
        for ns in (self.a, self.b):
            _run("ip", "netns", "del", ns, check=False)

    def qdisc(self, kind: str, *params: str) -> None:
        """``tc qdisc add`` a root qdisc on a's end of the link, or skip naming what tc said."""
        skip_unless_tools("tc")
        r = _run("ip", "netns", "exec", self.a, "tc", "qdisc", "add", "dev", self.va, "root", kind, *params,
                 check=False)
        if r.returncode != 0:
            pytest.skip(f"the kernel has no {kind} here: tc says {r.stderr.strip()!r}")

    def probe(self, count: int, payload: int, interval_s: float) -> list[list[int]]:
        """Send ``count`` packets from a to b; the received [seq, sent_ns, kernel_rx_ns]."""
        rx = subprocess.Popen(["ip", "netns", "exec", self.b, sys.executable, str(PROBE), "recv", self.ip_b,
                               str(PORT), "5"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            assert rx.stderr is not None and rx.stderr.readline().strip() == "ready"
            _run("ip", "netns", "exec", self.a, sys.executable, str(PROBE), "send", self.ip_b, str(PORT), str(count),
                 str(payload), str(interval_s))
            out, err = rx.communicate(timeout=60)
        finally:
            if rx.poll() is None:
                rx.kill()
        assert rx.returncode == 0, err
        return json.loads(out)["packets"]


def skip_unless_tools(*tools: str) -> None:
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root")
    for tool in tools:
        if shutil.which(tool) is None:
            pytest.skip(f"{tool} is not installed (Debian: iproute2 for ip and tc, nftables for nft)")


@pytest.fixture
def pair():
    skip_unless_tools("ip")
    p = Pair()
    try:
        p.up()
    except subprocess.CalledProcessError as exc:
        p.down()
        pytest.skip(f"cannot make network namespaces here ({exc.stderr.strip()})")
    try:
        yield p
    finally:
        p.down()


