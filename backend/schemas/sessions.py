"""Training sessions: the plan (``SessionCreate``), status changes, live parameter changes and
the public views.

``SessionCreate`` *is* the controller's ``controller.session.SessionSpec`` (mode, trajectory,
direction, FPVC parameters, program, duration/cycle target, safety thresholds, control period)
plus who and where: the subject, the robot, and the synthetic flag. Validation is the
controller's own, so the backend can never accept a session the controller would refuse; the
values are checked against the robot's reported hard limits in the route as well.

Storage: ``trajectory`` holds the trajectory fields of its kind; ``program`` holds the program's
phases plus ``safety`` (the supervisor thresholds), ``period_s`` and, when the robot's latest
status gave the pedal's position at planning time, ``approach`` (:class:`ApproachPublic`: the
straight way from there to the path's start that the session will begin with);
``params_at_start`` and ``params_current`` hold ``FPVCParams``. :func:`session_spec` rebuilds
the controller's spec.
"""

from __future__ import annotations

import datetime as dt
import math
from typing import Annotated, Any, Final, Literal

from pydantic import ConfigDict, Field, field_validator, model_validator
from pydantic.json_schema import SkipJsonSchema

from backend.models import (
    ParameterSource,
    SessionDirection,
    SessionMode,
    SessionStatus,
    TrainingSession,
)
from backend.schemas.common import ChangeModel, RequestModel, ResponseModel, refuse_loose_json_types
from backend.session_summary import with_times
from controller.approach import ApproachPlan
from controller.fpvc import PRESETS, FPVCParams
from controller.session import (
    CIRCLE_FIELDS,
    LINE_FIELDS,
    LegSpec,
    ProgramSpec,
    RomSpec,
    SafetyConfig,
    SegmentSpec,
    SessionSpec,
    TrajectorySpec,
)

MAX_DB_ID: Final = 2**31 - 1
DbId = Annotated[int, Field(ge=1, le=MAX_DB_ID)]

#: Status changes a session may make; "any state → fault" holds for the live ones only, and
#: the three ends are final.
SESSION_TRANSITIONS: Final[dict[SessionStatus, frozenset[SessionStatus]]] = {
    "planned": frozenset({"running", "aborted"}),
    "running": frozenset({"paused", "completed", "aborted", "fault"}),
    "paused": frozenset({"running", "completed", "aborted", "fault"}),
    "completed": frozenset(),
    "aborted": frozenset(),
    "fault": frozenset(),
}
ENDED_STATUSES: Final[frozenset[SessionStatus]] = frozenset({"completed", "aborted", "fault"})
LIVE_STATUSES: Final[frozenset[SessionStatus]] = frozenset({"planned", "running", "paused"})

TargetStatus = Literal["running", "paused", "completed", "aborted", "fault"]


class LegSetup(RequestModel):
    """The patient's leg as set up for this session; what is left out comes from the subject
    (thigh and calf lengths, range-of-motion limits) and the robot (its seat), see
    ``backend.session_leg``."""

    hip_mm: tuple[float, float] | None = Field(
        default=None,
        description="The hip joint (Y, Z), mm in the robot frame, measured at set-up (null: "
        "the default from the subject's height and the robot's seat).",
    )
    ankle_offset_mm: tuple[float, float] | None = Field(
        default=None,
        description="The ankle relative to the pedal centre (Y, Z), mm (null: straight above "
        "it at 0.039 × the subject's height).",
    )
    rom: RomSpec | None = Field(
        default=None,
        description="Range-of-motion limits for this session, ° (null: the subject's, or the "
        "clinical norms where the subject has none).",
    )

    @field_validator("hip_mm", "ankle_offset_mm")
    @classmethod
    def _finite_pair(cls, value: tuple[float, float] | None) -> tuple[float, float] | None:
        if value is not None and not all(math.isfinite(c) and abs(c) <= 5000.0 for c in value):
            raise ValueError("must be two finite coordinates within ±5000 mm")
        return value


