"""What the control loop tells the rest of the controller: its events and its status.

``tick``/``time_s`` of an event are the session's (tick 0 = session start) while a session is
open, else the loop's own tick; ``session_id`` says which. The loop publishes them on its
bounded event stream (``ControlLoop.events``); the link journals and sends them, the loop
process carries them across its events ring (``controller.channels``).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import Literal

from controller.features import MCFFeatures
from controller.fpvc import Direction, FPVCParams
from controller.kinematics import Vec3
from controller.safety import SafetyEvent
from controller.session import Training
from controller.states import Phase, State, Trigger

Source = Literal["web", "viser", "api", "controller"]


class PauseCause(StrEnum):
    """Why a session is paused: only a spasm pause ends by itself."""

    USER = "user"
    SPASM = "spasm"
    LINK = "link"
    JOURNAL = "journal"


@dataclass(frozen=True, slots=True)
class StateChanged:
    tick: int
    time_s: float
    session_id: str | None
    from_state: State
    to_state: State
    trigger: Trigger
    reason: str
    request_id: str | None = None
    #: The authenticated user whose request caused the change (None: the controller itself).
    by: str | None = None


@dataclass(frozen=True, slots=True)
class PhaseChanged:
    tick: int
    time_s: float
    session_id: str
    phase: Phase


@dataclass(frozen=True, slots=True)
class SegmentStarted:
    """A segment of a segmented program began at this tick (``index`` from 0).

    ``direction`` is the MOTomed direction it runs in (None for CPM, whose heading the
    patient's push and the shuttle set); ``training`` and ``label`` are the segment's."""

    tick: int
    time_s: float
    session_id: str
    index: int
    training: Training
    direction: Direction | None
    label: str


DirectionCause = Literal["therapist", "spasm"]


@dataclass(frozen=True, slots=True)
class DirectionChanged:
    """A MOTomed session's direction reversed at this tick: after the controlled stop of a
    therapist's request (``by``: who asked) or after a spasm pause (spasm response
    "reverse")."""

    tick: int
    time_s: float
    session_id: str
    direction: Direction
    cause: DirectionCause
    by: str | None = None
    request_id: str | None = None


@dataclass(frozen=True, slots=True)
class ParamsChanged:
    """An FPVC parameter change applied at this tick: before and after, and who asked."""

    tick: int
    time_s: float
    session_id: str
    before: FPVCParams
    after: FPVCParams
    source: Source
    by: str | None = None
    request_id: str | None = None


@dataclass(frozen=True, slots=True)
class RequestRejected:
    """A queued request that was no longer valid when its tick came."""

    tick: int
    time_s: float
    session_id: str | None
    request: str
    reason: str
    request_id: str | None = None


@dataclass(frozen=True, slots=True)
class SessionSummary:
    """End-of-session figures.

    Attributes:
        session_id, mode: the session.
        final_state: the state it ended in (stopped, fault or estop).
        reason: why it ended ("program complete", "stopped by request", "fault: <kind>", ...).
        duration_s: session time from start to close, s (pauses included).
        active_s: running time in the active phase, s.
        cycles: cycles completed over the whole session; active_cycles: in the active phase.
        distance_mm: pedal path length over the session; active_distance_mm: in the active
            phase, mm.
        mean_speed_mm_s: active_distance_mm / active_s (0 without an active phase), mm/s.
        rms_error_mm: RMS of the signed trajectory error over the active phase, mm.
        features: Eq. 21 features of the Kalman-filtered MCF over the active phase (None with
            fewer than two samples).
        first_tick, last_tick, samples: the telemetry recorded (session ticks).
        telemetry_chunks: chunks published (seq 0 … n − 1).
        dropped_samples: samples lost because the record queue overflowed in this session.
        spasms: spasms detected; safety_events: safety events in the session.
        overruns: ticks that started a whole period late during the session.
        final_params: the FPVC parameters in force at the end.
        approach_s: running time of the approach, s (None: the session had none).
        approach_from_mm, approach_to_mm: where the approach started (the pedal, at the first
            plan) and ended (the path's start), {O-XYZ} mm (None without an approach).
    """

    session_id: str
    mode: str
    final_state: State
    reason: str
    duration_s: float
    active_s: float
    cycles: int
    active_cycles: int
    distance_mm: float
    active_distance_mm: float
    mean_speed_mm_s: float
    rms_error_mm: float
    features: MCFFeatures | None
    first_tick: int
    last_tick: int
    samples: int
    telemetry_chunks: int
    dropped_samples: int
    spasms: int
    safety_events: int
    overruns: int
    final_params: FPVCParams
    approach_s: float | None = None
    approach_from_mm: Vec3 | None = None
    approach_to_mm: Vec3 | None = None


LoopEvent = (
    StateChanged
    | PhaseChanged
    | ParamsChanged
    | RequestRejected
    | SafetyEvent
    | SessionSummary
    | SegmentStarted
    | DirectionChanged
)


@dataclass(frozen=True, slots=True)
class LoopStatus:
    """A snapshot for status messages and the view (built on request, never per tick)."""

    state: State
    phase: Phase | None
    session_id: str | None
    tick: int
    time_s: float
    pedal_mm: Vec3
    error_mm: float
    speed_mm_s: float
    mcf_n: float
    mcf_filtered_n: float
    cycles: int
    overruns: int
    missed_deadline_streak: int
    dropped_samples: int
    link_ok: bool
    pause_cause: PauseCause | None
    params: FPVCParams | None


__all__ = [
    "DirectionCause",
    "DirectionChanged",
    "LoopEvent",
    "LoopStatus",
    "ParamsChanged",
    "PauseCause",
    "PhaseChanged",
    "RequestRejected",
    "SegmentStarted",
    "SessionSummary",
    "Source",
    "StateChanged",
]
