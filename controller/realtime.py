"""The real-time set-up of the control loop's thread: priority, memory, CPU, garbage collector.

``prepare_realtime`` does what a tuned robot PC allows and warns (once each) about the rest:

- SCHED_FIFO for the calling thread (``clock.request_realtime_priority``);
- ``mlockall(MCL_CURRENT | MCL_FUTURE)``, so no page of the process is ever paged out or
  faulted in lazily during a tick (refused without CAP_IPC_LOCK beyond ``ulimit -l``);
- optional CPU affinity of the calling thread (``helrr controller --cpu N``); threads and
  processes started before it (the view, the journal's writer) keep every CPU, and with the
  loop in a process of its own the companion keeps itself and what it starts off that CPU
  (``keep_off_cpu``), so that the loop's CPU is the loop's alone;
- the garbage collector frozen and disabled (``TickGc``): everything allocated at start-up
  moves to the permanent generation, and collections run only between ticks, in the slack
  before the next deadline, from ``RealClock``'s ``between_ticks`` hook.

All of it applies to the process or thread that calls it, so it is called in the loop's own
thread once the companions that must keep normal priority are running.
"""

from __future__ import annotations

import ctypes
import dataclasses
import gc
import logging
import os
import sys
import time
from collections.abc import Callable
from typing import Final

from controller.clock import request_realtime_priority

logger = logging.getLogger(__name__)

MCL_CURRENT: Final = 1
MCL_FUTURE: Final = 2

DEFAULT_GC_MIN_SLACK_S: Final = 0.0008
"""``TickGc`` collects only when at least this long is left before the next deadline (s):
a young-generation collection costs 10–40 µs here, an older one up to a few hundred µs
(docs/realtime.md), so 0.8 ms leaves room for the spin window as well."""

DEFAULT_GC_FORCE_FACTOR: Final = 50
"""Bound on a loop that never has slack: once this many times the young generation's
threshold of allocations waits, ``TickGc`` collects the young generation regardless."""

SIMULATOR_PRIORITY: Final = 49
"""SCHED_FIFO priority of the device and drive simulators (``helrr robot drive-sim``,
``python -m controller.robot.device_sim``): one below the control loop's (50, the default of
``prepare_realtime``), as a drive's firmware never waits for the PC, and never above it."""

_warned: set[str] = set()


def _warn_once(key: str, message: str, *args: object) -> None:
    if key not in _warned:
        _warned.add(key)
        logger.warning(message, *args)


def _mlockall(flags: int) -> int:
    """``mlockall(flags)``: 0 on success, else the errno."""
    libc = ctypes.CDLL(None, use_errno=True)
    mlockall = libc.mlockall
    mlockall.argtypes = (ctypes.c_int,)
    mlockall.restype = ctypes.c_int
    return 0 if mlockall(flags) == 0 else ctypes.get_errno()


def lock_memory() -> bool:
    """Lock every current and future page of the process in RAM; False (warned once) when the
    OS refuses (no CAP_IPC_LOCK and the process is larger than ``ulimit -l``, or not Linux)."""
    if not sys.platform.startswith("linux"):
        _warn_once("mlock", "mlockall is Linux only; memory stays pageable")
        return False
    err = _mlockall(MCL_CURRENT | MCL_FUTURE)
    if err:
        _warn_once(
            "mlock",
            "mlockall refused (%s); memory stays pageable (needs CAP_IPC_LOCK or a larger "
            "ulimit -l)",
            os.strerror(err),
        )
        return False
    logger.info("all current and future pages locked in memory")
    return True


def pin_to_cpu(cpu: int) -> None:
    """Run the calling thread on CPU ``cpu`` only (it may lie outside the mask this process
    inherited: a companion that keeps itself off the loop's CPU starts the loop's process).

    Raises ``ValueError`` naming ``--cpu`` when the machine (or its cgroup) has no such CPU.
    """
    count = os.cpu_count() or 1
    try:
        if not 0 <= cpu < count:
            raise OSError(f"no CPU {cpu}")
        os.sched_setaffinity(0, {cpu})
    except OSError as exc:
        raise ValueError(f"--cpu must be one of this machine's CPUs 0–{count - 1} that this "
                         f"process may use, got {cpu} ({exc})") from exc  # fmt: skip
    logger.info("control loop pinned to CPU %d", cpu)


def keep_off_cpu(cpu: int) -> frozenset[int] | None:
    """Keep this process (and the threads and processes it starts from now on) off CPU
    ``cpu``, the control loop's; returns the CPUs it now runs on, or None when ``cpu`` is the
    only one it may use (nothing changes then)."""
    others = frozenset(os.sched_getaffinity(0)) - {cpu}
    if not others:
        return None
    os.sched_setaffinity(0, others)
    logger.info("CPU %d kept for the control loop; this process runs on %s", cpu, sorted(others))
    return others


