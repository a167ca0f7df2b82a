"""Zenoh session configuration, topology, publishers and liveliness for twinsync services.

Defaults are safe on a shared host: peer mode on loopback, multicast scouting and gossip off, explicit
``tcp/127.0.0.1:PORT`` endpoints (never zenoh's default listen ``tcp/[::]:0``, which is every interface).

Topology (:func:`loopback_mesh`): every service listens on its own port and connects to every other
service's port, a full mesh of peers. Peers keep retrying a connect endpoint that is not up yet (every
0.1 s doubling up to 1 s here), so the start order does not matter. Opening a peer whose connect
endpoints are not all up yet waits up to the scouting delay (0.5 s default) before returning.

Reliability per key (:func:`publisher_for`), all in transport lossless = RELIABLE + CongestionControl.BLOCK:

========================  =====================  =========================================================
key                       direction              why lossless
========================  =====================  =========================================================
``.../uplink``            plant -> proxy         loss on the cloud link is the proxy's alone, on purpose
``.../truth``             plant -> evaluator     ground truth must be complete
``.../cloud``             proxy -> twin          the proxy already applied the link model; lockstep needs
                                                 one frame per tick
``.../link``              proxy -> evaluator     loss marks are data, not loss
``.../twin``              twin -> evaluator      evaluated output
``.../control/*``         any                    run start/end/done must arrive
``.../alive/*``           liveliness tokens      (not published; tokens)
========================  =====================  =========================================================

DROP (``lossless=False``) lost 0.7-12 % of messages flat out on this kind of host, so it is only for
optional, best-effort side channels (e.g. live previews).

Sessions with callback subscribers must be closed before the process ends (otherwise it hangs on exit):
use :func:`session_scope` or close in ``finally``.
"""

from __future__ import annotations

import json
import os
import random
import socket
import threading
import time
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import zenoh

from twinsync.errors import MissingServices
from twinsync.wire.messages import Keys, check_id

MODES = ("peer", "client", "router")
LOOPBACK = "127.0.0.1"

# Retry of connect endpoints that are not up yet (zenoh's defaults: 1 s initial, 4 s max).
_CONNECT_RETRY = {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}
# Batches a link's data queue holds before a lossless (BLOCK) put waits (zenoh's default 2, its maximum 16): express
# puts are one batch each, so with 2 a receiver off the CPU for two ticks (a loaded host) blocked the fleet plant's
# put of truth or uplink tens of ms (``$TWINSYNC_PUT_TRACE``); 16 absorbs such a stall, losing nothing.
_TX_QUEUE_DATA_BATCHES = 16
# Zenoh's shared-memory transport optimisation (on by default) copies every payload over 3 KB into a shared-memory
# pool when both peers are on one host. The pool is made at the first such put, which then blocks 5-6 ms: the fleet
# plant's first tick of every run was late by it ($TWINSYNC_PUT_TRACE), and the pools cost each fleet process 30-75 MB
# of RSS. Off, payloads go over the link: lockstep throughput is the same (bench_services.py, run both ways). An
# operator's Zenoh config file decides for itself.
_SHM_TRANSPORT_OPTIMIZATION = False


def endpoint(port: int, host: str = LOOPBACK) -> str:
    """``tcp/{host}:{port}``."""
    return f"tcp/{host}:{port}"


def _ephemeral_range() -> tuple[int, int]:
    """The kernel's range for outgoing connections' source ports (Linux; a usual default elsewhere)."""
    try:
        lo, hi = open("/proc/sys/net/ipv4/ip_local_port_range").read().split()
        return int(lo), int(hi)
    except (OSError, ValueError):
        return 32768, 60999


def free_ports(n: int, host: str = LOOPBACK) -> list[int]:
    """``n`` distinct TCP ports free right now on ``host``, chosen *below* the ephemeral range.

    A port from bind(0) lies in the ephemeral range, where an outgoing connection (a peer retrying its
    connect endpoints) can take it before the listener binds, or connect to itself on loopback when it is
    its own target; ports outside the range avoid both. Which ports is not part of any result, so they
    come from the OS's entropy, not from a run's seeded generators.
    """
    lo = 20000
    hi = max(lo + 1000, _ephemeral_range()[0] - 1)
    rng = random.SystemRandom()
    ports: list[int] = []
    socks: list[socket.socket] = []
    try:
        for _ in range(200 * n):
            if len(ports) == n:
                break
            port = rng.randrange(lo, hi)
            if port in ports:
                continue
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            try:
                s.bind((host, port))
            except OSError:
                s.close()
                continue
            socks.append(s)
            ports.append(port)
        if len(ports) < n:
            raise OSError(f"no {n} free TCP ports found on {host} in {lo}-{hi}")
        return ports
    finally:
        for s in socks:
            s.close()


