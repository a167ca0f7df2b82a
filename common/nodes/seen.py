"""Which sample indices a node has taken, in bounded memory (n bits for a run of n samples)."""

from __future__ import annotations


class SeenIndices:
    """Set of non-negative sample indices seen: a bitmap for the dense run of indices (n/8 bytes), a set for
    outliers far beyond it (so one absurd index cannot allocate gigabytes)."""

    SLACK = 1 << 20  # indices up to this far beyond the bitmap grow it

    def __init__(self) -> None:
        self._bits = bytearray()
        self._far: set[int] = set()

    def add(self, k: int) -> bool:
        """Add k; False if it was already there."""
        byte, bit = divmod(k, 8)
        if k < 0 or byte >= len(self._bits) + self.SLACK // 8:
            if k in self._far:
                return False
            self._far.add(k)
            return True
        if byte >= len(self._bits):
            self._bits.extend(bytes(max(byte + 1 - len(self._bits), len(self._bits))))
        mask = 1 << bit
        if self._bits[byte] & mask or k in self._far:
            return False
        self._bits[byte] |= mask
        return True

    def __contains__(self, k: int) -> bool:
        byte, bit = divmod(k, 8)
        if 0 <= byte < len(self._bits) and self._bits[byte] & (1 << bit):
            return True
        return k in self._far
