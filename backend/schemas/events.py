"""Session events: what the controller reports (state changes, applied parameter changes, safety
triggers), the stored safety events and the program events (segment starts, changes of
direction).

A robot posts events in batches (``POST /robot/sessions/{id}/events``). Each event carries the
control tick and session time at which it happened. Resending a batch is harmless: a state
change to the current state, and a parameter change or safety event already stored for the same
tick (and kind), are counted as duplicates and stored once.
"""

from __future__ import annotations

import datetime as dt
import math
from typing import Annotated, Final, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    StringConstraints,
    computed_field,
    model_validator,
)

from backend.models import SessionStatus
from backend.schemas.common import MultiLineText, RequestModel, ResponseModel
from backend.schemas.sessions import TargetStatus
from backend.telemetry_store import MAX_TICK
from controller.fpvc import FPVCParams
from controller.safety_texts import describe

MAX_EVENTS_PER_BATCH: Final = 500
MAX_MESSAGE_CHARS: Final = 1000

TickNumber = Annotated[int, Field(ge=0, le=MAX_TICK, description="control tick")]
SessionTime = Annotated[
    float, Field(ge=0.0, allow_inf_nan=False, description="time since session start, s")
]
SafetyKind = Annotated[
    str,
    StringConstraints(pattern=r"^[a-z][a-z0-9_.-]*$", min_length=1, max_length=64),
]


class StateEventIn(RequestModel):
    """The controller's session state changed (e.g. it started running, paused or faulted)."""

    type: Literal["state"]
    tick: TickNumber
    time_s: SessionTime
    status: TargetStatus
    # The controller's own words (an exception's text may span lines): only what cannot be
    # stored is refused, so that a robot's report is not lost over a line break.
    reason: MultiLineText | None = Field(default=None, max_length=MAX_MESSAGE_CHARS)


class ParametersAppliedIn(RequestModel):
    """The controller applied new FPVC parameters at ``tick``."""

    type: Literal["parameters"]
    tick: TickNumber
    time_s: SessionTime
    before: FPVCParams
    after: FPVCParams


class SafetyEventIn(RequestModel):
    """A safety supervisor trigger: its kind (e.g. ``mcf_limit``, ``spasm``, ``stale_force``),
    the value that triggered and the threshold in force, in the kind's unit.

    A non-finite value (the trigger of a ``non_finite`` event, say) is stored as null and
    written into the message, since neither JSON nor SQLite keep NaN.
    """

    model_config = ConfigDict(extra="forbid", str_strip_whitespace=True, allow_inf_nan=True)

    type: Literal["safety"]
    tick: TickNumber
    time_s: SessionTime
    kind: SafetyKind
    value: float | None = None
    threshold: float | None = None
    message: MultiLineText = Field(default="", max_length=MAX_MESSAGE_CHARS)

    @model_validator(mode="after")
    def _finite(self) -> SafetyEventIn:
        notes = []
        for name in ("value", "threshold"):
            number = getattr(self, name)
            if number is not None and not math.isfinite(number):
                notes.append(f"{name} {number}")
                object.__setattr__(self, name, None)
        if notes:
            suffix = f"({', '.join(notes)})"
            object.__setattr__(
                self, "message", f"{self.message} {suffix}".strip()[:MAX_MESSAGE_CHARS]
            )
        return self


class SegmentEventIn(RequestModel):
    """A segment of the session's program began (``controller.session.SegmentSpec``)."""

    type: Literal["segment"]
    tick: TickNumber
    time_s: SessionTime
    index: int = Field(ge=0, le=1000)
    training: Literal["passive", "active_assisted", "active"]
    direction: Literal["ccw", "cw"] | None = None
    label: str = Field(default="", max_length=60)


class DirectionEventIn(RequestModel):
    """The session's direction reversed: after a therapist's request (``by``) or a spasm."""

    type: Literal["direction"]
    tick: TickNumber
    time_s: SessionTime
    direction: Literal["ccw", "cw"]
    cause: Literal["therapist", "spasm"]
    by: str | None = Field(default=None, max_length=100)


RobotEvent = Annotated[
    StateEventIn | ParametersAppliedIn | SafetyEventIn | SegmentEventIn | DirectionEventIn,
    Field(discriminator="type"),
]


class RobotEventsIn(RequestModel):
    events: list[RobotEvent] = Field(min_length=1, max_length=MAX_EVENTS_PER_BATCH)


class RobotEventsResult(ResponseModel):
    session_id: int
    stored: int
    duplicates: int
    ignored: int = Field(description="state changes of a session that had already ended")
    status: SessionStatus = Field(description="the session's status after the batch")


class SafetyTextPublic(BaseModel):
    """A safety event in plain words (``controller.safety_texts``): the UI shows these."""

    title: str
    happened: str = Field(description="What happened, for the therapist.")
    todo: str = Field(description="What to do now.")

    @classmethod
    def of(cls, kind: str) -> SafetyTextPublic:
        text = describe(kind)
        return cls(title=text.title, happened=text.happened, todo=text.todo)


class SafetyEventPublic(ResponseModel):
    id: int
    session_id: int
    tick: int
    time_s: float
    kind: str = Field(description="The technical code (controller.safety.Kind).")
    value: float | None
    threshold: float | None
    message: str = Field(description="The technical one-line figures of the trigger.")
    created_at: dt.datetime

    @computed_field  # type: ignore[prop-decorator]
    @property
    def text(self) -> SafetyTextPublic:
        """What happened and what to do, in plain words."""
        return SafetyTextPublic.of(self.kind)


class SafetyEventsPublic(ResponseModel):
    items: list[SafetyEventPublic]
    count: int


class SegmentEventPublic(ResponseModel):
    """A segment of the session's program began."""

    type: Literal["segment"]
    tick: int
    time_s: float
    index: int = Field(description="The segment's place in the program, from 0.")
    training: Literal["passive", "active_assisted", "active"]
    direction: Literal["ccw", "cw"] | None = Field(
        description="The MOTomed direction it ran in (null: CPM)."
    )
    label: str = Field(description="The therapist's name for the segment.")


class DirectionEventPublic(ResponseModel):
    """The session's direction reversed (MOTomed)."""

    type: Literal["direction"]
    tick: int
    time_s: float
    direction: Literal["ccw", "cw"] = Field(description="The direction from then on.")
    by: str | None = Field(description="Who asked for the reversal (null: the controller).")
    cause: Literal["therapist", "spasm"] = Field(
        description="therapist: a Reverse request; spasm: the spasm response 'reverse'."
    )


ProgramEventPublic = Annotated[
    SegmentEventPublic | DirectionEventPublic, Field(discriminator="type")
]


class ProgramEventsPublic(ResponseModel):
    items: list[ProgramEventPublic]
    count: int
