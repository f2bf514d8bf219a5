"""The CANopen driver's receive path on a bus it opened itself: the control loop takes the
frames itself, right before each SYNC; a thread takes them only while the loop does not.

Why not python-can's ``Notifier``: its thread wakes on every frame and then needs the
interpreter lock to hand it on, while the loop thread holds that lock through its spin window
and its tick (and, pinned to one CPU at the same SCHED_FIFO priority, the CPU as well). A TPDO
that reached the socket in time was then handed on after the tick that needed it had read the
older one (a sample a period too old, which the default staleness bound of 2T turns into a
fault), and the two threads' hand-offs of the lock cost the loop milliseconds of lateness.
``BusReader.drain()``, called by ``CanopenRobot.read()`` before it sends the next SYNC,
delivers every frame the kernel holds at that moment on the loop's own thread, so what a tick
sees depends on when the frames arrived, not on which thread won the lock.

Between the loop's drains (configuration by SDO, ``enable()``'s waits, a stopped loop) the
thread delivers: it wakes every ``idle_s`` and takes the frames when no drain has happened for
that long. One lock makes the two take turns; neither blocks in the socket while holding it
(reads are non-blocking). Only for buses whose non-blocking read is the kernel's or memory's
(SocketCAN, udp_multicast, this project's shared-memory ``helrr_shm``): for others
(python-can's ``virtual`` bus, the unit tests' one) the driver keeps the ``Notifier``.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Final

import can

from controller.robot.can_shm import SharedMemoryBus

__all__ = ["BusReader", "has_file_descriptor", "reads_without_waiting"]

logger = logging.getLogger(__name__)

DEFAULT_IDLE_S: Final = 0.005
"""The thread takes the frames when no drain happened for this long, s: the delay of an SDO
answer or a heartbeat while the loop is not reading (2.5 periods at 500 Hz)."""


def reads_without_waiting(bus: can.BusABC) -> bool:
    """Whether a non-blocking ``recv`` of ``bus`` only looks (a socket or shared memory), so
    the loop's thread may take its frames itself."""
    return isinstance(bus, SharedMemoryBus) or has_file_descriptor(bus)


def has_file_descriptor(bus: can.BusABC) -> bool:
    """Whether ``bus`` reads from a socket of the kernel's (python-can's ``virtual`` bus
    does not: it raises NotImplementedError)."""
    try:
        return bus.fileno() >= 0
    except NotImplementedError:
        return False


class BusReader:
    """Delivers the frames of ``bus`` to ``deliver`` (module docstring).

    Args:
        bus: a python-can bus with a ``fileno()`` or a ``SharedMemoryBus`` (``ValueError``
            otherwise).
        deliver: called with each frame, error frames included, on whichever thread took it.
        on_error: called with a receive failure.
        idle_s: how long without a drain before the thread takes the frames, s.
    """

    def __init__(
        self,
        bus: can.BusABC,
        deliver: Callable[[can.Message], None],
        on_error: Callable[[Exception], None],
        *,
        idle_s: float = DEFAULT_IDLE_S,
    ) -> None:
        if not reads_without_waiting(bus):
            raise ValueError(f"bus {bus.channel_info} has no file descriptor to wait on")
        self.bus = bus
        self.idle_s = idle_s
        self._last_drain_s = -float("inf")
        self._deliver = deliver
        self._on_error = on_error
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.drained = 0
        """Frames delivered by ``drain()`` (the loop's thread) rather than by the thread."""

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="can-reader", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 1.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    def drain(self) -> int:
        """Deliver every frame already received; the number delivered (0 on a failure, which
        goes to ``on_error``)."""
        self._last_drain_s = time.monotonic()
        count = self._take()
        self.drained += count
        return count

    def _take(self) -> int:
        count = 0
        with self._lock:
            try:
                while (msg := self.bus.recv(0.0)) is not None:
                    count += 1
                    try:
                        self._deliver(msg)
                    except Exception:  # a receiver's bug must not reach the loop's tick
                        logger.exception("CAN frame 0x%X not handled", msg.arbitration_id)
            except (can.CanError, OSError) as exc:
                self._on_error(exc)
        return count

    def _run(self) -> None:
        while not self._stop.wait(self.idle_s):
            if time.monotonic() - self._last_drain_s >= self.idle_s:
                self._take()
