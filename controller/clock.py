"""Clocks for the control loop: virtual time for simulations, monotonic time for real runs.

The loop is deadline-scheduled on integer ticks (deadline = t0 + k·T) and only ever asks its
clock two things: the time now, and to wake at an absolute deadline. Swapping the clock is
what lets the same loop run a 10-minute session in seconds (``SimClock``) or drive hardware
at 500 Hz (``RealClock``).

Timer choice for ``RealClock`` (DESIGN.md §2 and §7, measured on the development machine, see
docs/realtime.md): asyncio's own sleep wakes ≈ 0.6 ms late at the median because epoll waits in
whole milliseconds; a Linux timerfd armed with an absolute CLOCK_MONOTONIC deadline and read
through ``loop.add_reader`` does well while the CPUs are busy (p99 ≈ 0.19 ms) but an idle vCPU
wakes late from it (p99 ≈ 1.7 ms, 9 ticks in 10,000 later than 1.5 T). ``RealClock`` therefore
arms the timerfd ``spin_s`` before the deadline and busy-waits the rest: a late wake-up that
stays within the spin window costs nothing, at a CPU cost of about ``spin_s / T`` of a core.
Without a timerfd it sleeps through asyncio and spins the same way (asyncio's sleep may
overshoot by a millisecond, so the fallback wants a window of 1 ms or more).
``os.timerfd_create`` only exists from Python 3.13, hence ctypes.
"""

from __future__ import annotations

import asyncio
import ctypes
import errno
import logging
import math
import os
import sys
import time
from collections.abc import Callable, Sized
from typing import Final, Protocol, runtime_checkable

logger = logging.getLogger(__name__)

CLOCK_MONOTONIC: Final = 1
TFD_TIMER_ABSTIME: Final = 1
TFD_NONBLOCK: Final = os.O_NONBLOCK
TFD_CLOEXEC: Final = getattr(os, "O_CLOEXEC", 0o2000000)

DEFAULT_SPIN_S: Final = 0.0005
"""Wake this long before each deadline and busy-wait the rest (s); chosen from bench_jitter.py's
spin sweep (docs/realtime.md): it costs ≈ a quarter of a core at T = 2 ms."""


@runtime_checkable
class Clock(Protocol):
    """What the control loop needs from time."""

    def now(self) -> float:
        """Current time in seconds (monotonic; the origin is arbitrary)."""
        ...

    async def sleep_until(self, deadline_s: float) -> None:
        """Return at (or as soon as possible after) the absolute time ``deadline_s`` (s)."""
        ...


DEFAULT_IDLE_YIELD_EVERY: Final = 32
"""``SimClock``: with nothing else ready to run, yield to the event loop on every this-many
sleeps (so timers and I/O are still polled, every few hundred microseconds of wall time)."""


class SimClock:
    """Virtual time that jumps to each deadline, so a loop runs as fast as the CPU allows.

    ``sleep_until`` moves the time to the deadline (never backwards) and yields to the event
    loop once whenever another callback or task is ready to run, so other tasks (commands,
    consumers) still run between ticks, at the same tick boundaries as if it yielded on every
    sleep. When nothing else is ready, a yield would only cost an event-loop iteration (a few
    microseconds, a large part of a simulated tick): it then yields only on every
    ``idle_yield_every``-th sleep, which is what polls timers and I/O (only ready callbacks are
    seen between polls). The ready queue is read from asyncio's own event loop (its ``_ready``
    deque, in every CPython release so far); on a loop without one (e.g. uvloop) it yields on
    every sleep, as ``idle_yield_every=1`` does everywhere. One clock serves one event loop at a
    time (the loop is looked up again once the one it last ran on has stopped).
    """

    def __init__(
        self, start_s: float = 0.0, *, idle_yield_every: int = DEFAULT_IDLE_YIELD_EVERY
    ) -> None:
        valid = isinstance(idle_yield_every, int) and not isinstance(idle_yield_every, bool)
        if not valid or idle_yield_every < 1:
            raise ValueError(f"idle_yield_every must be an integer >= 1, got {idle_yield_every!r}")
        self._now_s = float(start_s)
        self._idle_yield_every = idle_yield_every
        self._idle_sleeps = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._ready: Sized | None = None

    def now(self) -> float:
        """The virtual time in seconds."""
        return self._now_s

    def advance(self, dt_s: float) -> None:
        """Move virtual time forward by ``dt_s`` seconds (≥ 0) without yielding."""
        if not dt_s >= 0.0:
            raise ValueError(f"dt_s must be a finite non-negative number of seconds, got {dt_s!r}")
        self._now_s += dt_s

    async def sleep_until(self, deadline_s: float) -> None:
        """Jump the virtual time to ``deadline_s`` (s) if it lies ahead, then yield to the event
        loop if anything else is ready to run (and on every ``idle_yield_every``-th call)."""
        if self.jump_to(deadline_s):
            await asyncio.sleep(0)

    def jump_to(self, deadline_s: float) -> bool:
        """``sleep_until`` without the await: jump the virtual time to ``deadline_s`` (s) if it
        lies ahead; True when the caller must now yield to the event loop (``await
        asyncio.sleep(0)``) as ``sleep_until`` would. The control loop calls this directly: a
        coroutine per sleep costs a part of a simulated tick. Needs a running event loop."""
        self._now_s = max(self._now_s, deadline_s)
        self._idle_sleeps += 1
        if self._idle_sleeps < self._idle_yield_every:
            loop = self._loop
            # The loop we run on is running; a cached one that is not is stale (is_running() is
            # a third of the cost of get_running_loop(), which this saves on most sleeps).
            if loop is None or not loop.is_running():
                loop = self._loop = asyncio.get_running_loop()
                ready = getattr(loop, "_ready", None)
                self._ready = ready if isinstance(ready, Sized) else None
            ready_queue = self._ready
            if ready_queue is not None and not len(ready_queue):
                return False
        self._idle_sleeps = 0
        return True


