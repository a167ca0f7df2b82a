"""The run, live, in the Foxglove app: the evaluator serves every channel it logs on a Foxglove WebSocket server,
with the same topics, JSON messages and JSON Schemas as its MCAP file (so one layout,
``deploy/foxglove/twinsync.json``, serves both). Foxglove: *Open connection* -> *Foxglove WebSocket* ->
``ws://HOST:PORT``.

The server speaks the Foxglove WebSocket protocol (github.com/foxglove/ws-protocol, docs/spec.md: serverInfo,
advertise, subscribe / unsubscribe, binary message data) under either subprotocol, ``foxglove.sdk.v1`` (the
Foxglove app, the foxglove-sdk clients) or ``foxglove.websocket.v1`` (``@foxglove/ws-protocol``'s FoxgloveClient);
it is built on ``websockets`` because foxglove-sdk's server accepts ``foxglove.sdk.v1`` only.

Every channel of the run log is advertised when the server starts. A viewer that subscribes late is sent at once
the last messages of the latched topics (``latched``: the run's /control start with its configuration, /net,
...), then everything from then on (the MCAP file has it all). Log times are the MCAP file's (lockstep: the sample
grid), so the plots read alike. Each client has its own bounded queue: a slow viewer loses messages (counted),
never holds the run. At the end every client is closed with code 1000 (normal closure).
"""

from __future__ import annotations

import json
import queue
import socket
import struct
import threading
import time
from collections import deque
from collections.abc import Iterable, Mapping

from twinsync.errors import require_extra

SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")  # the same protocol under both names
BACKLOG = 1024  # messages queued per client at most (more: dropped and counted)
#: The topics a late subscriber is sent at once, and how many of their last messages: the run's control (start,
#: with its configuration; end; done), the network's last setting, the last alarm, fault and rejection report.
LATCHED = {"/control": 8, "/net": 1, "/alarm": 1, "/fault": 1, "/rejected": 1}
_CLOSE = object()  # a client queue's last item: close with 1000 once what is before it is sent


def parse_address(text: str) -> tuple[str, int]:
    """``"8765"`` or ``"HOST:PORT"`` -> (host, port); loopback unless a host is given. ValueError if not."""
    host, sep, port = text.rpartition(":")
    host = host if sep else "127.0.0.1"
    try:
        p = int(port)
    except ValueError:
        raise ValueError(f"--live takes PORT or HOST:PORT (got {text!r})") from None
    if not 0 <= p <= 65535 or not host:
        raise ValueError(f"--live takes PORT or HOST:PORT with a port in 0..65535 (got {text!r})")
    return host, p


def check_address(text: str) -> tuple[str, int]:
    """``--live`` checked before a run starts: parsed (:func:`parse_address`), its host resolved and its port free
    to listen on (bound and released at once). ValueError (one line naming it) if not."""
    host, port = parse_address(text)
    try:
        family, kind, proto, _, addr = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM,
                                                          flags=socket.AI_PASSIVE)[0]
    except (socket.gaierror, UnicodeError) as exc:
        why = exc.strerror if isinstance(exc, socket.gaierror) else "not a host name"
        raise ValueError(f"--live {text}: unknown host {host!r} ({why})") from None
    with socket.socket(family, kind, proto) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the server binds: a TIME_WAIT is no conflict
        try:
            s.bind(addr)
        except OSError as exc:
            raise ValueError(f"--live {text}: cannot listen on {host}:{port} ({exc.strerror or exc})") from None
    return host, port


class _Client:
    """One viewer: its subscriptions (channel id -> subscription id) and its outgoing queue, sent by its own
    thread."""

    def __init__(self, ws) -> None:
        self.ws, self.subs = ws, {}
        self.out: queue.Queue = queue.Queue(BACKLOG)
        self.sender = threading.Thread(target=self.send_all, name="live-view-client", daemon=True)

    def put(self, item) -> bool:
        """Queue ``item`` for sending; False if the queue is full (it is dropped)."""
        try:
            self.out.put_nowait(item)
        except queue.Full:
            return False
        return True

    def send_all(self) -> None:
        from websockets.exceptions import ConnectionClosed

        try:
            while (item := self.out.get()) is not _CLOSE:
                self.ws.send(item)
            self.ws.close(1000, "the run ended")
        except ConnectionClosed:
            pass


