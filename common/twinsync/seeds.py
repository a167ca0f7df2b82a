"""Named, independent random streams derived from one run seed.

Every random draw in twinsync comes from a generator made here and passed in, so the same seed gives the
same numbers, and adding a new stream does not shift the others.
"""

from __future__ import annotations

import zlib

import numpy as np


def rng_for(seed: int, stream: str) -> np.random.Generator:
    """Generator for ``stream`` (e.g. "plant", "link", "identify") of run ``seed``."""
    if seed < 0:
        raise ValueError(f"seed must be >= 0 (got {seed})")
    return np.random.default_rng(np.random.SeedSequence([int(seed), zlib.crc32(stream.encode())]))


__all__ = ["rng_for"]
