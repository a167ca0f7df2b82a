"""Recover a run log cut short (crash, SIGKILL, full disk) into a valid, indexed MCAP file.

Every message of the log's complete chunks is rewritten with its schemas, channels and metadata; the
unfinished last chunk (about the last chunk period of messages) is lost. Prints how many messages were
recovered per topic, the time span they cover, and what was lost. An intact log is copied unchanged.
"""

from __future__ import annotations

import argparse
import struct
from dataclasses import dataclass
from pathlib import Path

from twinsync.logs.mcap_log import MAGIC, LogError, RunLog, read_log, recover
from twinsync.logs.run_log import ERROR_TOPIC, TOPICS, RunMeta
from twinsync.services.cli import args as ca
from twinsync.wire.messages import CloudFrame, LinkEvent, TruthSample, TwinSample, UplinkSample

_OP_HEADER, _OP_FOOTER, _OP_CHUNK = 0x01, 0x02, 0x06
#: topics with one message per sample in a lockstep (or in-process) run; in real time /cloud is per packet
_PER_SAMPLE = [TOPICS[c] for c in (UplinkSample, TruthSample, LinkEvent, TwinSample)] + [ERROR_TOPIC]
_LOCKSTEP_CLOCKS = ("lockstep", "in-process")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("input", type=Path, metavar="IN.mcap", help="the run log to recover")
    p.add_argument("-o", "--output", type=Path, required=True, metavar="OUT.mcap",
                   help="the recovered log to write (never an existing file, nor the input)")
    p.add_argument("--force", action="store_true", help="replace OUT.mcap if it exists")
    p.add_argument("--json", action="store_true", help="print the outcome as one JSON object")


def _header_library(path: Path) -> str | None:
    """The ``library`` string of the MCAP header record, None if the file ends before it is complete."""
    with open(path, "rb") as f:
        if f.read(len(MAGIC)) != MAGIC:
            return None
        head = f.read(9)
        if len(head) < 9 or head[0] != _OP_HEADER:
            return None
        (length,) = struct.unpack_from("<Q", head, 1)
        body = f.read(min(length, 1 << 20))
    try:
        (plen,) = struct.unpack_from("<I", body, 0)
        (llen,) = struct.unpack_from("<I", body, 4 + plen)
        lib = body[8 + plen:8 + plen + llen]
    except struct.error:
        return None
    if len(lib) < llen:
        return None
    return lib.decode("utf-8", "replace")


@dataclass(frozen=True)
class _Cut:
    """The record that the file ends inside (top-level walk by record lengths)."""

    offset: int  # where the cut record starts
    present: int  # bytes of it in the file
    length: int | None  # its full length (None if even the length field is cut)
    chunk_log_time_ns: tuple[int, int] | None  # message time range of a cut chunk, from its header


def _find_cut(path: Path, size: int) -> _Cut | None:
    """Walk the top-level records; the one running past the end of the file, None if none does."""
    with open(path, "rb") as f:
        off = len(MAGIC)
        while off < size:
            f.seek(off)
            head = f.read(9)
            if len(head) < 9:
                return _Cut(off, len(head), None, None)
            op, length = head[0], struct.unpack_from("<Q", head, 1)[0]
            end = off + 9 + length
            if end > size:
                span = None
                if op == _OP_CHUNK:
                    times = f.read(16)
                    if len(times) == 16:
                        span = struct.unpack("<QQ", times)
                return _Cut(off, size - off, 9 + length, span)
            if op == _OP_FOOTER:
                return None
            off = end
    return None


def _span(log: RunLog) -> tuple[int, int] | None:
    times = [m[0] for t in log.topics for m in log.messages(t)]
    return (min(times), max(times)) if times else None


def _last_k(log: RunLog) -> dict[str, int]:
    out = {}
    for topic in log.topics:
        ks = [o["k"] for _, _, o in log.messages(topic) if isinstance(o, dict) and type(o.get("k")) is int]
        if ks:
            out[topic] = max(ks)
    return out


def _expected_samples(log: RunLog) -> int | None:
    """Samples the run was to have: ``n`` in the body of its /control start message (as the plant sends it)."""
    if "/control" not in log.topics:
        return None
    for _, _, o in log.messages("/control"):
        body = o.get("body") if isinstance(o, dict) else None
        if o.get("kind") == "start" and isinstance(body, dict) and type(body.get("n")) is int:
            return body["n"]
    return None