def free_port(host: str = LOOPBACK) -> int:
    """A TCP port free right now on ``host`` (see :func:`free_ports`)."""
    return free_ports(1, host)[0]


@dataclass
class SessionSettings:
    """How one service opens its Zenoh session.

    Without ``config_file``: ``mode`` None means peer, ``multicast_scouting``/``gossip`` None mean off,
    empty ``listen`` means ``tcp/127.0.0.1:0`` (peer/router; clients do not listen).
    With ``config_file`` (a zenoh JSON5 file) the file is authoritative and only fields set explicitly
    here (non-empty lists, non-None values) override it.
    """

    mode: str | None = None
    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)
    multicast_scouting: bool | None = None
    gossip: bool | None = None
    config_file: str | None = None

    def __post_init__(self) -> None:
        if self.mode is not None and self.mode not in MODES:
            raise ValueError(f"invalid zenoh mode {self.mode!r} (expected one of {', '.join(MODES)})")
        for ep in [*self.listen, *self.connect]:
            if not isinstance(ep, str) or "/" not in ep:
                raise ValueError(f"invalid zenoh endpoint {ep!r} (expected e.g. tcp/127.0.0.1:7447)")

    @classmethod
    def from_env(cls, env: dict[str, str] | None = None, **kwargs: Any) -> SessionSettings:
        """Settings with ``config_file`` taken from ``ZENOH_CONFIG`` (if set and not given in kwargs)."""
        env = dict(os.environ) if env is None else env
        if kwargs.get("config_file") is None and env.get("ZENOH_CONFIG"):
            kwargs["config_file"] = env["ZENOH_CONFIG"]
        return cls(**kwargs)

    def to_config(self) -> zenoh.Config:
        """The zenoh.Config these settings describe (file + explicit overrides, or safe defaults)."""
        if self.config_file is not None:
            if not os.path.isfile(self.config_file):
                raise FileNotFoundError(f"zenoh config file {self.config_file} does not exist")
            conf = zenoh.Config.from_file(self.config_file)
            overrides: dict[str, Any] = {}
            if self.mode is not None:
                overrides["mode"] = self.mode
            if self.listen:
                overrides["listen/endpoints"] = self.listen
            if self.connect:
                overrides["connect/endpoints"] = self.connect
            if self.multicast_scouting is not None:
                overrides["scouting/multicast/enabled"] = self.multicast_scouting
            if self.gossip is not None:
                overrides["scouting/gossip/enabled"] = self.gossip
        else:
            conf = zenoh.Config()
            mode = self.mode or "peer"
            listen = self.listen or ([] if mode == "client" else [endpoint(0)])
            overrides = {
                "mode": mode,
                "listen/endpoints": listen,
                "connect/endpoints": self.connect,
                "connect/retry": _CONNECT_RETRY,
                "scouting/multicast/enabled": bool(self.multicast_scouting),
                "scouting/gossip/enabled": bool(self.gossip),
                "transport/link/tx/queue/size/data": _TX_QUEUE_DATA_BATCHES,
                "transport/shared_memory/transport_optimization/enabled": _SHM_TRANSPORT_OPTIMIZATION,
            }
        for key, value in overrides.items():
            conf.insert_json5(key, json.dumps(value))
        return conf


@dataclass(frozen=True)
class Mesh:
    """Endpoints of a full loopback mesh: every service listens on its own, connects to all others."""

    endpoints: dict[str, str]

    def settings(self, service: str, **kwargs: Any) -> SessionSettings:
        """Settings for ``service``: listen on its endpoint, connect to every other service's."""
        if service not in self.endpoints:
            raise KeyError(f"service {service!r} is not in the mesh ({', '.join(self.endpoints)})")
        others = [ep for name, ep in self.endpoints.items() if name != service]
        return SessionSettings(listen=[self.endpoints[service]], connect=others, **kwargs)


