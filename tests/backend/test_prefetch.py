"""``backend.prefetch.prefetched``: the same items in the same order, read ahead boundedly in
one thread of its own, errors raised where they happened, and an early close stops and closes
the producer in its thread."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import pytest

from backend.prefetch import prefetched


def test_items_arrive_in_order_and_the_producer_runs_in_its_own_thread() -> None:
    threads: set[int] = set()

    def numbers() -> Iterator[int]:
        for i in range(1000):
            threads.add(threading.get_ident())
            yield i

    assert list(prefetched(numbers, depth=3)) == list(range(1000))
    assert threads and threading.get_ident() not in threads
    assert len(threads) == 1


def test_the_producer_stays_at_most_depth_items_ahead() -> None:
    produced: list[int] = []

    def numbers() -> Iterator[int]:
        for i in range(100):
            produced.append(i)
            yield i

    items = prefetched(numbers, depth=2)
    assert next(items) == 0
    time.sleep(0.5)  # give the producer time to run ahead as far as it may
    # Item 0 taken, 1 and 2 queued, 3 made and waiting to be queued: never more.
    assert len(produced) <= 4
    items.close()


def test_an_error_is_raised_after_the_items_before_it() -> None:
    def failing() -> Iterator[int]:
        yield 1
        yield 2
        raise OSError("disk gone")

    got: list[int] = []
    with pytest.raises(OSError, match="disk gone"):
        for item in prefetched(failing):
            got.append(item)
    assert got == [1, 2]


def test_closing_early_stops_the_producer_and_closes_its_iterator_in_its_thread() -> None:
    closed_in: list[int] = []

    def endless() -> Iterator[int]:
        try:
            i = 0
            while True:
                yield i
                i += 1
        finally:
            closed_in.append(threading.get_ident())

    before = threading.active_count()
    items = prefetched(endless, depth=2)
    assert [next(items) for _ in range(5)] == [0, 1, 2, 3, 4]
    items.close()
    assert len(closed_in) == 1 and closed_in[0] != threading.get_ident()
    assert threading.active_count() == before
