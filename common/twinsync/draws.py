"""Random draws of B instances, each from its own generator, read one column (one value of every instance) at a time.

Values are drawn ahead in chunks of ``width`` per instance, and the next chunk is drawn while this one is read,
ceil(B / width) instances a read, so that no single read pays for a whole chunk: at 400 plants a chunk of 1,000 samples
is 0.8 M normals, 10-20 ms at once, and the fleet plant's tick 1000 ran that late. Each generator still draws its
chunks whole and in order (``standard_normal(a)`` then ``standard_normal(b)`` is ``standard_normal(a + b)``, draw for
draw), so every instance's values are those of its scalar stream.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np


class ChunkedDraws:
    """``next()``: the next value of every instance, shape (B,). ``draw(generator, n)`` draws n values of one."""

    def __init__(self, rngs: Sequence[np.random.Generator], width: int,
                 draw: Callable[[np.random.Generator, int], np.ndarray]) -> None:
        if width < 1:
            raise ValueError(f"a chunk needs at least one value (got width {width})")
        self._rngs, self._width, self._draw = list(rngs), int(width), draw
        self.b = len(self._rngs)
        self._step = -(-self.b // self._width)  # instances of the next chunk drawn per read
        self._z = np.empty((self.b, 0))  # the chunk being read, column by column
        self._col = 0
        self._next: np.ndarray | None = None  # the chunk after it, drawn a few instances at a time
        self._filled = 0  # instances of the next chunk drawn so far

    def next(self) -> np.ndarray:
        if self._col >= self._z.shape[1]:
            self._fill(self.b)  # (the first chunk, or what the reads of this one did not fill)
            self._z, self._next, self._filled, self._col = self._next, None, 0, 0
        z = self._z[:, self._col]
        self._col += 1
        if self._filled < self.b:
            self._fill(self._filled + self._step)
        return z

    def _fill(self, upto: int) -> None:
        """Draw the next chunk of instances ``self._filled`` up to ``upto`` (excluded)."""
        if self._next is None:
            self._next = np.empty((self.b, self._width))
        upto = min(upto, self.b)
        for i in range(self._filled, upto):
            self._next[i] = self._draw(self._rngs[i], self._width)
        self._filled = max(self._filled, upto)


__all__ = ["ChunkedDraws"]
