"""Where a run log's segments go (``x.mcap``, ``x.seg1.mcap``...): paths only, no log reading, so that
``twinsync up`` and the evaluator check and pick them without :mod:`twinsync.logs.segments`' imports (numpy, MCAP)."""

from __future__ import annotations

import re
from pathlib import Path

_SEGMENT = re.compile(r"^(?P<stem>.+)\.seg(?P<i>[1-9]\d*)$")


def segment_path(path: str | Path, i: int) -> Path:
    """Segment ``i`` of the log ``path`` (0: the log itself): ``x.mcap`` -> ``x.seg<i>.mcap``."""
    path = Path(path)
    return path if i == 0 else path.with_name(f"{path.stem}.seg{i}{path.suffix}")


def next_segment(path: str | Path) -> Path:
    """Where an evaluator given ``path`` writes: the log itself if it does not exist, else the first free
    segment (never an existing file)."""
    i = 0
    while segment_path(path, i).exists():
        i += 1
    return segment_path(path, i)


def segments_of(path: str | Path) -> list[Path]:
    """The log and its existing segments, in order (just ``[path]`` for a path that names a segment itself)."""
    path = Path(path)
    if _SEGMENT.match(path.stem):
        return [path]
    out = [path]
    while (seg := segment_path(path, len(out))).exists():
        out.append(seg)
    return out


__all__ = ["next_segment", "segment_path", "segments_of"]