@dataclasses.dataclass(slots=True)
class GcStats:
    """What ``TickGc`` did: collections per generation, the longest one (s), the collections
    put off for lack of slack and those forced by the bound."""

    collections: list[int] = dataclasses.field(default_factory=lambda: [0, 0, 0])
    longest_s: float = 0.0
    deferred: int = 0
    forced: int = 0


class TickGc:
    """Garbage collection between ticks only.

    ``start`` collects once, freezes what survived (``gc.freeze``: start-up objects are never
    scanned again) and disables the automatic collector. Called with the next deadline between
    two ticks, the object runs the collection CPython would have run by now (its own thresholds
    decide the generation) when at least ``min_slack_s`` remains before the deadline, and puts
    it off otherwise. A loop that never has slack still collects its young generation once
    ``force_factor`` times the threshold of allocations wait, so memory stays bounded. ``stop``
    re-enables the automatic collector.
    """

    def __init__(
        self,
        *,
        min_slack_s: float = DEFAULT_GC_MIN_SLACK_S,
        force_factor: int = DEFAULT_GC_FORCE_FACTOR,
        now: Callable[[], float] = time.monotonic,
    ) -> None:
        if not min_slack_s >= 0.0:
            raise ValueError(f"min_slack_s must be >= 0 s, got {min_slack_s!r}")
        if force_factor < 1:
            raise ValueError(f"force_factor must be >= 1, got {force_factor!r}")
        self.min_slack_s = min_slack_s
        self.force_factor = force_factor
        self.stats = GcStats()
        self._now = now
        self._active = False
        self._was_enabled = True

    @property
    def active(self) -> bool:
        return self._active

    def start(self) -> None:
        """Collect, freeze the survivors and take over from the automatic collector."""
        self._was_enabled = gc.isenabled()
        gc.collect()
        gc.freeze()
        gc.disable()
        self._active = True
        logger.info("garbage collector frozen after start-up (%d objects); collections run "
                    "between ticks only", gc.get_freeze_count())  # fmt: skip

    def stop(self) -> None:
        """Hand collection back to CPython (the frozen objects stay frozen)."""
        if self._active:
            self._active = False
            if self._was_enabled:
                gc.enable()

    def due(self) -> int:
        """The generation CPython's thresholds call for now, or -1 when none is due."""
        count0, count1, count2 = gc.get_count()
        threshold0, threshold1, threshold2 = gc.get_threshold()
        # CPython's own rule: the oldest generation whose count passed its threshold, once
        # the young generation's allocations passed theirs.
        if threshold0 <= 0 or count0 <= threshold0:
            return -1
        if count2 > threshold2:
            return 2
        if count1 > threshold1:
            return 1
        return 0

    def __call__(self, deadline_s: float) -> None:
        if not self._active:
            return
        generation = self.due()
        if generation < 0:
            return
        start_s = self._now()
        if deadline_s - start_s < self.min_slack_s:
            if gc.get_count()[0] < self.force_factor * gc.get_threshold()[0]:
                self.stats.deferred += 1
                return
            self.stats.forced += 1
            generation = 0
        gc.collect(generation)
        elapsed_s = self._now() - start_s
        stats = self.stats
        stats.collections[generation] += 1
        stats.longest_s = max(stats.longest_s, elapsed_s)


@dataclasses.dataclass(frozen=True, slots=True)
class RealtimeReport:
    """What ``prepare_realtime`` was granted."""

    fifo: bool
    memory_locked: bool
    cpu: int | None
    gc_frozen: bool


def prepare_realtime(
    *,
    fifo: bool = True,
    lock: bool = True,
    cpu: int | None = None,
    tick_gc: TickGc | None = None,
    priority: int = 50,
) -> RealtimeReport:
    """Apply the real-time set-up to the calling thread and process (see the module text);
    each refused part is warned about once and the loop runs on without it.

    Raises ``ValueError`` for a CPU this process may not use (nothing else is applied then).
    """
    if cpu is not None:
        pin_to_cpu(cpu)
    granted_fifo = request_realtime_priority(priority) if fifo else False
    locked = lock_memory() if lock else False
    if tick_gc is not None:
        tick_gc.start()
    return RealtimeReport(
        fifo=granted_fifo, memory_locked=locked, cpu=cpu, gc_frozen=tick_gc is not None
    )


__all__ = [
    "DEFAULT_GC_FORCE_FACTOR",
    "DEFAULT_GC_MIN_SLACK_S",
    "SIMULATOR_PRIORITY",
    "GcStats",
    "RealtimeReport",
    "TickGc",
    "keep_off_cpu",
    "lock_memory",
    "pin_to_cpu",
    "prepare_realtime",
]
