"""A CAN bus between processes of one machine in shared memory: ``interface = "helrr_shm"``.

Why: this kernel has no ``vcan``, and python-can's ``udp_multicast`` (the bridge used before,
``controller.robot.can_udp``) cost ~60 µs of Python per frame on each side and stalled its
socket calls for ~6 ms every 100 ms here, which kept the CANopen session from holding 500 Hz
with the default thresholds (docs/hardware.md, "Timing"). A CAN bus is a broadcast medium with
a handful of members and 8-byte frames: a file in ``/dev/shm`` mapped by every member carries it
without the kernel's network stack.

Layout (little-endian 64-bit words): a header, a member table of ``MAX_MEMBERS`` entries, and one
log per member of ``slots`` fixed 32-byte frame slots. A member writes only its own log and the
``head`` of its own entry (frames it ever sent): a frame is written into slot ``head % slots``
and then published by storing ``head + 1``. Every other member reads each log from a cursor of its
own, so nobody takes a lock to send or receive and nobody waits for a slow reader: a reader more
than ``slots`` frames behind has lost the oldest ones, which it counts (``overruns``) as a CAN
controller counts a receive overrun. A slot the writer may be rewriting while it is copied is
detected by loading ``head`` again after the copy, and dropped as lost. Only joining and leaving
(the member table) take a file lock; a member whose process died is reclaimed by the next to
join. As on SocketCAN, a member does not receive its own frames and receives only frames sent
after it joined; the order among members is the frames' send times.

Waking: a receiver that finds nothing and may block sets its ``sleeping`` word and waits on the
bus's ``doorbell`` (a futex on the shared page, no file descriptor needed); a sender bumps the
doorbell after publishing and calls the kernel to wake only when some member's ``sleeping`` word
is set. The store-then-load on both sides needs a full fence on x86-64 (a store may pass a later
load): an uncontended ``threading.Lock`` round trip is a locked instruction, which is one, and
the sender already takes the lock that serialises its threads. Each wait is also bounded
(``MAX_WAIT_S``), so even a lost wake-up costs a bounded delay, never a hang. Without the futex
system call (not Linux x86-64) a receiver polls with short sleeps instead.

Timestamps are the sender's ``time.time()`` at publication: the moment the frame was on the bus,
on the clock python-can's SocketCAN stamps use, so ``CanopenRobot``'s SYNC matching and the drive
simulator's SYNC window work unchanged.
"""

from __future__ import annotations

import contextlib
import ctypes
import fcntl
import mmap
import os
import platform
import re
import struct
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, Final

import can
from can.typechecking import CanFilters

__all__ = ["MAX_MEMBERS", "SharedMemoryBus", "bus_path"]

MAGIC: Final = 0x4845_4C52_5243_414E  # "HELRRCAN"
LAYOUT_VERSION: Final = 2
MAX_MEMBERS: Final = 8
DEFAULT_SLOTS: Final = 4096
"""Frames each member's log holds: ~0.5 s of the CANopen robot's busiest member at 500 Hz."""
MAX_WAIT_S: Final = 0.02
"""Longest single futex wait, s: the bound on any wake-up the fence reasoning might miss."""
POLL_SLEEP_S: Final = 0.0002
"""Sleep between polls where there is no futex, s."""

_HEADER_WORDS: Final = 8  # magic, version, members, slots, doorbell, spare…
_MEMBER_WORDS: Final = 5
# A member entry's words: its process, the generation that changes with every new owner, the
# frames it ever sent, whether it waits on the doorbell, and ``_HEAD`` when it joined.
_PID: Final = 0
_GENERATION: Final = 1
_HEAD: Final = 2
_SLEEPING: Final = 3
_JOINED_AT: Final = 4
_DOORBELL_WORD: Final = 4
_SLOT: Final = struct.Struct("<dIBBxx8s8x")
_FLAG_EXTENDED: Final = 1
_FLAG_REMOTE: Final = 2
_FLAG_ERROR: Final = 4
_CHANNEL_RE: Final = re.compile(r"[A-Za-z0-9_.-]{1,64}")

