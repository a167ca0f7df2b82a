"""MCAP run logs: a crash-tolerant writer, a strict reader, and recovery of unfinished files.

Every topic is one MCAP channel with message encoding ``json`` and a ``jsonschema`` schema, which Foxglove
plots directly. ``log_time`` is when the evaluator recorded a message, ``publish_time`` when it was
published (both Unix ns). Run configuration, seed, model and versions go in MCAP metadata records.

Crash tolerance: the writer closes the current chunk and flushes the file once the chunk's oldest
message is ``chunk_period_s`` old (on the next write, or from a background timer while idle), so a
SIGKILL loses at most about ``chunk_period_s`` of messages (the OS keeps what was written; no fsync).
A file cut short has no summary or footer; :func:`read_log` refuses it and :func:`recover` rewrites
every message of its complete chunks into a valid, indexed file.
"""

from __future__ import annotations

import gc
import json
import os
import shutil
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import IO, Any

from mcap.reader import make_reader
from mcap.records import Channel, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

MAGIC = b"\x89MCAP0\r\n"
LIBRARY = f"twinsync/{LIBRARY_IDENTIFIER}"
"""Header ``library`` of files this module writes; :func:`read_log` requires ``twinsync`` in it."""

_COMPRESSIONS = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
_JSON = json.JSONEncoder(allow_nan=False, separators=(",", ":"), ensure_ascii=False)


class LogError(ValueError):
    """A run log that cannot be read (one-line message naming the file and the problem)."""


def _check_metadata(name: str, data: dict[str, str]) -> dict[str, str]:
    if not isinstance(name, str) or not name:
        raise ValueError(f"metadata name must be a non-empty str, got {name!r}")
    bad = [k for k, v in data.items() if not isinstance(k, str) or not isinstance(v, str)]
    if bad:
        raise ValueError(f"metadata {name!r}: keys and values must be str (bad: {', '.join(map(repr, bad))})")
    return dict(data)


