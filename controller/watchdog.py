"""A watchdog thread that stops the actuators when the control loop itself stalls.

The control loop runs on an asyncio event loop; if anything blocks that thread (a slow
callback, a blocking call, a debugger) no tick runs and no safety check can act. The watchdog
lives on its own thread, outside the event loop: the loop calls ``beat()`` every tick (one
integer increment), and when no beat arrives for ``timeout_s`` the watchdog calls the robot
adapter's synchronous, thread-safe ``emergency_halt()`` and records the stall. It never
touches asyncio objects: the loop collects the stall with ``take_stalls()`` once it runs
again and reports it as a ``loop_stall`` safety event (a latched fault).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

logger = logging.getLogger(__name__)


@runtime_checkable
class EmergencyHalt(Protocol):
    """A robot adapter that can be stopped from any thread.

    ``emergency_halt()`` must be synchronous, thread-safe and must not need the event loop:
    it latches an emergency stop (brakes, drives off) that only ``enable()`` clears.
    """

    def emergency_halt(self) -> None: ...


@dataclass(frozen=True, slots=True)
class Stall:
    """One detected stall: ``silent_s`` without a beat (s, ≥ the timeout) when the halt was
    issued, at monotonic time ``at_s``; ``halted`` is False if ``emergency_halt`` raised."""

    at_s: float
    silent_s: float
    timeout_s: float
    halted: bool


class Watchdog:
    """Calls ``halt()`` from its own thread when ``beat()`` stops for ``timeout_s`` seconds.

    ``poll_s`` (default: a quarter of the timeout) is how often the thread looks; the halt
    happens between ``timeout_s`` and ``timeout_s + poll_s`` after the last beat. After a
    stall the watchdog re-arms as soon as beats resume. Times are wall-clock monotonic, also
    when the loop runs on virtual time.
    """

    def __init__(
        self,
        halt: Callable[[], None],
        *,
        timeout_s: float,
        poll_s: float | None = None,
        name: str = "helrr-watchdog",
    ) -> None:
        if not timeout_s > 0.0:
            raise ValueError(f"timeout_s must be > 0 s, got {timeout_s!r}")
        poll = timeout_s / 4.0 if poll_s is None else poll_s
        if not 0.0 < poll <= timeout_s:
            raise ValueError(f"poll_s must be in (0, timeout_s], got {poll_s!r}")
        self._halt = halt
        self.timeout_s = timeout_s
        self.poll_s = poll
        self._name = name
        self._beats = 0
        self._stalls: deque[Stall] = deque(maxlen=1000)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.stall_count = 0

    def beat(self) -> None:
        """The loop is alive (called once per tick; an int increment, safe from the loop)."""
        self._beats += 1

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> None:
        """Start watching (counts as a beat); a second call is a no-op."""
        if self.running:
            return
        self._stop.clear()
        self.beat()
        self._thread = threading.Thread(target=self._watch, name=self._name, daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop watching and join the thread (idempotent)."""
        self._stop.set()
        thread = self._thread
        if thread is not None:
            thread.join()
        self._thread = None

    def take_stalls(self) -> list[Stall]:
        """The stalls detected since the last call, oldest first (safe from any thread)."""
        taken: list[Stall] = []
        while True:
            try:
                taken.append(self._stalls.popleft())
            except IndexError:
                return taken

    def _watch(self) -> None:
        seen = self._beats
        last_change_s = time.monotonic()
        tripped = False
        while not self._stop.wait(self.poll_s):
            now_s = time.monotonic()
            beats = self._beats
            if beats != seen:
                seen = beats
                last_change_s = now_s
                tripped = False
                continue
            silent_s = now_s - last_change_s
            if tripped or silent_s < self.timeout_s:
                continue
            tripped = True
            halted = True
            try:
                self._halt()
            except Exception:
                # The halt path must never kill the watchdog; the stall is still reported.
                logger.exception("emergency_halt() failed")
                halted = False
            self.stall_count += 1
            self._stalls.append(Stall(now_s, silent_s, self.timeout_s, halted))
            logger.error(
                "control loop stalled: no tick for %.1f ms (timeout %.1f ms); actuators halted",
                silent_s * 1e3,
                self.timeout_s * 1e3,
            )