_SYS_FUTEX: Final = 202 if platform.machine() in {"x86_64", "AMD64"} else None
_FUTEX_WAIT: Final = 0
_FUTEX_WAKE: Final = 1
_WAKE_ALL: Final = 0x7FFF_FFFF


class _Timespec(ctypes.Structure):
    _fields_ = (("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long))


def _futex_call() -> Any:
    if _SYS_FUTEX is None or platform.system() != "Linux":
        return None
    try:
        syscall = ctypes.CDLL(None, use_errno=True).syscall
    except (OSError, AttributeError):
        return None
    syscall.restype = ctypes.c_long
    return syscall


def _entry(member: int) -> int:
    """The index of member ``member``'s first word."""
    return _HEADER_WORDS + member * _MEMBER_WORDS


def _file_size(slots: int) -> int:
    """The bus file's size, bytes, for logs of ``slots`` frames."""
    return (_HEADER_WORDS + MAX_MEMBERS * _MEMBER_WORDS) * 8 + MAX_MEMBERS * slots * _SLOT.size


def bus_path(channel: str, directory: str | os.PathLike[str] | None = None) -> Path:
    """The file that is bus ``channel`` (``/dev/shm/helrr-can-<channel>`` by default)."""
    if not _CHANNEL_RE.fullmatch(channel):
        raise ValueError(
            f"a helrr_shm channel is 1-64 letters, digits, '_', '.' or '-', got {channel!r}"
        )
    if directory is None:
        directory = "/dev/shm" if os.path.isdir("/dev/shm") else tempfile.gettempdir()
    return Path(directory) / f"helrr-can-{channel}"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class SharedMemoryBus(can.BusABC):
    """One member of a shared-memory CAN bus (module docstring).

    Args:
        channel: the bus's name; every process opening the same name (and ``directory``) is on
            the same bus.
        can_filters: python-can's receive filters (applied in software).
        directory: where the bus file lives (default ``/dev/shm``).
        slots: frames per member's log; the first member to open the bus sets it.
        bitrate: accepted and ignored (there is no bit timing in memory).
    """

    def __init__(
        self,
        channel: str = "helrr",
        can_filters: CanFilters | None = None,
        *,
        directory: str | os.PathLike[str] | None = None,
        slots: int = DEFAULT_SLOTS,
        bitrate: int | None = None,
        **kwargs: object,
    ) -> None:
        del bitrate
        if not 16 <= slots <= 1 << 20:
            raise ValueError(f"slots must be between 16 and 1048576, got {slots}")
        self.channel = channel
        self.channel_info = f"helrr_shm channel {channel!r}"
        self.path = bus_path(channel, directory)
        self._send_lock = threading.Lock()
        self._fence_lock = threading.Lock()
        self.overruns = 0
        """Frames lost because this member read them more than a log's length late."""
        self._mm, self._slots, self._member = self._join(slots)
        self._own = _entry(self._member)
        self._words = memoryview(self._mm).cast("Q")
        self._base_slots = _file_size(0)
        self._log_bytes = self._slots * _SLOT.size
        self._cursor = [0] * MAX_MEMBERS
        self._known_generation = [0] * MAX_MEMBERS
        self._futex = _futex_call()
        self._doorbell = ctypes.c_uint32.from_buffer(self._mm, _DOORBELL_WORD * 8)
        self._doorbell_addr = ctypes.c_void_p(ctypes.addressof(self._doorbell))
        self._catch_up()
        super().__init__(channel, can_filters=can_filters, **kwargs)

    # --- joining and leaving ----------------------------------------------------------------

    def _join(self, slots: int) -> tuple[mmap.mmap, int, int]:
        path = self.path
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o660)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            try:
                size = os.fstat(fd).st_size
                new = size == 0
                if new:
                    size = _file_size(slots)
                    os.ftruncate(fd, size)
                elif size % 8 or size < _HEADER_WORDS * 8:
                    raise can.CanInitializationError(f"{path} is not a helrr_shm CAN bus")
                mm = mmap.mmap(fd, size)
                words = memoryview(mm).cast("Q")
                try:
                    if new:
                        words[1], words[2], words[3] = LAYOUT_VERSION, MAX_MEMBERS, slots
                        words[0] = MAGIC
                    if (words[0], words[1], words[2]) != (MAGIC, LAYOUT_VERSION, MAX_MEMBERS):
                        raise can.CanInitializationError(f"{path} is not a helrr_shm CAN bus")
                    slots = int(words[3])
                    if size != _file_size(slots):
                        raise can.CanInitializationError(
                            f"{path} has the wrong size for its layout"
                        )
                    member = self._claim(words)
                except BaseException:
                    words.release()
                    mm.close()
                    raise
                words.release()
                return mm, slots, member
            finally:
                fcntl.flock(fd, fcntl.LOCK_UN)
        finally:
            os.close(fd)

    @staticmethod
    def _claim(words: memoryview) -> int:
        pid = os.getpid()
        for member in range(MAX_MEMBERS):
            entry = _entry(member)
            owner = int(words[entry + _PID])
            if owner == 0 or not _alive(owner):
                # First where its frames begin, then the generation that tells readers to
                # start there (a reader that sees the new generation sees this store too).
                words[entry + _SLEEPING] = 0
                words[entry + _JOINED_AT] = words[entry + _HEAD]
                words[entry + _GENERATION] += 1
                words[entry + _PID] = pid
                return member
        raise can.CanInitializationError(f"the bus has {MAX_MEMBERS} members already")

    def _catch_up(self) -> None:
        """Start every cursor at its log's head: frames sent before joining are not seen."""
        words = self._words
        for member in range(MAX_MEMBERS):
            entry = _entry(member)
            self._known_generation[member] = int(words[entry + _GENERATION])
            self._cursor[member] = int(words[entry + _HEAD])

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        super().shutdown()
        fd = os.open(self.path, os.O_RDWR)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            if self._words[self._own + _PID] == os.getpid():
                self._words[self._own + _PID] = 0
            last = all(self._words[_entry(m) + _PID] == 0 for m in range(MAX_MEMBERS))
            if last:
                with contextlib.suppress(FileNotFoundError):
                    self.path.unlink()
            fcntl.flock(fd, fcntl.LOCK_UN)
        finally:
            os.close(fd)
        del self._doorbell
        self._words.release()
        self._mm.close()

    # --- sending ------------------------------------------------------------------------------

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        del timeout  # never waits: a full log overwrites its oldest frame
        if msg.is_fd:
            raise can.CanOperationError("the helrr_shm bus carries classic CAN frames only")
        flags = (
            (_FLAG_EXTENDED if msg.is_extended_id else 0)
            | (_FLAG_REMOTE if msg.is_remote_frame else 0)
            | (_FLAG_ERROR if msg.is_error_frame else 0)
        )
        words = self._words
        head_word = self._own + _HEAD
        with self._send_lock:  # the loop, SDO worker threads and heartbeat tasks all send
            head = int(words[head_word])
            _SLOT.pack_into(self._mm, self._slot_offset(self._member, head), time.time(),
                            msg.arbitration_id, msg.dlc, flags, bytes(msg.data))  # fmt: skip
            words[head_word] = head + 1
            doorbell = self._doorbell
            doorbell.value = (doorbell.value + 1) & 0xFFFF_FFFF
        # The lock's release above is the fence between the doorbell store and this load.
        if self._futex is not None and self._anyone_sleeping():
            self._futex(_SYS_FUTEX, self._doorbell_addr, _FUTEX_WAKE, _WAKE_ALL, None, None, 0)

    def _anyone_sleeping(self) -> bool:
        words = self._words
        return any(words[_entry(member) + _SLEEPING] for member in range(MAX_MEMBERS))

    # --- receiving ----------------------------------------------------------------------------

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        # The filters are applied here, not by BusABC.recv: it would end a non-blocking read
        # at the first frame that does not match, with matching ones still behind it.
        msg = self._take_matching()
        if msg is not None or timeout == 0.0:
            return msg, True
        deadline_s = None if timeout is None else time.monotonic() + timeout
        while True:
            wait_s = MAX_WAIT_S if deadline_s is None else deadline_s - time.monotonic()
            if wait_s <= 0.0:
                return None, True
            self._wait(min(wait_s, MAX_WAIT_S))
            msg = self._take_matching()
            if msg is not None:
                return msg, True

    def _wait(self, wait_s: float) -> None:
        """Until a frame may have come, at most ``wait_s``: on the doorbell's futex, or a short
        sleep where there is none."""
        if self._futex is None:
            time.sleep(min(wait_s, POLL_SLEEP_S))
            return
        sleeping = self._own + _SLEEPING
        self._words[sleeping] = 1
        with self._fence_lock:  # a full fence: the sleeping store before the doorbell's load
            ring = self._doorbell.value
        if self._oldest_pending() < 0:  # nothing came between the last look and the store
            spec = _Timespec(int(wait_s), int((wait_s % 1.0) * 1e9))
            self._futex(_SYS_FUTEX, self._doorbell_addr, _FUTEX_WAIT, ring, ctypes.byref(spec),
                        None, 0)  # fmt: skip
        self._words[sleeping] = 0

    def _take_matching(self) -> can.Message | None:
        while (msg := self._take()) is not None:
            if self._matches_filters(msg):
                return msg
        return None

    def _take(self) -> can.Message | None:
        """The oldest frame not yet read from any other member, or None."""
        while True:
            member = self._oldest_pending()
            if member < 0:
                return None
            cursor = self._cursor[member]
            stamp, can_id, dlc, flags, data = _SLOT.unpack_from(
                self._mm, self._slot_offset(member, cursor)
            )
            self._cursor[member] = cursor + 1
            head = int(self._words[_entry(member) + _HEAD])
            if head - cursor >= self._slots:  # rewritten while it was copied: lost
                self.overruns += 1
                continue
            remote = bool(flags & _FLAG_REMOTE)
            return can.Message(
                timestamp=stamp,
                arbitration_id=can_id,
                is_extended_id=bool(flags & _FLAG_EXTENDED),
                is_remote_frame=remote,
                is_error_frame=bool(flags & _FLAG_ERROR),
                dlc=dlc,
                data=b"" if remote else data[:dlc],
                channel=self.channel,
                check=False,
            )

    def _oldest_pending(self) -> int:
        """The member whose next unread frame was sent first (-1: none pending)."""
        words = self._words
        best_member = -1
        best_stamp = 0.0
        for member in range(MAX_MEMBERS):
            if member == self._member:
                continue
            entry = _entry(member)
            generation = int(words[entry + _GENERATION])
            if generation != self._known_generation[member]:
                # A new member in this entry: its log is read from where it joined.
                self._known_generation[member] = generation
                self._cursor[member] = int(words[entry + _JOINED_AT])
            head = int(words[entry + _HEAD])
            cursor = self._cursor[member]
            if cursor >= head:
                continue
            if head - cursor >= self._slots:
                self.overruns += head - cursor - self._slots + 1
                cursor = self._cursor[member] = head - self._slots + 1
            stamp = _SLOT.unpack_from(self._mm, self._slot_offset(member, cursor))[0]
            if best_member < 0 or stamp < best_stamp:
                best_member, best_stamp = member, stamp
        return best_member

    def _slot_offset(self, member: int, index: int) -> int:
        return self._base_slots + member * self._log_bytes + (index % self._slots) * _SLOT.size

    def fileno(self) -> int:
        raise NotImplementedError("a helrr_shm bus has no file descriptor (it is polled)")
