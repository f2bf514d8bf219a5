"""The robot link's typed messages (DESIGN.md §3), shared by the controller and the backend.

One WebSocket per controller, dialled out by the controller with its robot token. Every frame
is one JSON object with a ``type`` field naming the message; unknown types, unknown fields and
out-of-range values are refused by ``parse_controller_message`` / ``parse_backend_message``
with a ``LinkProtocolError`` whose text names the problem, so a malformed message is answered
with an ``error`` message and never crashes either side.

Session ids travel as strings (the backend's integer ids are sent as their decimal text; the
controller's ``SessionSpec.session_id`` pattern allows both).

Nothing is lost: ``telemetry``, ``event`` and ``summary`` messages carry a per-session sequence
number per stream and are journaled by the controller before they are sent; the backend
ingests them idempotently on (session id, stream, seq) and answers with ``ack``; after a
reconnect the controller resends everything not yet acknowledged.

controller → backend: ``hello``, ``status``, ``telemetry``, ``event``, ``summary``, ``error``.
backend → controller: ``start``, ``set_params``, ``pause``, ``resume``, ``stop``, ``reverse``,
``estop``, ``reset``, ``ack``, ``error``.
"""

from __future__ import annotations

import base64
import binascii
from typing import Annotated, Final, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, RootModel, ValidationError

from controller.fpvc import FPVCParams
from controller.session import SessionSpec
from controller.telemetry import COLUMN_NAMES, TelemetryChunk, TelemetryError

PROTOCOL_VERSION: Final = 1
"""Bumped on any incompatible change; ``hello`` carries it and the backend refuses a mismatch."""

MAX_MESSAGE_BYTES: Final = 1 << 20
"""Largest frame either side accepts (a 100 ms telemetry chunk is ~20 kB)."""

MAX_CHUNK_SAMPLES: Final = 5000
"""Largest telemetry chunk in samples (10 s at 500 Hz)."""

SessionId = Annotated[
    str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9][A-Za-z0-9._:-]*$")
]
RequestId = Annotated[str, Field(min_length=1, max_length=64)]
Seq = Annotated[int, Field(ge=0, le=2**62)]
Tick = Annotated[int, Field(ge=0, le=2**62)]
Vec3Model = tuple[float, float, float]

_MESSAGE: Final = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


class LinkProtocolError(ValueError):
    """A frame that is not a valid link message; the text names the problem."""


class _Message(BaseModel):
    model_config = _MESSAGE


# -- controller → backend -------------------------------------------------------------------


class DeviceReport(_Message):
    """What the robot reports of itself: its device file's name, version, geometry and caps."""

    name: str = Field(max_length=200)
    version: str = Field(max_length=100)
    driver: Literal["sim", "modbus", "canopen"]
    geometry: dict[str, float] = Field(description="Geometry fields in mm (DESIGN.md §5).")
    limits: dict[str, float] = Field(description="HardLimits fields, units in their names.")
    seat: dict[str, float] | None = Field(
        default=None, description="Seat fields in mm (the default hip position), if described."
    )


class Hello(_Message):
    """First message after connecting; ``unfinished_sessions`` lists sessions whose streams
    still have unacknowledged items in the controller's journal."""

    type: Literal["hello"] = "hello"
    protocol_version: int = Field(ge=1)
    software_version: str = Field(max_length=100)
    device: DeviceReport
    state: str = Field(max_length=32, description="Controller state name (controller.states).")
    session_id: SessionId | None = None
    unfinished_sessions: list[SessionId] = Field(default_factory=list, max_length=1000)
    view_port: int | None = Field(
        default=None,
        ge=1,
        le=65535,
        description="TCP port of the robot's viser view on 127.0.0.1 (None: no view); the "
        "backend proxies it to signed-in users under /robots/{id}/view/.",
    )


class Status(_Message):
    """Periodic (1–10 Hz) state of the controller, for the dashboard's robot list and banners."""

    type: Literal["status"] = "status"
    state: str = Field(max_length=32)
    phase: str | None = Field(default=None, max_length=32)
    session_id: SessionId | None = None
    tick: Tick
    time_s: float
    pedal_mm: Vec3Model
    error_mm: float
    speed_mm_s: float
    mcf_n: float
    cycles: int = Field(ge=0)
    overruns: int = Field(ge=0)
    dropped_samples: int = Field(ge=0)
    executed: list[RequestId] = Field(
        default_factory=list,
        max_length=32,
        description="Request ids of the emergency stops the loop has carried out since the "
        "previous status: the confirmation of a stop even when another client's reset has "
        "already moved the robot on (then ``state`` is where it is now).",
    )


