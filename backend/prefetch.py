"""Run an iterator a few items ahead in a thread of its own, so that its work overlaps the
consumer's.

An export reads and inflates stored chunks (SQLite, zlib and SHA-256 release the GIL) while it
formats the previous block (numpy releases it too): on two cores the two halves overlap instead
of adding up. The queue is bounded, so memory stays a few blocks whatever the session length;
an exception in the producer reaches the consumer at the item where it happened; closing the
consumer early (an aborted download) stops the producer and closes its iterator in its own
thread, which is the only thread that ever touches it (a database session is not shared).
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Iterator
from typing import Final, Generic, TypeVar

__all__ = ["prefetched"]

T = TypeVar("T")

_PUT_POLL_S: Final = 0.1
"""How often a producer blocked on a full queue checks whether the consumer has gone."""
ABANDON_AFTER_S: Final = 300.0
"""A consumer that takes nothing for this long has gone without closing (a download whose
generator was never closed): the producer stops and releases what it holds."""


class _Done:
    """The producer's last item: the iterator ended (``error`` None) or raised."""

    __slots__ = ("error",)

    def __init__(self, error: BaseException | None) -> None:
        self.error = error


class _Producer(Generic[T]):
    def __init__(self, make: Callable[[], Iterator[T]], depth: int) -> None:
        self.items: queue.Queue[T | _Done] = queue.Queue(maxsize=depth)
        self.stopped = threading.Event()
        self._make = make
        self.thread = threading.Thread(target=self._run, name="prefetch", daemon=True)

    def _run(self) -> None:
        done = _Done(None)
        try:
            items = self._make()
            try:
                for item in items:
                    if not self._put(item):
                        return
            finally:
                close = getattr(items, "close", None)
                if close is not None:
                    close()
        except BaseException as exc:
            done = _Done(exc)
        self._put(done)

    def _put(self, item: T | _Done) -> bool:
        waited = 0.0
        while not self.stopped.is_set() and waited < ABANDON_AFTER_S:
            try:
                self.items.put(item, timeout=_PUT_POLL_S)
            except queue.Full:
                waited += _PUT_POLL_S
                continue
            return True
        return False


def prefetched(make: Callable[[], Iterator[T]], *, depth: int = 2) -> Iterator[T]:
    """The items of ``make()``, produced up to ``depth`` ahead in a thread.

    ``make`` is called in that thread: everything the iterator touches (a database session)
    is used there only, until the iterator is exhausted, raised or the consumer closed this
    generator (then the producer is stopped and joined before this returns).
    """
    producer: _Producer[T] = _Producer(make, depth)
    producer.thread.start()
    try:
        while True:
            item = producer.items.get()
            if isinstance(item, _Done):
                if item.error is not None:
                    raise item.error
                return
            yield item
    finally:
        producer.stopped.set()
        producer.thread.join()
