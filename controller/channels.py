"""What crosses between the loop process and its companion, and the rings it crosses by.

Loop → companion (each an ``SpscRing`` the loop pushes into and never waits on):

- ``telemetry``: every ``TelemetryChunk`` of the record queue, in order;
- ``events``: every ``LoopEvent`` (state and phase changes, parameter changes, rejections,
  safety events, summaries), then the answers to commands: ``CommandAck`` (the tick that took
  it) and ``CommandRefused`` (the loop's method refused it at once);
- ``status``: a ``LoopReport`` every few ticks (the companion keeps the newest);
- ``lateness``: a histogram of every tick's start after its deadline (10 µs bins), counted by
  the loop in shared memory, for the benches and for anyone watching the loop's timing.

Companion → loop: ``commands``, a bounded ring of ``LoopCommand`` the loop takes between ticks
(what it takes is applied at the next tick), and in ``counters`` the e-stop count, which no full
queue can hold back, and the companion's heartbeat; the loop writes its own heartbeat, the
e-stops it has carried out and its pid there.

Messages are pickled: a chunk is a few hundred bytes of header around its column bytes, and
events, commands and reports are rare or small (a report every ``STATUS_EVERY_TICKS``).
"""

from __future__ import annotations

import copyreg
import pickle
from dataclasses import dataclass
from typing import Final, Literal

from controller.fpvc import FPVCParams
from controller.loop_events import LoopEvent, LoopStatus, Source
from controller.ring import SharedCounters, SpscRing
from controller.safety import Kind, SafetyEvent
from controller.session import SessionSpec
from controller.telemetry import TelemetryChunk

TELEMETRY_RING_BYTES: Final = 8 << 20
"""≈ 80 s of 500 Hz telemetry (a 50-sample chunk pickles to ≈ 10 KB)."""
EVENTS_RING_BYTES: Final = 1 << 20
STATUS_RING_BYTES: Final = 256 << 10
COMMANDS_RING_BYTES: Final = 1 << 20
STATUS_EVERY_TICKS: Final = 8
"""A status report every this many ticks (62 Hz at 500 Hz: the view's 60 Hz and more)."""

# Slots of ``LoopChannels.counters``; each is written by one side only.
COMPANION_BEAT: Final = 0
"""companion → loop: incremented every ``companion_beat_s``."""
ESTOP_REQUESTS: Final = 1
"""companion → loop: e-stops requested so far."""
LOOP_BEAT: Final = 2
"""loop → companion: the loop tick about to run."""
ESTOPS_DONE: Final = 3
"""loop → companion: e-stop requests carried out by a tick that has run."""
LOOP_PID: Final = 4
_N_COUNTERS: Final = 8

LATENESS_BIN_S: Final = 10e-6
"""Width of a bin of the loop's lateness histogram, s."""
LATENESS_BINS: Final = 2000
"""Bins of 10 µs up to 20 ms; the last one counts everything later."""


class LatenessHistogram:
    """How late each tick started after its deadline, counted in shared memory by the loop
    (``ControlLoop(lateness=…)``, one increment per tick) and read by anyone who attaches."""

    def __init__(self, counters: SharedCounters) -> None:
        self.counters = counters
        self._words = counters.words
        self._last = len(self._words) - 1

    @classmethod
    def create(cls) -> LatenessHistogram:
        return cls(SharedCounters.create(LATENESS_BINS))

    def add(self, late_s: float) -> None:
        """Count one tick that started ``late_s`` after its deadline (s)."""
        i = int(late_s * 1e5)  # 1 / LATENESS_BIN_S
        if i < 0:
            i = 0
        elif i > self._last:
            i = self._last
        self._words[i] += 1

    def snapshot(self) -> list[int]:
        """The counts now, bin by bin."""
        return list(self._words)


def lateness_figures(counts: list[int], period_s: float) -> dict[str, float]:
    """Ticks, lateness p50 / p99 / max (ms, to the upper edge of the bin) and ticks later than
    1.5 T per 10,000 from histogram counts (a difference of two snapshots)."""
    total = sum(counts)
    if total == 0:
        return {"ticks": 0.0, "late_p50": 0.0, "late_p99": 0.0, "late_max": 0.0,
                "late_15_per_10k": 0.0, "overruns": 0.0}  # fmt: skip
    edges_ms = [(i + 1) * LATENESS_BIN_S * 1e3 for i in range(len(counts))]

    def percentile(q: float) -> float:
        need = q * total
        running = 0
        for i, n in enumerate(counts):
            running += n
            if running >= need:
                return edges_ms[i]
        return edges_ms[-1]

    top = max(i for i, n in enumerate(counts) if n)
    late_15 = sum(n for i, n in enumerate(counts) if i * LATENESS_BIN_S >= 1.5 * period_s)
    overruns = sum(n for i, n in enumerate(counts) if i * LATENESS_BIN_S >= period_s)
    return {
        "ticks": float(total), "late_p50": percentile(0.5), "late_p99": percentile(0.99),
        "late_max": edges_ms[top], "late_15_per_10k": late_15 * 10_000 / total,
        "overruns": float(overruns),
    }  # fmt: skip