def _lost_per_topic(log: RunLog) -> dict[str, int] | None:
    n = _expected_samples(log)
    if n is None:
        return None
    try:
        clock = RunMeta.from_record(log.metadata.get("run", {})).clock
    except LogError:
        clock = ""
    topics = _PER_SAMPLE + ([TOPICS[CloudFrame]] if clock in _LOCKSTEP_CLOCKS else [])
    counts = log.counts
    return {t: max(0, n - counts.get(t, 0)) for t in topics}


def _ended(log: RunLog) -> bool:
    if "/control" not in log.topics:
        return False
    return any(isinstance(o, dict) and o.get("kind") in ("end", "done") for _, _, o in log.messages("/control"))


def run(args: argparse.Namespace) -> int:
    from twinsync.services.cli.run_args import output_file

    src, dst = args.input, args.output
    try:
        real = output_file(dst, "output", force=args.force, inputs=(src,), make_folder=False)  # (named as given)
    except ValueError as exc:
        raise ca.UsageError(str(exc)) from None
    try:
        lib = _header_library(src) if src.is_file() and src.stat().st_size >= len(MAGIC) else ""
    except OSError as exc:
        raise ca.UsageError(f"cannot read {src} ({exc.strerror or exc})") from None
    if lib and "twinsync" not in lib:  # a foreign MCAP file: recovery would make a log no command reads
        raise ca.UsageError(f"{src} is not a twinsync run log (written by {lib!r})")
    cut = None
    try:
        size = src.stat().st_size if src.is_file() else 0
        rep = recover(src, real)
        if not rep.intact:
            cut = _find_cut(src, size)
        log = read_log(real)
    except LogError as exc:
        raise ca.UsageError(str(exc)) from None
    except ValueError as exc:  # destination is the source
        raise ca.UsageError(str(exc)) from None
    except OSError as exc:
        raise ca.UsageError(f"cannot write {dst} ({exc.strerror or exc})") from None

    counts = log.counts
    span = _span(log)
    out: dict = {
        "input": str(src),
        "output": str(dst),
        "intact": rep.intact,
        "recovered": sum(counts.values()),
        "topics": counts,
        "last_k": _last_k(log),
        "log_time_ns": list(span) if span else None,
        "span_s": (span[1] - span[0]) / 1e9 if span else 0.0,
        "run_ended": _ended(log),
        "lost": {
            "bytes": 0 if rep.intact else (cut.present if cut else None),
            "note": rep.lost_hint,
            "chunk_log_time_ns": list(cut.chunk_log_time_ns) if cut and cut.chunk_log_time_ns else None,
            "samples_per_topic": None if rep.intact else _lost_per_topic(log),
        },
    }
    if args.json:
        ca.print_json(out)
        return 0
    _print(out)
    return 0


def _print(out: dict) -> None:
    src, dst = out["input"], out["output"]
    if out["intact"]:
        print(f"{src} is intact (finished, indexed): nothing to recover; copied unchanged to {dst} "
              f"({out['recovered']} messages)")
    else:
        print(f"recovered {out['recovered']} messages from {src} into {dst}")
    for topic, n in out["topics"].items():
        last = out["last_k"].get(topic)
        print(f"  {topic:<14} {n:>8} messages" + (f" (samples up to k = {last})" if last is not None else ""))
    if out["log_time_ns"]:
        print(f"  time span recovered: {out['span_s']:.3f} s of log time "
              f"({out['log_time_ns'][0]} .. {out['log_time_ns'][1]} ns)")
    else:
        print("  no message recovered (the file ends before its first complete chunk)")
    if out["intact"]:
        return
    lost = out["lost"]
    print(f"lost: {lost['note']}")
    if lost["chunk_log_time_ns"]:
        a, b = lost["chunk_log_time_ns"]
        print(f"  the unfinished chunk held messages logged from {a} to {b} ns ({(b - a) / 1e9:.3f} s)")
    per = lost["samples_per_topic"]
    if per:
        print("  per topic, against the samples the run announced at start: "
              + ", ".join(f"{t} {n}" for t, n in per.items()))
    if not out["run_ended"]:
        print("  the run's end control message is not in the recovered part (the run did not finish, or its end "
              "was in the lost part)")


__all__ = ["add_arguments", "run"]