class Telemetry(_Message):
    """About 100 ms of samples, column by column: each value is the base64 of the column's
    little-endian array in the dtype of ``controller.telemetry.TELEMETRY_COLUMNS``."""

    type: Literal["telemetry"] = "telemetry"
    session_id: SessionId
    seq: Seq
    first_tick: Tick
    n_samples: int = Field(ge=1, le=MAX_CHUNK_SAMPLES)
    columns: dict[str, str]

    @classmethod
    def from_chunk(cls, chunk: TelemetryChunk) -> Telemetry:
        """Wrap a chunk of the controller's telemetry buffer for the wire."""
        return cls(
            session_id=chunk.session_id,
            seq=chunk.seq,
            first_tick=chunk.first_tick,
            n_samples=chunk.n_samples,
            columns={
                name: base64.b64encode(chunk.columns[name]).decode("ascii") for name in COLUMN_NAMES
            },
        )

    def to_chunk(self) -> TelemetryChunk:
        """Decode the columns; raises LinkProtocolError naming a missing, unknown, non-base64
        or wrongly sized column."""
        columns: dict[str, bytes] = {}
        for name, text in self.columns.items():
            try:
                columns[name] = base64.b64decode(text, validate=True)
            except (binascii.Error, ValueError) as exc:
                raise LinkProtocolError(f"telemetry: columns.{name} is not base64") from exc
        try:
            return TelemetryChunk(
                self.session_id, self.seq, self.first_tick, self.n_samples, columns
            )
        except TelemetryError as exc:
            raise LinkProtocolError(f"telemetry: {exc}") from exc


class ParameterChange(_Message):
    """A parameter change the loop applied at a tick boundary."""

    before: FPVCParams
    after: FPVCParams
    source: Literal["web", "viser", "api", "controller"]
    changed_by: str | None = Field(default=None, max_length=100)
    request_id: RequestId | None = None


class SafetyEventReport(_Message):
    """A safety supervisor trigger as the session record keeps it."""

    kind: str = Field(max_length=64)
    value: float | None = None
    threshold: float | None = None
    message: str = Field(max_length=500)


class SegmentReport(_Message):
    """A segment of a segmented program began (``controller.session.SegmentSpec``)."""

    index: int = Field(ge=0, le=1000)
    training: Literal["passive", "active_assisted", "active"]
    direction: Literal["ccw", "cw"] | None = None
    label: str = Field(default="", max_length=60)


class DirectionReport(_Message):
    """A MOTomed session's direction reversed (after a therapist's request or a spasm)."""

    direction: Literal["ccw", "cw"]
    cause: Literal["therapist", "spasm"]
    request_id: RequestId | None = Field(
        default=None, description="The reversal request it carried out (cause therapist)."
    )


class Event(_Message):
    """A state change, an applied parameter change, a safety event, the start of a program
    segment or a change of direction, in tick order."""

    type: Literal["event"] = "event"
    session_id: SessionId | None = None
    seq: Seq
    tick: Tick
    time_s: float
    kind: Literal["state", "parameter_change", "safety", "segment", "direction"]
    state: str | None = Field(default=None, max_length=32)
    previous_state: str | None = Field(default=None, max_length=32)
    parameter_change: ParameterChange | None = None
    safety: SafetyEventReport | None = None
    segment: SegmentReport | None = None
    direction: DirectionReport | None = None
    by: str | None = Field(
        default=None, max_length=100,
        description="state, direction: the authenticated user whose pause, resume, stop, "
        "e-stop, reset or reversal caused it (None: the controller's own decision)",
    )  # fmt: skip


class SummaryReport(_Message):
    """End-of-session figures; features are on the Kalman-filtered MCF of the active phase
    (None when it has fewer than two samples: a feature is never a made-up number)."""

    final_state: str = Field(max_length=32)
    reason: str = Field(max_length=200, description="Why the session ended.")
    duration_s: float = Field(ge=0.0, description="Wall time, s (the same as wall_s).")
    wall_s: float | None = Field(
        default=None, ge=0.0, description="Start to close, s, pauses and passive phases included."
    )
    active_s: float | None = Field(
        default=None, ge=0.0, description="Running time of the active phase, s, pauses excluded."
    )
    cycles: int = Field(ge=0)
    distance_mm: float = Field(ge=0.0)
    mean_speed_mm_s: float = Field(ge=0.0)
    rms_error_mm: float = Field(ge=0.0)
    mav_n: float | None = Field(default=None, ge=0.0)
    rms_n: float | None = Field(default=None, ge=0.0)
    var_n2: float | None = Field(default=None, ge=0.0)
    var_mean_removed_n2: float | None = Field(default=None, ge=0.0)
    zc: int | None = Field(default=None, ge=0)
    n_samples: int = Field(ge=0)
    first_tick: Tick | None = None
    last_tick: Tick | None = None
    telemetry_chunks: int = Field(ge=0, description="Telemetry messages sent: seq 0..n-1.")
    events: int = Field(ge=0, description="Event messages sent: seq 0..n-1.")
    dropped_samples: int = Field(ge=0)
    approach_s: float | None = Field(
        default=None,
        ge=0.0,
        description="Running time of the approach to the path's start, s "
        "(None: the session had none).",
    )
    approach_from_mm: Vec3Model | None = Field(
        default=None, description="Where the approach began: the pedal, {O-XYZ} mm."
    )
    approach_to_mm: Vec3Model | None = Field(
        default=None, description="Where it ended: the path's start, {O-XYZ} mm."
    )