class SessionCreate(SessionSpec):
    """A session to plan: the controller's session spec plus subject, robot and flags.

    ``session_id`` of the spec is assigned by the backend (the new row's id) and cannot be sent.
    ``leg`` is the set-up of the patient's leg (``LegSetup``); the backend completes it into
    the controller's ``LegSpec`` from the subject and the robot.
    """

    session_id: SkipJsonSchema[None] = Field(default=None, exclude=True)  # type: ignore[assignment]
    leg: LegSetup | None = Field(  # type: ignore[assignment]
        default=None,
        description="The leg's set-up (null: everything from the subject and the robot's seat).",
    )
    subject_id: DbId
    robot_id: DbId | None = Field(
        default=None, description="the robot to run it on; None to assign later"
    )
    synthetic: bool = Field(
        default=False, description="a simulated session with a virtual patient, not a person"
    )

    @model_validator(mode="before")
    @classmethod
    def _strict_numbers(cls, data: object) -> object:
        # The controller's spec converts leniently ("12" → 12.0); a request must not.
        return refuse_loose_json_types(cls, data)


def trajectory_json(trajectory: TrajectorySpec) -> dict[str, Any]:
    """The trajectory's own fields (those of the other kind are left out, as the spec wants)."""
    foreign = LINE_FIELDS if trajectory.kind == "circle" else CIRCLE_FIELDS
    return trajectory.model_dump(mode="json", exclude=set(foreign))


def program_json(
    program: ProgramSpec,
    safety: SafetyConfig,
    period_s: float,
    approach: dict[str, Any] | None = None,
    leg: LegSpec | None = None,
    *,
    segments: tuple[SegmentSpec, ...] = (),
) -> dict[str, Any]:
    """What the ``program`` column holds: the phases, ``safety``, ``period_s``, the planned
    ``approach`` (:func:`approach_json`) when there is one, the patient's ``leg`` (the
    controller's ``LegSpec``) when there is one and the ``segments`` of a segmented program."""
    data = {
        **program.model_dump(mode="json"),
        "safety": safety.model_dump(mode="json"),
        "period_s": period_s,
    }
    if approach is not None:
        data["approach"] = approach
    if leg is not None:
        data["leg"] = leg.model_dump(mode="json")
    if segments:
        data["segments"] = [segment.model_dump(mode="json") for segment in segments]
    return data


class ApproachPublic(ResponseModel):
    """The approach planned with the session: from where the pedal stood (the robot's latest
    status) to the path's start, straight, checked against the robot's reach and strokes.

    The controller plans it again from where the pedal stands when the session starts; what it
    ran is in the summary (``approach_s``, ``approach_from_mm``, ``approach_to_mm``).
    """

    from_mm: tuple[float, float, float] = Field(description="The pedal, {O-XYZ} mm.")
    to_mm: tuple[float, float, float] = Field(description="The path's start, {O-XYZ} mm.")
    length_mm: float = Field(description="Length of the straight approach, mm.")
    speed_mm_s: float = Field(description="Its cruise speed (program.approach_speed_mm_s), mm/s.")
    duration_s: float = Field(description="Its planned time, ramps included, s.")
    planned_at: dt.datetime | None = Field(
        default=None, description="When the pedal's position was read (planning time)."
    )


def approach_json(plan: ApproachPlan, planned_at: dt.datetime) -> dict[str, Any]:
    """The ``approach`` entry of the ``program`` column (the fields of :class:`ApproachPublic`)."""
    return ApproachPublic(
        from_mm=plan.from_mm,
        to_mm=plan.to_mm,
        length_mm=plan.length_mm,
        speed_mm_s=plan.profile.speed_mm_s,
        duration_s=plan.duration_s,
        planned_at=planned_at,
    ).model_dump(mode="json")


def session_spec(row: TrainingSession, *, params: dict[str, Any] | None = None) -> SessionSpec:
    """The controller's spec of a stored session (current parameters unless ``params``).

    Raises ``pydantic.ValidationError`` if the stored values no longer validate.
    """
    program = dict(row.program)
    program.pop("approach", None)
    leg = program.pop("leg", None)
    safety = program.pop("safety", {})
    period_s = program.pop("period_s", 0.002)
    segments = program.pop("segments", [])
    data: dict[str, Any] = {
        "session_id": str(row.id),
        "mode": row.mode,
        "trajectory": row.trajectory,
        "params": row.params_current if params is None else params,
        "program": program,
        # A segmented program's duration_target_s is the segments' total, not an active phase.
        "duration_s": None if segments else row.duration_target_s,
        "cycle_target": row.cycle_target,
        "safety": safety,
        "period_s": period_s,
        "segments": segments,
    }
    if row.direction is not None:
        data["direction"] = row.direction
    if leg is not None:
        data["leg"] = leg
    return SessionSpec.model_validate(data)


