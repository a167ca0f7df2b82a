"""The run, live, in the Foxglove app: the evaluator serves every channel it logs through the foxglove-sdk
WebSocket server, with the same topics, JSON messages and JSON Schemas as its MCAP file (so one layout,
``deploy/foxglove/twinsync.json``, serves both). Foxglove: *Open connection* -> *Foxglove WebSocket* ->
``ws://HOST:PORT``.

Every channel of the run log is declared when the server starts, so a client that connects before the run
starts sees it whole; one that connects late sees it from then on (the MCAP file has it all). Log times are
the MCAP file's (lockstep: the sample grid), so the plots read alike.
"""

from __future__ import annotations

import json
from collections.abc import Iterable

from twinsync.errors import require_extra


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


class LiveView:
    """A foxglove-sdk WebSocket server with one channel per logged topic (``port`` 0: any free port)."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, name: str = "twinsync",
                 topics: Iterable[tuple[str, str, dict]] = ()) -> None:
        require_extra("foxglove", "live", "the live view")
        import foxglove

        self._fx = foxglove
        self.context = foxglove.Context()
        self.server = foxglove.start_server(name=name, host=host, port=port, context=self.context)
        self.host, self.port = host, self.server.port
        self._channels: dict[str, object] = {}
        for topic, schema_name, schema in topics:  # (topic, schema name, JSON Schema): advertised from the start
            self._channel(topic, schema_name, schema)

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def log(self, topic: str, schema_name: str, schema: dict, payload: bytes, log_time_ns: int) -> None:
        """Send one JSON message (its encoded bytes) on ``topic`` to every client subscribed to it."""
        ch = self._channels.get(topic) or self._channel(topic, schema_name, schema)
        ch.log(payload, log_time=int(log_time_ns))

    def _channel(self, topic: str, schema_name: str, schema: dict):
        fx = self._fx
        ch = self._channels[topic] = fx.Channel(
            topic, schema=fx.Schema(name=schema_name, encoding="jsonschema", data=json.dumps(schema).encode()),
            message_encoding="json", context=self.context)
        return ch

    def close(self) -> None:
        for ch in self._channels.values():
            ch.close()
        self.server.stop()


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