class Summary(_Message):
    type: Literal["summary"] = "summary"
    session_id: SessionId
    summary: SummaryReport


class Error(_Message):
    """A refusal: the message named by ``request_id`` (or the last frame) was not carried out."""

    type: Literal["error"] = "error"
    request_id: RequestId | None = None
    reason: str = Field(max_length=1000)


# -- backend → controller -------------------------------------------------------------------


class Start(_Message):
    type: Literal["start"] = "start"
    request_id: RequestId
    spec: SessionSpec


class SetParams(_Message):
    type: Literal["set_params"] = "set_params"
    request_id: RequestId
    session_id: SessionId
    params: FPVCParams
    source: Literal["web", "viser", "api"] = "web"
    changed_by: str | None = Field(default=None, max_length=100)


class _SessionCommand(_Message):
    request_id: RequestId
    session_id: SessionId | None = None
    by: str | None = Field(
        default=None, max_length=100, description="The authenticated user who asked."
    )


class Pause(_SessionCommand):
    type: Literal["pause"] = "pause"


class Resume(_SessionCommand):
    type: Literal["resume"] = "resume"


class Stop(_SessionCommand):
    type: Literal["stop"] = "stop"


class Reverse(_SessionCommand):
    """Reverse a running MOTomed session through a controlled stop."""

    type: Literal["reverse"] = "reverse"


class EStop(_SessionCommand):
    type: Literal["estop"] = "estop"


class Reset(_SessionCommand):
    """Clears a latched fault or e-stop; never moves the robot."""

    type: Literal["reset"] = "reset"
    by: str = Field(min_length=1, max_length=100, description="The authenticated user.")


class Ack(_Message):
    """The backend stored everything of ``stream`` up to and including ``seq``."""

    type: Literal["ack"] = "ack"
    session_id: SessionId
    stream: Literal["telemetry", "event", "summary"]
    seq: Seq


ControllerMessage = Annotated[
    Hello | Status | Telemetry | Event | Summary | Error, Field(discriminator="type")
]
BackendMessage = Annotated[
    Start | SetParams | Pause | Resume | Stop | Reverse | EStop | Reset | Ack | Error,
    Field(discriminator="type"),
]


class _ControllerFrame(RootModel[ControllerMessage]):
    pass


class _BackendFrame(RootModel[BackendMessage]):
    pass


def parse_controller_message(frame: str | bytes) -> ControllerMessage:
    """Validate one frame sent by a controller; raises LinkProtocolError with the reason."""
    return _parse(_ControllerFrame, frame).root


def parse_backend_message(frame: str | bytes) -> BackendMessage:
    """Validate one frame sent by the backend; raises LinkProtocolError with the reason."""
    return _parse(_BackendFrame, frame).root


def encode(message: BaseModel) -> str:
    """The JSON text of a message, as sent on the link."""
    return message.model_dump_json()


def _parse(frame_model: type[FrameT], frame: str | bytes) -> FrameT:
    if len(frame) > MAX_MESSAGE_BYTES:
        raise LinkProtocolError(
            f"message of {len(frame)} bytes exceeds the limit of {MAX_MESSAGE_BYTES}"
        )
    try:
        return frame_model.model_validate_json(frame)
    except ValidationError as exc:
        raise LinkProtocolError(_describe(exc)) from exc


FrameT = TypeVar("FrameT", _ControllerFrame, _BackendFrame)


def _describe(exc: ValidationError) -> str:
    parts = []
    for error in exc.errors()[:5]:
        where = ".".join(str(part) for part in error["loc"]) or "message"
        parts.append(f"{where}: {error['msg']}")
    return "; ".join(parts)