class SessionUpdate(ChangeModel):
    """A change of a session: its ``status`` (planned → running/aborted; running →
    paused/completed/aborted/fault; paused → running/completed/aborted/fault) with an optional
    ``reason``, and/or, while it is planned, the robot it will run on (``robot_id``; null
    unassigns). ``{}`` (or a ``reason`` alone) is 422."""

    clearable = frozenset({"robot_id"})
    qualifiers = frozenset({"reason"})

    status: TargetStatus | None = None
    reason: str | None = Field(default=None, max_length=500)
    robot_id: DbId | None = None


def _presets_enum(schema: dict[str, Any]) -> None:
    for arm in schema.get("anyOf", [schema]):
        if arm.get("type") == "string":
            arm["enum"] = list(PRESETS)


def _fpvc_fields(schema: dict[str, Any]) -> None:
    # The names and values FPVCParams takes, as its own schema states them (the route merges
    # them over the session's current values and validates the result).
    fpvc = FPVCParams.model_json_schema()
    schema["properties"] = fpvc["properties"]
    schema["additionalProperties"] = False


class ParameterChangeIn(RequestModel):
    """A live FPVC parameter change: ``preset`` (a named parameter set) and/or ``params`` (the
    fields to change, e.g. ``{"f_i_n": 12}``), applied over the session's current values."""

    preset: str | None = Field(
        default=None,
        description=f"one of {', '.join(PRESETS)}",
        json_schema_extra=_presets_enum,
    )
    params: dict[str, Any] = Field(
        default_factory=dict,
        max_length=32,
        description="FPVCParams fields to change",
        json_schema_extra=_fpvc_fields,
    )

    @field_validator("preset")
    @classmethod
    def _known_preset(cls, preset: str | None) -> str | None:
        if preset is not None and preset not in PRESETS:
            raise ValueError(f"unknown preset {preset!r}; known: {', '.join(PRESETS)}")
        return preset

    @classmethod
    def complete_json_schema(cls, schema: dict[str, Any]) -> None:
        """A change names a preset or at least one parameter."""
        schema["anyOf"] = [
            {"required": ["preset"], "properties": {"preset": {"enum": list(PRESETS)}}},
            {"required": ["params"], "properties": {"params": {"minProperties": 1}}},
        ]

    @model_validator(mode="after")
    def _changes_something(self) -> ParameterChangeIn:
        if self.preset is None and not self.params:
            raise ValueError("nothing to change: give a preset or params")
        return self


class SessionPublic(ResponseModel):
    id: int
    subject_id: int
    subject_code: str
    robot_id: int | None
    robot_name: str | None
    therapist_id: int
    mode: SessionMode
    trajectory: dict[str, Any]
    direction: SessionDirection | None
    program: dict[str, Any]
    leg: LegSpec | None = Field(
        default=None,
        description="The patient's leg model and range-of-motion limits the plan was checked "
        "against (None: no leg model — the subject has no leg measurements or the hip's "
        "position is unknown).",
    )
    approach: ApproachPublic | None = Field(
        default=None,
        description="The approach planned from the pedal's position at planning time (None: "
        "the robot had not reported where the pedal stands).",
    )
    segments: list[SegmentSpec] = Field(
        default_factory=list,
        description="The program's segments in order (empty: the classic warm-up → active → "
        "cool-down program).",
    )
    params_at_start: dict[str, Any]
    params_current: dict[str, Any]
    duration_target_s: float | None = Field(
        description="The planned running time, s: the active phase's duration_s, or the "
        "segments' total (None: the session ends on its cycle target)."
    )
    cycle_target: int | None
    status: SessionStatus
    synthetic: bool
    created_at: dt.datetime
    started_at: dt.datetime | None
    ended_at: dt.datetime | None
    n_samples: int
    first_tick: int | None
    last_tick: int | None
    checksum: str | None
    telemetry_complete: bool | None
    has_summary: bool
    has_questionnaire: bool

    @classmethod
    def build(
        cls,
        row: TrainingSession,
        *,
        subject_code: str,
        robot_name: str | None,
        has_questionnaire: bool,
    ) -> SessionPublic:
        """The public view of a session row and the names it refers to."""
        return cls(
            id=row.id,
            subject_id=row.subject_id,
            subject_code=subject_code,
            robot_id=row.robot_id,
            robot_name=robot_name,
            therapist_id=row.therapist_id,
            mode=row.mode,
            trajectory=row.trajectory,
            direction=row.direction,
            program=row.program,
            leg=row.program.get("leg"),
            approach=row.program.get("approach"),
            segments=row.program.get("segments", []),
            params_at_start=row.params_at_start,
            params_current=row.params_current,
            duration_target_s=row.duration_target_s,
            cycle_target=row.cycle_target,
            status=row.status,
            synthetic=row.synthetic,
            created_at=row.created_at,
            started_at=row.started_at,
            ended_at=row.ended_at,
            n_samples=row.n_samples,
            first_tick=row.first_tick,
            last_tick=row.last_tick,
            checksum=row.checksum,
            telemetry_complete=row.telemetry_complete,
            has_summary=row.summary is not None,
            has_questionnaire=has_questionnaire,
        )


