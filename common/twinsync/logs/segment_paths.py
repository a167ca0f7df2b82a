"""Where a run log and its segments go (``runs/<time>-<arch>-<clock>-seed<seed>-<run id>.mcap``, ``x.seg1.mcap``...):
paths only, no log reading, so that ``twinsync up`` and the evaluator check and pick them without
:mod:`twinsync.logs.segments`' imports (numpy, MCAP)."""

from __future__ import annotations

import re
import time
from pathlib import Path

_SEGMENT = re.compile(r"^(?P<stem>.+)\.seg(?P<i>[1-9]\d*)$")


def default_log(arch: str, clock: str, seed: int, run_id: str, folder: Path = Path("runs")) -> Path:
    """A run's default log: ``<folder>/<local time to the second>-<arch>-<clock>-seed<seed>-<run id>.mcap`` (the run
    id makes it the run's own: two runs started in the same second never share it)."""
    return folder / f"{time.strftime('%Y%m%d-%H%M%S')}-{arch}-{clock}-seed{seed}-{run_id}.mcap"


def default_fleet_log(n: int, arch: str, clock: str, run_id: str, folder: Path = Path("runs")) -> Path:
    """A fleet run's default log: ``<folder>/<local time to the second>-fleet<N>-<arch>-<clock>-<run id>.mcap``."""
    return folder / f"{time.strftime('%Y%m%d-%H%M%S')}-fleet{n}-{arch}-{clock}-{run_id}.mcap"


def is_segment(path: str | Path) -> bool:
    """``path`` names a later segment (``x.seg<i>.mcap``, i >= 1)."""
    return _SEGMENT.match(Path(path).stem) is not None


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
    if is_segment(path):
        return [path]
    out = [path]
    while (seg := segment_path(path, len(out))).exists():
        out.append(seg)
    return out


__all__ = ["default_fleet_log", "default_log", "is_segment", "next_segment", "segment_path", "segments_of"]