def loopback_mesh(services: Sequence[str], base_port: int | None = None, host: str = LOOPBACK) -> Mesh:
    """A :class:`Mesh` for ``services`` on one host: ports ``base_port + i``, or free ports if None."""
    names = [check_id(s, "service name") for s in services]
    if len(set(names)) != len(names):
        raise ValueError(f"duplicate service names in {names}")
    if base_port is None:
        ports = free_ports(len(names), host)
    else:
        ports = [base_port + i for i in range(len(names))]
    return Mesh({name: endpoint(port, host) for name, port in zip(names, ports, strict=True)})


def open_session(settings: SessionSettings) -> zenoh.Session:
    """Open a session; the caller must ``close()`` it (prefer :func:`session_scope`)."""
    return zenoh.open(settings.to_config())


@contextmanager
def session_scope(settings: SessionSettings) -> Iterator[zenoh.Session]:
    """Open a session and always close it (avoids the exit hang of callback subscribers)."""
    session = open_session(settings)
    try:
        yield session
    finally:
        session.close()


def publisher_for(
    session: zenoh.Session, key: str, *, lossless: bool, express: bool = False
) -> zenoh.Publisher:
    """JSON publisher on ``key``: lossless => RELIABLE + BLOCK, else BEST_EFFORT + DROP."""
    return session.declare_publisher(
        key,
        encoding=zenoh.Encoding.APPLICATION_JSON,
        reliability=zenoh.Reliability.RELIABLE if lossless else zenoh.Reliability.BEST_EFFORT,
        congestion_control=zenoh.CongestionControl.BLOCK if lossless else zenoh.CongestionControl.DROP,
        express=express,
    )


def announce(session: zenoh.Session, keys: Keys, service: str) -> zenoh.LivelinessToken:
    """Declare ``service``'s liveliness token; it lives until undeclared or the session closes.

    Keep the returned token referenced: zenoh undeclares a token whose Python object is collected.
    """
    return session.liveliness().declare_token(keys.alive(service))


def _service_of(key_expr: object) -> str:
    return str(key_expr).rsplit("/", 1)[-1]


def wait_for(
    session: zenoh.Session, keys: Keys, services: Iterable[str], timeout_s: float, poll_s: float = 0.1
) -> set[str]:
    """Wait until every named service's token is alive; return all services alive then.

    Raises :class:`MissingServices` naming the absent ones after ``timeout_s`` (s). No polling: a token's arrival
    (or a reply of the get) wakes the wait at once; ``poll_s`` (s) only bounds how long it sleeps between two looks
    at the deadline (and at a signal).
    """
    wanted = {_service_of(keys.alive(s)) for s in services}
    deadline = time.monotonic() + timeout_s
    alive: set[str] = set()
    lock = threading.Lock()
    changed = threading.Event()

    def seen(key_expr: object, present: bool) -> None:  # (a zenoh thread)
        with lock:
            (alive.add if present else alive.discard)(_service_of(key_expr))
        changed.set()

    def on_token(sample: zenoh.Sample) -> None:
        seen(sample.key_expr, sample.kind == zenoh.SampleKind.PUT)

    def on_reply(reply: zenoh.Reply) -> None:
        if reply.ok is not None:
            seen(reply.ok.key_expr, True)

    liveliness = session.liveliness()
    # Subscriber first (with history), then a get: a token declared in between is not missed. Both deliver to
    # callbacks: the wait never blocks on the get (it ends when every peer has replied, or at its timeout).
    sub = liveliness.declare_subscriber(keys.alive_all, on_token, history=True)
    try:
        liveliness.get(keys.alive_all, handler=on_reply, timeout=max(0.05, min(timeout_s, 2.0)))
        while True:
            changed.clear()  # (before the look: a token arriving after it wakes the wait below)
            with lock:
                if wanted <= alive:
                    return set(alive)
            now = time.monotonic()
            if now >= deadline:
                with lock:
                    raise MissingServices(wanted - alive, timeout_s, keys.prefix)
            changed.wait(min(poll_s, deadline - now))
    finally:
        sub.undeclare()


__all__ = ["LOOPBACK", "MODES", "Mesh", "MissingServices", "SessionSettings", "announce", "endpoint", "free_port",
           "free_ports", "loopback_mesh", "open_session", "publisher_for", "session_scope", "wait_for"]