CommandKind = Literal[
    "start", "start_when_ready", "pause", "resume", "stop", "reverse", "reset", "set_params",
    "report",
    "link_lost", "link_restored", "exit", "patient_strength", "manual_force",
]  # fmt: skip


@dataclass(frozen=True, slots=True)
class LoopCommand:
    """One request for the loop, carried out through the ``ControlLoop`` method of its kind.

    ``value`` is the patient strength (N) or the manual force (N) of the simulator's commands
    and the measured value of a ``report``; ``message``/``threshold``/``report_kind`` complete
    a ``report``.
    """

    kind: CommandKind
    request_id: str | None = None
    spec: SessionSpec | None = None
    params: FPVCParams | None = None
    source: Source = "controller"
    by: str | None = None
    report_kind: Kind | None = None
    message: str = ""
    value: float = 0.0
    threshold: float = 0.0


@dataclass(frozen=True, slots=True)
class CommandAck:
    """The loop took ``request_id`` between ticks and applied it at loop tick ``tick``; what it
    led to (a state change, a rejection) is on the event stream with the same request id."""

    request_id: str | None
    kind: CommandKind
    tick: int


@dataclass(frozen=True, slots=True)
class CommandRefused:
    """The loop's method refused the command at once (``reason``), before loop tick ``tick``."""

    request_id: str | None
    kind: CommandKind
    reason: str
    tick: int


@dataclass(frozen=True, slots=True)
class RingCounts:
    """Pushes refused because a ring was full, by ring (the loop counts; nothing waited)."""

    telemetry_full: int = 0
    events_full: int = 0
    status_full: int = 0


@dataclass(frozen=True, slots=True)
class LoopReport:
    """The loop's figures as of the end of loop tick ``ran_tick`` (``status`` and more)."""

    status: LoopStatus
    ran_tick: int
    period_s: float
    pending_session_id: str | None
    last_sample: dict[str, float | int] | None
    rings: RingCounts
    comm_errors: int


Outbound = TelemetryChunk | LoopEvent | CommandAck | CommandRefused | LoopReport


def _reduce_safety_event(event: SafetyEvent) -> tuple[type[SafetyEvent], tuple[object, ...]]:
    return SafetyEvent, (event.kind, event.value, event.threshold, event.tick, event.time_s,
                         event.message, event.action, event.session_id)  # fmt: skip


# The compiled core's frozen classes have no __setstate__ pickle could use; build them anew.
copyreg.pickle(SafetyEvent, _reduce_safety_event)


def encode(message: Outbound | LoopCommand) -> bytes:
    return pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)


def decode(data: bytes) -> object:
    # Both ends are this program, on one machine, through memory only they share.
    return pickle.loads(data)


@dataclass(frozen=True, slots=True)
class ChannelNames:
    """The shared-memory names, handed to the loop process."""

    telemetry: str
    events: str
    status: str
    commands: str
    counters: str
    lateness: str


class LoopChannels:
    """The four rings, the counters and the lateness histogram; ``create`` in the companion,
    ``attach`` in the loop."""

    def __init__(  # noqa: PLR0917 - one per ring, built only by create and attach
        self,
        telemetry: SpscRing,
        events: SpscRing,
        status: SpscRing,
        commands: SpscRing,
        counters: SharedCounters,
        lateness: LatenessHistogram,
    ) -> None:
        self.telemetry = telemetry
        self.events = events
        self.status = status
        self.commands = commands
        self.counters = counters
        self.lateness = lateness

    @classmethod
    def create(
        cls,
        *,
        telemetry_bytes: int = TELEMETRY_RING_BYTES,
        events_bytes: int = EVENTS_RING_BYTES,
        status_bytes: int = STATUS_RING_BYTES,
        commands_bytes: int = COMMANDS_RING_BYTES,
    ) -> LoopChannels:
        return cls(
            SpscRing.create(telemetry_bytes), SpscRing.create(events_bytes),
            SpscRing.create(status_bytes), SpscRing.create(commands_bytes),
            SharedCounters.create(_N_COUNTERS), LatenessHistogram.create(),
        )  # fmt: skip

    @classmethod
    def attach(cls, names: ChannelNames) -> LoopChannels:
        return cls(
            SpscRing.attach(names.telemetry), SpscRing.attach(names.events),
            SpscRing.attach(names.status), SpscRing.attach(names.commands),
            SharedCounters.attach(names.counters),
            LatenessHistogram(SharedCounters.attach(names.lateness)),
        )  # fmt: skip

    def names(self) -> ChannelNames:
        return ChannelNames(self.telemetry.name, self.events.name, self.status.name,
                            self.commands.name, self.counters.name,
                            self.lateness.counters.name)  # fmt: skip

    def close(self) -> None:
        """Release the mappings (the creating side also removes the segments)."""
        for ring in (self.telemetry, self.events, self.status, self.commands):
            ring.close()
        self.counters.close()
        self.lateness.counters.close()


__all__ = [
    "LATENESS_BINS",
    "LATENESS_BIN_S",
    "ChannelNames",
    "CommandAck",
    "CommandKind",
    "CommandRefused",
    "LatenessHistogram",
    "LoopChannels",
    "LoopCommand",
    "LoopReport",
    "RingCounts",
    "decode",
    "encode",
    "lateness_figures",
]