class SessionsPublic(ResponseModel):
    items: list[SessionPublic]
    count: int


class SessionSummaryPublic(ResponseModel):
    """The end-of-session summary (features of the filtered MCF, distance, cycles …) as the
    controller reported it, with the stored telemetry's completeness and checksum."""

    session_id: int
    status: SessionStatus
    summary: dict[str, Any] | None
    n_samples: int
    first_tick: int | None
    last_tick: int | None
    checksum: str | None
    telemetry_complete: bool | None


class ParameterChangePublic(ResponseModel):
    id: int
    session_id: int
    tick: int
    time_s: float
    before: dict[str, Any]
    after: dict[str, Any]
    source: ParameterSource
    changed_by_id: int | None
    created_at: dt.datetime


class ParameterChangesPublic(ResponseModel):
    items: list[ParameterChangePublic]
    count: int


class SessionSummaryIn(RequestModel):
    """The controller's end-of-session summary (``POST /robot/sessions/{id}/summary``).

    Features are of the active phase's Kalman-filtered MCF (Eq. 21); a feature the controller
    could not compute (e.g. no active samples) is null. ``first_tick``, ``last_tick`` and
    ``n_samples`` state the telemetry it sent, so that a missing tail is detected.

    Times: ``wall_s`` from start to close (pauses and passive phases included), ``active_s``
    the active phase's running time (pauses excluded). ``duration_s`` is the wall time under
    its old name: send either (both only if equal). A summary is written once (409 when a
    second one differs; see ``backend.session_summary``).
    """

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    duration_s: float | None = Field(
        default=None, ge=0.0, description="wall time, s: the same as wall_s (its old name)"
    )
    wall_s: float | None = Field(
        default=None, ge=0.0, description="start to close, s, pauses and passive phases included"
    )
    active_s: float | None = Field(
        default=None, ge=0.0, description="running time of the active phase, s, pauses excluded"
    )
    cycles: int | None = Field(default=None, ge=0, description="completed cycles")
    distance_mm: float | None = Field(default=None, ge=0.0, description="pedal path length, mm")
    mean_speed_mm_s: float | None = Field(default=None, ge=0.0, description="mean pedal speed")
    rms_error_mm: float | None = Field(default=None, ge=0.0, description="RMS trajectory error")
    mav_n: float | None = Field(default=None, ge=0.0, description="MAV of the filtered MCF, N")
    rms_n: float | None = Field(default=None, ge=0.0, description="RMS of the filtered MCF, N")
    var_n2: float | None = Field(default=None, ge=0.0, description="VAR as printed, N²")
    var_mean_removed_n2: float | None = Field(
        default=None, ge=0.0, description="mean-removed variance, N²"
    )
    zc: int | None = Field(default=None, ge=0, description="zero crossings above threshold")
    dropped_samples: int = Field(default=0, ge=0, description="samples the controller lost")
    first_tick: int | None = Field(default=None, ge=0, le=2**62, description="first tick sent")
    last_tick: int | None = Field(default=None, ge=0, le=2**62, description="last tick sent")
    n_samples: int | None = Field(default=None, ge=0, description="samples sent")

    @model_validator(mode="after")
    def _tick_order(self) -> SessionSummaryIn:
        if (
            self.first_tick is not None
            and self.last_tick is not None
            and self.last_tick < self.first_tick
        ):
            raise ValueError("last_tick must not be before first_tick")
        with_times(self.model_dump(include={"duration_s", "wall_s", "active_s"}))
        return self