class _Timespec(ctypes.Structure):
    _fields_ = (("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long))


class _Itimerspec(ctypes.Structure):
    _fields_ = (("it_interval", _Timespec), ("it_value", _Timespec))


class TimerFd:
    """A one-shot Linux timerfd on CLOCK_MONOTONIC, armed with absolute deadlines.

    ``time.monotonic()`` reads CLOCK_MONOTONIC on Linux, so its values are valid deadlines.
    Raises ``OSError`` when the platform has no timerfd.
    """

    def __init__(self) -> None:
        if not sys.platform.startswith("linux"):
            raise OSError(errno.ENOSYS, "timerfd is Linux only")
        libc = ctypes.CDLL(None, use_errno=True)
        try:
            create = libc.timerfd_create
            settime = libc.timerfd_settime
        except AttributeError as exc:
            raise OSError(errno.ENOSYS, "libc has no timerfd_create") from exc
        create.argtypes = (ctypes.c_int, ctypes.c_int)
        create.restype = ctypes.c_int
        settime.argtypes = (
            ctypes.c_int,
            ctypes.c_int,
            ctypes.POINTER(_Itimerspec),
            ctypes.POINTER(_Itimerspec),
        )
        settime.restype = ctypes.c_int
        fd = create(CLOCK_MONOTONIC, TFD_NONBLOCK | TFD_CLOEXEC)
        if fd < 0:
            err = ctypes.get_errno()
            raise OSError(err, f"timerfd_create failed: {os.strerror(err)}")
        self.fd: int = fd
        self._settime = settime
        self._spec = _Itimerspec()

    def arm(self, deadline_s: float) -> None:
        """Fire once at the absolute CLOCK_MONOTONIC time ``deadline_s`` (s, > 0)."""
        sec = int(deadline_s)
        nsec = int((deadline_s - sec) * 1e9)
        if sec <= 0 and nsec <= 0:
            # An all-zero it_value would disarm the timer instead of firing it.
            nsec = 1
        self._spec.it_value.tv_sec = sec
        self._spec.it_value.tv_nsec = min(nsec, 999_999_999)
        if self._settime(self.fd, TFD_TIMER_ABSTIME, ctypes.byref(self._spec), None) != 0:
            err = ctypes.get_errno()
            raise OSError(err, f"timerfd_settime failed: {os.strerror(err)}")

    def disarm(self) -> None:
        """Cancel a pending expiry (a zero it_value disarms)."""
        self._spec.it_value.tv_sec = 0
        self._spec.it_value.tv_nsec = 0
        self._settime(self.fd, 0, ctypes.byref(self._spec), None)

    def consume(self) -> int:
        """Read the expiry count; 0 when nothing expired since the last arm (non-blocking)."""
        try:
            data = os.read(self.fd, 8)
        except BlockingIOError:
            return 0
        return int.from_bytes(data, sys.byteorder)

    def close(self) -> None:
        """Release the file descriptor (idempotent)."""
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1


class RealClock:
    """Monotonic time; wakes shortly before each deadline and spins the rest.

    The coarse wait is a timerfd (or asyncio's sleep when ``use_timerfd=False`` or no timerfd
    can be created, then with one warning); it ends ``spin_s`` before the deadline and the
    clock busy-waits from there, so a late wake-up within the window does not delay the tick.
    ``spin_s=0`` waits on the timer alone. A deadline nearer than ``spin_s`` is spun for
    entirely. ``between_ticks``, when given, is called with the deadline before each wait
    (the loop's slack: ``realtime.TickGc`` collects garbage there). ``mode`` says which
    mechanism is in use: ``"timerfd+spin"``, ``"timerfd"``, ``"sleep+spin"`` or ``"sleep"``.
    """

    def __init__(
        self,
        *,
        use_timerfd: bool = True,
        spin_s: float = DEFAULT_SPIN_S,
        between_ticks: Callable[[float], object] | None = None,
    ) -> None:
        if not (spin_s >= 0.0 and math.isfinite(spin_s)):
            raise ValueError(f"spin_s must be a non-negative number of seconds, got {spin_s!r}")
        self.spin_s = spin_s
        self.between_ticks = between_ticks
        self.spun_s = 0.0
        """Total time spent busy-waiting (s), for the CPU cost of the spin window."""
        self._timer: TimerFd | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._waiter: asyncio.Future[None] | None = None
        if use_timerfd:
            try:
                self._timer = TimerFd()
            except OSError as exc:
                logger.warning("timerfd unavailable (%s); falling back to sleep-then-spin", exc)

    @property
    def mode(self) -> str:
        """The wake-up mechanism in use."""
        base = "timerfd" if self._timer is not None else "sleep"
        return f"{base}+spin" if self.spin_s > 0.0 else base

    def now(self) -> float:
        """``time.monotonic()`` in seconds."""
        return time.monotonic()

    async def sleep_until(self, deadline_s: float) -> None:
        """Wait until the monotonic time ``deadline_s`` (s); yields once if it has passed."""
        if deadline_s <= time.monotonic():
            await asyncio.sleep(0)
            return
        if self.between_ticks is not None:
            self.between_ticks(deadline_s)
        wake_s = deadline_s - self.spin_s
        if wake_s > time.monotonic():
            if self._timer is not None:
                await self._wait_timerfd(self._timer, wake_s)
            else:
                await asyncio.sleep(wake_s - time.monotonic())
        else:
            # Spinning through the whole wait: still let the other tasks run once.
            await asyncio.sleep(0)
        start_s = now_s = time.monotonic()
        # The spin deliberately holds the thread: the tick must start at its deadline.
        while now_s < deadline_s:
            now_s = time.monotonic()
        self.spun_s += now_s - start_s

    async def _wait_timerfd(self, timer: TimerFd, deadline_s: float) -> None:
        loop = asyncio.get_running_loop()
        if loop is not self._loop:
            self._detach()
            loop.add_reader(timer.fd, self._on_expiry)
            self._loop = loop
        waiter: asyncio.Future[None] = loop.create_future()
        self._waiter = waiter
        timer.arm(deadline_s)
        try:
            await waiter
        finally:
            self._waiter = None
            if not waiter.done() or waiter.cancelled():
                timer.disarm()

    def _on_expiry(self) -> None:
        if self._timer is None or self._timer.consume() == 0:
            # Re-arming resets the kernel's expiry count, so a readiness report from before the
            # re-arm reads nothing: a stale wake-up, not the current deadline.
            return
        waiter = self._waiter
        if waiter is not None and not waiter.done():
            waiter.set_result(None)

    def _detach(self) -> None:
        if self._loop is not None and self._timer is not None and not self._loop.is_closed():
            self._loop.remove_reader(self._timer.fd)
        self._loop = None

    def close(self) -> None:
        """Unregister from the event loop and close the timerfd (idempotent)."""
        self._detach()
        if self._timer is not None:
            self._timer.close()
            self._timer = None


_realtime_warned = False


def request_realtime_priority(priority: int = 50) -> bool:
    """Ask the OS to run this process under SCHED_FIFO at ``priority`` (1–99).

    Returns True when granted. Without the privilege (the usual case outside a tuned robot PC)
    it logs one warning per process and returns False; the loop still runs, with more jitter.
    """
    global _realtime_warned  # noqa: PLW0603 - the warn-once latch is process-wide by nature
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError) as exc:
        if not _realtime_warned:
            logger.warning(
                "SCHED_FIFO priority %d not granted (%s); running with normal scheduling",
                priority,
                exc,
            )
            _realtime_warned = True
        return False
    logger.info("running under SCHED_FIFO priority %d", priority)
    return True
