"""Lock-free shared-memory primitives between the loop process and its companion.

``SpscRing`` is a single-producer/single-consumer ring of byte messages over
``multiprocessing.shared_memory``: the producer owns ``head`` (bytes ever written), the
consumer owns ``tail`` (bytes ever read); each side only ever writes its own counter, so
neither takes a lock and neither waits. A message is a 4-byte little-endian length and its
bytes, copied in two parts when it runs over the end of the data area. The producer writes the
message first and publishes it by storing ``head`` after it; the consumer reads only below the
``head`` it loaded, and frees the space by storing ``tail`` after it has copied the message out,
so a message is never read while it is being written (no torn reads) nor overwritten before it
was read. A push that does not fit is refused and counted (``full_count``), never waited for.

``SharedCounters`` is a handful of 64-bit counters, each written by one side only (heartbeats,
the e-stop count), for signals that must never queue behind anything.

The counters are aligned 8-byte words written and read whole (``memoryview.cast("Q")``), which
x86-64 and AArch64 store and load atomically; CPython performs the data copy before the
counter store in program order, and x86-64 keeps stores in order (on a weakly ordered CPU a
fence would be needed before publishing; this project runs on x86-64).
"""

from __future__ import annotations

import contextlib
import struct
from multiprocessing import shared_memory
from typing import Final

_HEAD: Final = 0
_TAIL: Final = 1
_FULL: Final = 2
_PUSHED: Final = 3
_CAPACITY: Final = 4
_HEADER_WORDS: Final = 8
_HEADER_BYTES: Final = _HEADER_WORDS * 8
_LEN: Final = struct.Struct("<I")
_MIN_CAPACITY: Final = 16


def _attach(name: str) -> shared_memory.SharedMemory:
    # Python < 3.13 registers an attached segment with the resource tracker (no
    # ``track=False``). The other side is a process the creator started through
    # ``multiprocessing``, which shares the creator's tracker: the registration is the one the
    # creator made, and the creator's ``unlink`` ends it (unregistering here would end it early).
    return shared_memory.SharedMemory(name=name)


class RingError(ValueError):
    """A ring that cannot be made or attached, or a message that can never fit."""


