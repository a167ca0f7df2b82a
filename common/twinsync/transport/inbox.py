"""A bounded subscriber queue cheaper than ``queue.Queue`` for one consumer: a ``collections.deque`` (its append and
popleft are atomic) and one ``threading.Event`` that a producer sets only when it is clear (the consumer clears it
before it waits, then looks again). ``queue.Queue`` takes a lock and notifies a Condition on every put and get
(~10 µs a message between a Zenoh callback and the main thread, and a futex hand-off each); here a put is an
append and, once per burst, a set. The same methods and exceptions as ``queue.Queue`` (``put``/``put_nowait``
raise ``queue.Full``, ``get``/``get_nowait`` raise ``queue.Empty``), so the runtime's helpers take either.
"""

from __future__ import annotations

import queue
import threading
import time
from collections import deque
from typing import Any


class Inbox:
    """A bounded FIFO for many producers and one consumer. ``maxsize`` bounds it (concurrent producers may
    overshoot it by one item each: the check and the append are two steps)."""

    def __init__(self, maxsize: int = 0) -> None:
        self.maxsize = maxsize
        self._items: deque = deque()
        self._ready = threading.Event()
        self._room = threading.Event()  # set by a take while a producer waits for room
        self._blocked = False  # a producer waits (or waited) for room

    def qsize(self) -> int:
        return len(self._items)

    def empty(self) -> bool:
        return not self._items

    def full(self) -> bool:
        return 0 < self.maxsize <= len(self._items)

    def put(self, item: Any, block: bool = True, timeout: float | None = None) -> None:
        """Append ``item``; when full, wait for room up to ``timeout`` s (None: for ever), then ``queue.Full``."""
        if 0 < self.maxsize <= len(self._items):
            if not block:
                raise queue.Full
            end = None if timeout is None else time.monotonic() + timeout
            while True:
                self._blocked = True  # (the consumer's next take sets room)
                self._room.clear()
                if not 0 < self.maxsize <= len(self._items):
                    break
                left = None if end is None else end - time.monotonic()
                if left is not None and left <= 0:
                    raise queue.Full
                self._room.wait(left)
        self._items.append(item)
        if not self._ready.is_set():  # (once per burst: the consumer clears it only when it found nothing)
            self._ready.set()

    def put_nowait(self, item: Any) -> None:
        self.put(item, block=False)

    def get(self, block: bool = True, timeout: float | None = None) -> Any:
        """The oldest item; when empty, wait up to ``timeout`` s (None: for ever), then ``queue.Empty``."""
        items, ready = self._items, self._ready
        if items:
            return self._took(items.popleft())
        if not block:
            raise queue.Empty
        end = None if timeout is None else time.monotonic() + timeout
        while True:
            ready.clear()
            if items:  # (an item put between the failed pop and the clear: its set came before the clear)
                return self._took(items.popleft())
            left = None if end is None else end - time.monotonic()
            if left is not None and left <= 0:
                raise queue.Empty
            ready.wait(left)
            if items:
                return self._took(items.popleft())

    def get_nowait(self) -> Any:
        try:
            item = self._items.popleft()
        except IndexError:
            raise queue.Empty from None
        return self._took(item) if self._blocked else item

    def _took(self, item: Any) -> Any:
        """``item``, taken: a producer waiting for room is woken."""
        if self._blocked:
            self._blocked = False
            self._room.set()
        return item


__all__ = ["Inbox"]
