"""A real-time receive loop for a bus peer that answers SYNC: block between SYNCs, busy-poll
the window around each expected one.

Why: a real CiA 402 drive answers a SYNC within microseconds (its firmware samples and sends
in an interrupt). A simulator standing in for it is a process that must be woken by the frame;
a vCPU that went idle in a blocking wait wakes 1–5 ms late here (docs/realtime.md), which is a
whole 2 ms period. ``SyncReceiver`` replaces python-can's ``Notifier`` thread for the drive
simulator's own process: it waits for frames with a blocking ``recv`` until ``spin_s`` before
the next SYNC is due (the previous SYNC's kernel arrival time plus the SYNC period the
controller wrote to 0x1006), then polls the socket without blocking until that SYNC arrives
(or one whole period past it, when the controller has stopped sending SYNC: it then blocks
until one arrives). Every frame is handed to ``canopen.Network.notify`` as the ``Notifier``
would. The CPU cost is about ``spin_s / T`` of a core (``spun_s`` counts it), plus whatever
the controller's lateness adds to each window.

Pure of the canopen library but for ``notify``; the clock is the frames' own: python-can
stamps a received frame with the kernel's arrival time (``time.time()`` scale), so the window
is placed on the controller's SYNC grid, not on this process's late wake-ups.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Final, Protocol

import can

__all__ = ["DEFAULT_SYNC_SPIN_S", "SYNC_COB_ID", "SyncReceiver", "receive_timeout_s"]

logger = logging.getLogger(__name__)

SYNC_COB_ID: Final = 0x080
DEFAULT_SYNC_SPIN_S: Final = 0.0005
"""Busy-poll this long before each expected SYNC, s (the control loop's own spin window,
``controller.clock.DEFAULT_SPIN_S``): a quarter of a core at T = 2 ms."""
IDLE_TIMEOUT_S: Final = 0.1
"""Blocking wait while no SYNC period is known (before configuration, after the controller
stopped), s: also how soon ``stop()`` is noticed."""


class Notifiable(Protocol):
    def notify(self, can_id: int, data: bytearray, timestamp: float) -> None: ...


def receive_timeout_s(
    now_s: float, last_sync_s: float | None, period_s: float | None, spin_s: float
) -> float:
    """How long the next ``recv`` may block, s (0: poll), all times on the frames' clock.

    Blocks until ``spin_s`` before the SYNC due one period after the last one; polls from
    then until one period past it; blocks ``IDLE_TIMEOUT_S`` with no period known, no SYNC
    seen yet, ``spin_s`` of 0, or once the SYNC is more than a period overdue.
    """
    if spin_s <= 0.0 or period_s is None or last_sync_s is None:
        return IDLE_TIMEOUT_S
    due_s = last_sync_s + period_s
    if now_s < due_s - spin_s:
        return min(IDLE_TIMEOUT_S, due_s - spin_s - now_s)
    if now_s < due_s + period_s:
        return 0.0
    return IDLE_TIMEOUT_S


class SyncReceiver:
    """Frames of ``bus`` into ``network`` in a thread of its own (module docstring).

    Args:
        bus: the python-can bus (not read by anyone else).
        network: where frames go (``canopen.Network.notify``).
        period_s: the current SYNC period, s, or None while unknown (read on every frame).
        spin_s: the busy-poll window before each expected SYNC, s (0: always block).
    """

    def __init__(
        self,
        bus: can.BusABC,
        network: Notifiable,
        period_s: Callable[[], float | None],
        *,
        spin_s: float = DEFAULT_SYNC_SPIN_S,
    ) -> None:
        if not spin_s >= 0.0:
            raise ValueError(f"spin_s must be >= 0 s, got {spin_s!r}")
        self.bus = bus
        self.network = network
        self.period_s = period_s
        self.spin_s = spin_s
        self.spun_s = 0.0
        """Time spent in non-blocking polls, s (the window's CPU cost)."""
        self.frames = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self.run, name="sync-receiver", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 1.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    def run(self) -> None:
        """Receive until ``stop()``; a bus error is logged and ends the loop."""
        bus, notify = self.bus, self.network.notify
        last_sync_s: float | None = None
        while not self._stop.is_set():
            now_s = time.time()
            timeout_s = receive_timeout_s(now_s, last_sync_s, self.period_s(), self.spin_s)
            try:
                msg = bus.recv(timeout_s)
            except can.CanError as exc:
                logger.error("CAN receive failed: %s", exc)
                return
            if timeout_s == 0.0:
                self.spun_s += time.time() - now_s
                if msg is None:
                    # A poll of shared memory never leaves the interpreter: let this process's
                    # other threads (the physics, the heartbeats) have the lock between polls
                    # rather than wait for the switch interval and take it when the SYNC comes.
                    time.sleep(0)
            if msg is None or msg.is_error_frame:
                continue
            self.frames += 1
            if msg.arbitration_id == SYNC_COB_ID:
                last_sync_s = msg.timestamp or time.time()
            notify(msg.arbitration_id, msg.data, msg.timestamp)