class SpscRing:
    """One direction of byte messages in shared memory (see the module text).

    Use ``SpscRing.create(capacity_bytes)`` on one side and ``SpscRing.attach(name)`` on the
    other; exactly one process pushes and exactly one pops.
    """

    def __init__(self, shm: shared_memory.SharedMemory, *, owner: bool) -> None:
        self._shm = shm
        self._owner = owner
        buf = shm.buf
        assert buf is not None
        self._words = buf[:_HEADER_BYTES].cast("Q")
        self.capacity = int(self._words[_CAPACITY])
        if self.capacity < _MIN_CAPACITY or _HEADER_BYTES + self.capacity > len(buf):
            raise RingError(f"shared memory {shm.name!r} is not a ring")
        self._data = buf[_HEADER_BYTES : _HEADER_BYTES + self.capacity]
        self._len_buf = bytearray(_LEN.size)
        self._closed = False

    def __del__(self) -> None:
        with contextlib.suppress(Exception):
            self.close()

    @classmethod
    def create(cls, capacity_bytes: int, name: str | None = None) -> SpscRing:
        """A new ring with ``capacity_bytes`` of data area (messages plus 4 bytes each)."""
        if capacity_bytes < _MIN_CAPACITY:
            raise RingError(f"capacity_bytes must be >= {_MIN_CAPACITY}, got {capacity_bytes}")
        shm = shared_memory.SharedMemory(name=name, create=True,
                                         size=_HEADER_BYTES + capacity_bytes)  # fmt: skip
        assert shm.buf is not None
        words = shm.buf[:_HEADER_BYTES].cast("Q")
        for i in range(_HEADER_WORDS):
            words[i] = 0
        words[_CAPACITY] = capacity_bytes
        words.release()
        return cls(shm, owner=True)

    @classmethod
    def attach(cls, name: str) -> SpscRing:
        """The ring another process created under ``name``."""
        try:
            shm = _attach(name)
        except FileNotFoundError as exc:
            raise RingError(f"no ring named {name!r}") from exc
        return cls(shm, owner=False)

    @property
    def name(self) -> str:
        return self._shm.name

    @property
    def full_count(self) -> int:
        """Pushes refused because the message did not fit (counted by the producer)."""
        return int(self._words[_FULL])

    @property
    def pushed(self) -> int:
        """Messages pushed so far."""
        return int(self._words[_PUSHED])

    @property
    def used_bytes(self) -> int:
        """Bytes written and not yet read (a snapshot: the other side may move on)."""
        return int(self._words[_HEAD] - self._words[_TAIL])

    # --- producer ---------------------------------------------------------------------------

    def push(self, message: bytes) -> bool:
        """Append ``message``; False (and counted in ``full_count``) when it does not fit now.

        Raises ``RingError`` for a message larger than the ring could ever hold.
        """
        words = self._words
        need = _LEN.size + len(message)
        if need > self.capacity:
            raise RingError(f"a {len(message)}-byte message can never fit a "
                            f"{self.capacity}-byte ring")  # fmt: skip
        head = words[_HEAD]
        if need > self.capacity - (head - words[_TAIL]):
            words[_FULL] += 1
            return False
        _LEN.pack_into(self._len_buf, 0, len(message))
        at = self._copy_in(head, self._len_buf)
        self._copy_in(at, message)
        words[_PUSHED] += 1
        words[_HEAD] = head + need  # publishes the message: written last
        return True

    def _copy_in(self, position: int, data: bytes | bytearray) -> int:
        capacity = self.capacity
        start = position % capacity
        n = len(data)
        first = min(n, capacity - start)
        self._data[start : start + first] = data[:first]
        if first < n:
            self._data[: n - first] = data[first:]
        return position + n

    # --- consumer ---------------------------------------------------------------------------

    def pop(self) -> bytes | None:
        """The oldest message, or None when the ring is empty."""
        words = self._words
        tail = words[_TAIL]
        if tail == words[_HEAD]:
            return None
        (n,) = _LEN.unpack(self._copy_out(tail, _LEN.size))
        message = self._copy_out(tail + _LEN.size, n)
        words[_TAIL] = tail + _LEN.size + n  # frees the space: only after the copy
        return message

    def drain(self, limit: int | None = None) -> list[bytes]:
        """Pop up to ``limit`` messages (all there are when None)."""
        out: list[bytes] = []
        while limit is None or len(out) < limit:
            message = self.pop()
            if message is None:
                break
            out.append(message)
        return out

    def head_now(self) -> int:
        """The producer's counter as it stands (for draining up to a point, ``drain_until``)."""
        return int(self._words[_HEAD])

    def drain_until(self, head: int) -> list[bytes]:
        """Pop the messages written before the producer's counter stood at ``head``."""
        out: list[bytes] = []
        while self._words[_TAIL] < head:
            message = self.pop()
            if message is None:
                break
            out.append(message)
        return out

    def _copy_out(self, position: int, n: int) -> bytes:
        capacity = self.capacity
        start = position % capacity
        first = min(n, capacity - start)
        if first == n:
            return bytes(self._data[start : start + n])
        return bytes(self._data[start:capacity]) + bytes(self._data[: n - first])

    # --- both -------------------------------------------------------------------------------

    def close(self, *, unlink: bool | None = None) -> None:
        """Release this side's mapping; the creator (or ``unlink=True``) removes the segment.
        Idempotent; a ring dropped without it is closed when collected."""
        if self._closed:
            return
        self._closed = True
        self._words.release()
        self._data.release()
        self._shm.close()
        if self._owner if unlink is None else unlink:
            with contextlib.suppress(FileNotFoundError):
                self._shm.unlink()


class SharedCounters:
    """``n`` 64-bit counters in shared memory; each is written by one side only."""

    def __init__(self, shm: shared_memory.SharedMemory, *, owner: bool) -> None:
        self._shm = shm
        self._owner = owner
        assert shm.buf is not None
        self.words = shm.buf[: (len(shm.buf) // 8) * 8].cast("Q")
        self._closed = False

    def __del__(self) -> None:
        with contextlib.suppress(Exception):
            self.close()

    @classmethod
    def create(cls, n: int, name: str | None = None) -> SharedCounters:
        shm = shared_memory.SharedMemory(name=name, create=True, size=8 * n)
        counters = cls(shm, owner=True)
        for i in range(len(counters.words)):
            counters.words[i] = 0
        return counters

    @classmethod
    def attach(cls, name: str) -> SharedCounters:
        try:
            shm = _attach(name)
        except FileNotFoundError as exc:
            raise RingError(f"no counters named {name!r}") from exc
        return cls(shm, owner=False)

    @property
    def name(self) -> str:
        return self._shm.name

    def close(self) -> None:
        """Release the mapping; the creator removes the segment (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self.words.release()
        self._shm.close()
        if self._owner:
            with contextlib.suppress(FileNotFoundError):
                self._shm.unlink()


__all__ = ["RingError", "SharedCounters", "SpscRing"]