class RunLogWriter:
    """Writes one run's MCAP log; use as a context manager or call :meth:`finish`.

    ``chunk_period_s`` (s): the current chunk is closed and the file flushed once its oldest message
    is that old, checked on every write and, if ``timer`` is True, by a daemon thread while idle.
    Thread-safe (one lock).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        metadata: dict[str, dict[str, str]] | None = None,
        chunk_period_s: float = 1.0,
        compression: str = "zstd",
        chunk_size: int = 4 * 1024 * 1024,
        timer: bool = True,
    ):
        if compression not in _COMPRESSIONS:
            known = ", ".join(_COMPRESSIONS)
            raise ValueError(f"unknown compression {compression!r} (expected one of {known})")
        if not chunk_period_s > 0:
            raise ValueError(f"chunk_period_s must be > 0, got {chunk_period_s}")
        self.path = os.fspath(path)
        self.chunk_period_s = float(chunk_period_s)
        self._lock = threading.Lock()
        self._file: IO[bytes] = open(self.path, "wb")  # closed in finish()
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=_COMPRESSIONS[compression])
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, tuple[int, str]] = {}  # topic -> (channel id, schema name)
        self._sequence: dict[int, int] = {}
        self._chunk_opened: float | None = None  # monotonic time of the open chunk's first message
        self._finished = False
        self.message_count = 0
        self._writer.start(profile="", library=LIBRARY)
        for name, data in (metadata or {}).items():
            self._writer.add_metadata(name, _check_metadata(name, data))
        self._file.flush()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        if timer:
            self._thread = threading.Thread(target=self._run_timer, name="mcap-chunk-timer", daemon=True)
            self._thread.start()

    def __enter__(self) -> RunLogWriter:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.finish()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """Write one MCAP metadata record (string keys and values) and flush it to the file."""
        data = _check_metadata(name, data)
        with self._lock:
            self._check_open()
            self._writer.add_metadata(name, data)
            self._file.flush()

    def write(
        self,
        topic: str,
        schema_name: str,
        schema: dict[str, Any],
        obj: dict[str, Any],
        log_time_ns: int,
        publish_time_ns: int,
    ) -> None:
        """Log ``obj`` as JSON on ``topic``; the schema and channel are registered on first use."""
        data = _JSON.encode(obj).encode("utf-8")
        self.write_json(topic, schema_name, schema, data, log_time_ns, publish_time_ns)

    def write_json(
        self,
        topic: str,
        schema_name: str,
        schema: dict[str, Any],
        data: bytes,
        log_time_ns: int,
        publish_time_ns: int,
    ) -> None:
        """Log already-encoded JSON bytes (e.g. a wire payload as received) on ``topic``."""
        with self._lock:
            self._check_open()
            chan = self._channels.get(topic)
            if chan is None:
                chan = self._register(topic, schema_name, schema)
            elif chan[1] != schema_name:
                raise ValueError(f"topic {topic!r} is logged with schema {chan[1]!r}, not {schema_name!r}")
            cid = chan[0]
            seq = self._sequence[cid]
            self._sequence[cid] = seq + 1
            self._writer.add_message(cid, log_time_ns, data, publish_time_ns, sequence=seq)
            self.message_count += 1
            now = time.monotonic()
            if self._chunk_opened is None:
                self._chunk_opened = now
            elif now - self._chunk_opened >= self.chunk_period_s:
                self._close_chunk()

    def tick(self) -> None:
        """Close the open chunk if its oldest message is ``chunk_period_s`` old (call while idle)."""
        with self._lock:
            if self._finished or self._chunk_opened is None:
                return
            if time.monotonic() - self._chunk_opened >= self.chunk_period_s:
                self._close_chunk()

    def flush(self) -> None:
        """Close the open chunk now and flush the file."""
        with self._lock:
            self._check_open()
            self._close_chunk()

    def finish(self) -> None:
        """Write the summary and footer and close the file; idempotent."""
        with self._lock:
            if self._finished:
                return
            self._finished = True
            self._stop.set()
            try:
                self._writer.finish()
            finally:
                self._file.close()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)

    @property
    def finished(self) -> bool:
        """True once :meth:`finish` ran."""
        return self._finished

    def _check_open(self) -> None:
        if self._finished:
            raise ValueError(f"run log {self.path} is already finished")

    def _register(self, topic: str, schema_name: str, schema: dict[str, Any]) -> tuple[int, str]:
        sid = self._schemas.get(schema_name)
        if sid is None:
            sid = self._writer.register_schema(schema_name, "jsonschema", json.dumps(schema).encode("utf-8"))
            self._schemas[schema_name] = sid
        cid = self._writer.register_channel(topic, "json", sid)
        self._channels[topic] = (cid, schema_name)
        self._sequence[cid] = 0
        return cid, schema_name

    def _close_chunk(self) -> None:
        # Writer.flush() (mcap 1.6) finalizes the open chunk if it has messages and flushes the stream;
        # older mcap releases only have the private __finalize_chunk.
        flush = getattr(self._writer, "flush", None)
        if flush is not None:
            flush()
        else:
            self._writer._Writer__finalize_chunk()  # type: ignore[attr-defined]
            self._file.flush()
        self._chunk_opened = None

    def _run_timer(self) -> None:
        period = self.chunk_period_s
        while not self._stop.wait(min(period / 4, 0.25)):
            self.tick()


@dataclass
class RunLog:
    """A finished run log read into memory."""

    path: str
    metadata: dict[str, dict[str, str]]
    schemas: dict[str, str]  # topic -> schema name
    library: str
    _messages: dict[str, list[tuple[int, int, dict[str, Any]]]] = field(repr=False)

    @property
    def topics(self) -> list[str]:
        """Topics with a channel in the file (possibly without messages), sorted."""
        return sorted(self.schemas)

    @property
    def counts(self) -> dict[str, int]:
        """Messages per topic."""
        return {t: len(self._messages.get(t, ())) for t in self.topics}

    def messages(self, topic: str) -> list[tuple[int, int, dict[str, Any]]]:
        """``(log_time_ns, publish_time_ns, obj)`` of ``topic`` in file order; KeyError if no such topic."""
        if topic not in self.schemas:
            raise KeyError(f"no topic {topic!r} in {self.path} (topics: {', '.join(self.topics) or 'none'})")
        return self._messages.get(topic, [])


def _check_file(path: str) -> tuple[int, bool]:
    """(size, finished) of an MCAP file; LogError if missing, empty or not MCAP."""
    if not os.path.exists(path):
        raise LogError(f"{path} does not exist")
    if not os.path.isfile(path):
        raise LogError(f"{path} is not a file")
    size = os.path.getsize(path)
    if size == 0:
        raise LogError(f"{path} is empty (0 bytes)")
    with open(path, "rb") as f:
        head = f.read(len(MAGIC))
        if head != MAGIC:
            raise LogError(f"{path} is not an MCAP file (bad magic {head[:8]!r})")
        finished = False
        if size >= 2 * len(MAGIC):
            f.seek(-len(MAGIC), os.SEEK_END)
            finished = f.read(len(MAGIC)) == MAGIC
    return size, finished


def _cut_short(path: str) -> LogError:
    return LogError(f"{path} is cut short (unfinished MCAP); run `twinsync recover` on it")


def read_log(path: str | os.PathLike[str], required_topics: Iterable[str] | None = None) -> RunLog:
    """Read a finished twinsync MCAP log. LogError (one line) if it is missing, empty, not MCAP, cut
    short, not written by twinsync, or lacks any of ``required_topics``."""
    path = os.fspath(path)
    _, finished = _check_file(path)
    if not finished:
        raise _cut_short(path)
    messages: dict[str, list[tuple[int, int, dict[str, Any]]]] = {}
    topics: dict[str, str] = {}
    metadata: dict[str, dict[str, str]] = {}
    gc_was_on = gc.isenabled()
    gc.disable()  # hundreds of thousands of small dicts, none cyclic: the collector only costs time here
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            library = reader.get_header().library
            if "twinsync" not in library:
                raise LogError(f"{path} is not a twinsync run log (written by {library or 'unknown'!r})")
            summary = reader.get_summary()
            if summary is None:
                raise _cut_short(path)
            for ch in summary.channels.values():
                sch = summary.schemas.get(ch.schema_id)
                topics[ch.topic] = sch.name if sch is not None else ""
            loads = json.loads
            for _schema, channel, message in reader.iter_messages(log_time_order=False):
                lst = messages.get(channel.topic)
                if lst is None:
                    lst = messages[channel.topic] = []
                try:
                    obj = loads(message.data)
                except ValueError:
                    raise LogError(
                        f"{path}: message {len(lst)} on topic {channel.topic!r} is not JSON"
                    ) from None
                lst.append((message.log_time, message.publish_time, obj))
            for md in reader.iter_metadata():
                metadata[md.name] = dict(md.metadata)
    except LogError:
        raise
    except Exception as e:  # mcap raises McapError, struct.error, zstd errors, ... on a damaged file
        raise LogError(f"{path} is damaged ({type(e).__name__}: {e}); try `twinsync recover` on it") from None
    finally:
        if gc_was_on:
            gc.enable()
    if required_topics is not None:
        missing = sorted(set(required_topics) - set(topics))
        if missing:
            raise LogError(f"{path} is not a complete twinsync run log: missing topics {', '.join(missing)}")
    return RunLog(path, metadata, topics, library, messages)


@dataclass(frozen=True)
class RecoverReport:
    """Outcome of :func:`recover`: messages written to dst, what was lost, whether src was intact."""

    recovered: int
    lost_hint: str
    intact: bool


def recover(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> RecoverReport:
    """Rewrite every message of the complete chunks of an unfinished MCAP ``src`` (with schemas,
    channels and metadata) into a valid, indexed ``dst``. An intact ``src`` is copied byte for byte."""
    src, dst = os.fspath(src), os.fspath(dst)
    size, finished = _check_file(src)
    if os.path.exists(dst) and os.path.samefile(src, dst):
        raise ValueError(f"recover: destination {dst} is the source file")
    if finished:
        try:
            with open(src, "rb") as f:
                summary = make_reader(f).get_summary()
            intact = summary is not None
        except Exception:
            intact = False
        if intact:
            shutil.copyfile(src, dst)
            stats = summary.statistics if summary is not None else None
            return RecoverReport(stats.message_count if stats else 0, "nothing lost (file was intact)", True)

    try:
        return _recover_stream(src, dst, size)
    except BaseException:
        if os.path.exists(dst):
            os.remove(dst)  # no half-written output
        raise


def _recover_stream(src: str, dst: str, size: int) -> RecoverReport:
    recovered = 0
    good_end = 0
    cut: BaseException | None = None
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    with open(src, "rb") as f, open(dst, "wb") as out:
        writer: Writer | None = None
        records = StreamReader(f, validate_crcs=True).records
        try:
            for rec in records:
                if isinstance(rec, Header):
                    writer = Writer(out, compression=CompressionType.ZSTD)
                    lib = rec.library if "recovered" in rec.library else f"{rec.library}; recovered"
                    writer.start(profile=rec.profile, library=lib)
                    continue
                if writer is None:
                    raise LogError(f"{src} has no MCAP header record")
                if isinstance(rec, Schema):
                    if rec.id not in schema_ids:
                        schema_ids[rec.id] = writer.register_schema(rec.name, rec.encoding, rec.data)
                elif isinstance(rec, Channel):
                    if rec.id not in channel_ids:
                        sid = schema_ids.get(rec.schema_id, 0)
                        channel_ids[rec.id] = writer.register_channel(
                            rec.topic, rec.message_encoding, sid, dict(rec.metadata)
                        )
                elif isinstance(rec, Message):
                    cid = channel_ids.get(rec.channel_id)
                    if cid is None:
                        raise LogError(f"{src}: message on unknown channel {rec.channel_id}")
                    writer.add_message(cid, rec.log_time, rec.data, rec.publish_time, rec.sequence)
                    recovered += 1
                elif isinstance(rec, Metadata):
                    writer.add_metadata(rec.name, dict(rec.metadata))
                good_end = f.tell()
        except LogError:
            raise
        except Exception as e:  # the cut: EndOfFile, struct.error, CRC or zstd errors in a partial chunk
            cut = e
        if writer is None:
            raise LogError(f"{src} has no readable MCAP header")
        writer.finish()
    if cut is None:
        hint = "no data lost, but the file had no valid summary/footer (rewritten)"
    else:
        hint = (
            f"cut at byte {good_end} of {size}: the last {size - good_end} bytes "
            f"(the unfinished chunk, about the last chunk period of messages) are lost"
        )
    return RecoverReport(recovered, hint, False)


__all__ = ["LIBRARY", "LogError", "RecoverReport", "RunLog", "RunLogWriter", "read_log", "recover"]