class LiveView:
    """A Foxglove WebSocket server with one channel per logged topic (``port`` 0: any free port). ``latched``:
    per topic, how many of its last messages a new subscriber is sent at once."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, name: str = "twinsync",
                 topics: Iterable[tuple[str, str, dict]] = (), latched: Mapping[str, int] = LATCHED) -> None:
        require_extra("websockets", "live", "the live view")
        from websockets.sync.server import serve

        self.name, self.latched = name, dict(latched)
        self._lock = threading.Lock()
        self._channels: dict[str, dict] = {}  # topic -> its advertisement
        self._kept: dict[int, deque] = {}  # channel id -> its last (log time ns, payload) (latched topics)
        self._clients: set[_Client] = set()
        self.dropped = 0  # messages not sent to slow viewers (their queue was full)
        self._session = str(time.time_ns())  # (a reconnecting viewer can tell a new server from this one)
        self.subscribed = threading.Event()  # set at the first subscription of any viewer
        self.server = serve(self._serve, host, port, subprotocols=list(SUBPROTOCOLS), compression=None)
        self.host, self.port = host, self.server.socket.getsockname()[1]
        threading.Thread(target=self.server.serve_forever, name="live-view", daemon=True).start()
        for topic, schema_name, schema in topics:  # (topic, schema name, JSON Schema): advertised from the start
            self._channel(topic, schema_name, schema)

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    @property
    def subscriptions(self) -> int:
        """The viewers' subscriptions, all told."""
        with self._lock:
            return sum(len(c.subs) for c in self._clients)

    def log(self, topic: str, schema_name: str, schema: dict, payload: bytes, log_time_ns: int) -> None:
        """Send one JSON message (its encoded bytes) on ``topic`` to every client subscribed to it."""
        with self._lock:
            ch = self._channels.get(topic) or self._channel(topic, schema_name, schema)
            cid = ch["id"]
            if cid in self._kept:
                self._kept[cid].append((int(log_time_ns), payload))
            for c in self._clients:
                if (sid := c.subs.get(cid)) is not None and not c.put(_frame(sid, log_time_ns, payload)):
                    self.dropped += 1

    def hold_start(self, wait_s: float) -> bool:
        """``--live-wait``: return once a viewer has subscribed to some channel (True), or after ``wait_s`` s
        (False); said in a line each. A signal ends the wait."""
        print(f"evaluator: the run starts once a viewer subscribes on {self.url} (up to {wait_s:g} s; Ctrl-C "
              "stops)", flush=True)
        if seen := self.subscribed.wait(wait_s):
            print("evaluator: a viewer subscribed: starting", flush=True)
        else:
            print(f"evaluator: no viewer after {wait_s:g} s: starting without one", flush=True)
        return seen

    def _channel(self, topic: str, schema_name: str, schema: dict) -> dict:
        """Advertise ``topic`` (to the clients there are and those to come); the caller holds the lock, or none
        can exist yet."""
        ch = self._channels[topic] = {"id": len(self._channels) + 1, "topic": topic, "encoding": "json",
                                      "schemaName": schema_name, "schema": json.dumps(schema),
                                      "schemaEncoding": "jsonschema"}
        if (n := self.latched.get(topic, 0)) > 0:
            self._kept[ch["id"]] = deque(maxlen=n)
        for c in self._clients:
            c.put(json.dumps({"op": "advertise", "channels": [ch]}))
        return ch

    def _serve(self, ws) -> None:
        """One connection: serverInfo and every channel, then the client's requests until it leaves."""
        from websockets.exceptions import ConnectionClosed

        client = _Client(ws)
        client.sender.start()
        with self._lock:
            client.put(json.dumps({"op": "serverInfo", "name": self.name, "capabilities": [],
                                   "metadata": {}, "sessionId": self._session}))
            client.put(json.dumps({"op": "advertise", "channels": list(self._channels.values())}))
            self._clients.add(client)
        try:
            for text in ws:
                self._request(client, text)
        except ConnectionClosed:
            pass
        finally:
            with self._lock:
                self._clients.discard(client)
            client.put(_CLOSE)
            client.sender.join(timeout=5)

    def _request(self, client: _Client, text: str | bytes) -> None:
        """A client's subscribe / unsubscribe (anything else: a status warning back, the connection kept)."""
        try:
            msg = json.loads(text) if isinstance(text, str) else {}
            op = msg.get("op")
            with self._lock:
                if op == "subscribe":
                    ids = {ch["id"] for ch in self._channels.values()}
                    for s in msg["subscriptions"]:
                        sid, cid = int(s["id"]), int(s["channelId"])
                        if cid in ids:
                            client.subs[cid] = sid
                            for t, payload in self._kept.get(cid, ()):  # a latched topic's last messages
                                client.put(_frame(sid, t, payload))
                            self.subscribed.set()
                    return
                if op == "unsubscribe":
                    gone = {int(i) for i in msg["subscriptionIds"]}
                    client.subs = {c: s for c, s in client.subs.items() if s not in gone}
                    return
        except (ValueError, KeyError, TypeError, AttributeError):
            op = "a malformed request"
        client.put(json.dumps({"op": "status", "level": 1, "message": f"twinsync: {op!s:.40} is not served here"}))

    def close(self) -> None:
        """Send each client what is queued for it (5 s at most), close it with 1000, and stop the server."""
        with self._lock:
            clients = list(self._clients)
        for c in clients:
            try:
                c.out.put(_CLOSE, timeout=5)
            except queue.Full:
                c.ws.close(1000, "the run ended")
        for c in clients:
            c.sender.join(timeout=5)
        self.server.shutdown()
        if self.dropped:
            print(f"evaluator: the live view dropped {self.dropped} messages for slow viewers (the log has them)",
                  flush=True)


def add_live_wait(p) -> None:
    """An evaluator's ``--live-wait S`` (:meth:`LiveView.hold_start`)."""
    p.add_argument("--live-wait", type=float, default=None, metavar="S",
                   help="--live: announce this service (so the run starts) only once a viewer has subscribed, or "
                        "after S s without one")


def _frame(sid: int, log_time_ns: int, payload: bytes) -> bytes:
    """A binary message-data frame: opcode 1, subscription id (u32), log time (u64 ns), payload."""
    return struct.pack("<BIQ", 1, sid, int(log_time_ns)) + payload


class Teed:
    """A run log that also serves what it writes live: :meth:`write_json` goes to the log, then to ``live``
    (:class:`LiveView`), then to ``after(topic, data, log_time_ns)`` if given; everything else is the log's."""

    def __init__(self, log, live: LiveView, after=None) -> None:
        self._log, self._live, self._after = log, live, after

    def write_json(self, topic: str, schema_name: str, schema: dict, data: bytes, log_time_ns: int,
                   publish_time_ns: int) -> None:
        self._log.write_json(topic, schema_name, schema, data, log_time_ns, publish_time_ns)
        self._live.log(topic, schema_name, schema, data, log_time_ns)
        if self._after is not None:
            self._after(topic, data, log_time_ns)

    def __getattr__(self, name: str):
        return getattr(self._log, name)

    def __enter__(self) -> Teed:
        self._log.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        self._log.__exit__(*exc)
