"""The subscriber inbox (twinsync.transport.inbox): a bounded FIFO with queue.Queue's methods and exceptions."""

import queue
import threading

import pytest

from twinsync.services.runtime.shell import get, get_nowait
from twinsync.transport.inbox import Inbox


def test_it_is_a_bounded_fifo_with_the_queue_exceptions():
    q = Inbox(2)
    with pytest.raises(queue.Empty):
        q.get_nowait()
    with pytest.raises(queue.Empty):
        q.get(timeout=0.001)
    q.put(1)
    q.put_nowait(2)
    assert q.full() and q.qsize() == 2
    with pytest.raises(queue.Full):
        q.put_nowait(3)
    with pytest.raises(queue.Full):
        q.put(3, timeout=0.001)
    assert [q.get(), get_nowait(q)] == [1, 2] and q.empty()
    assert get(q, 0.001) is None and get_nowait(q) is None


def test_a_blocked_consumer_takes_every_item_of_two_producers_in_their_order():
    q = Inbox(16)  # small: the producers meet back-pressure
    n = 5000

    def produce(tag: str) -> None:
        for i in range(n):
            q.put((tag, i), timeout=10)

    threads = [threading.Thread(target=produce, args=(tag,)) for tag in "ab"]
    for t in threads:
        t.start()
    got: dict[str, list[int]] = {"a": [], "b": []}
    for _ in range(2 * n):
        tag, i = q.get(timeout=10)
        got[tag].append(i)
    for t in threads:
        t.join()
    assert got == {"a": list(range(n)), "b": list(range(n))} and q.empty()
