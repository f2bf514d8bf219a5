"""Program templates: a named sequence of training segments a therapist plans sessions from.

A template belongs to one subject or, with ``subject_id`` null, to the clinic; names are unique
per scope. Its segments are the controller's own ``controller.session.SegmentSpec``, so a
template holds nothing a plan would refuse for its fields; the device's caps (speeds) are
checked when a session is planned from it, against the robot it runs on.
The route checks what needs two fields (a CPM template's segments have no direction).
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Sequence
from typing import Annotated, Any, Literal

from pydantic import Field, StringConstraints, field_validator

from backend.models import SessionMode
from backend.schemas.common import (
    MULTILINE,
    ChangeModel,
    RequestModel,
    ResponseModel,
    check_texts,
)
from backend.schemas.sessions import DbId
from controller.session import MAX_SEGMENTS, SegmentSpec

ProgramScope = Literal["clinic", "subject"]

TemplateName = Annotated[
    str,
    StringConstraints(strip_whitespace=True, min_length=1, max_length=80),
    Field(description="the template's name, unique among the clinic's or the subject's"),
]
TemplateNotes = Annotated[str, StringConstraints(strip_whitespace=True, max_length=2000), MULTILINE]
Segments = Annotated[
    list[SegmentSpec],
    Field(
        min_length=1,
        max_length=MAX_SEGMENTS,
        description="the segments in order (controller.session.SegmentSpec)",
    ),
]


def segments_fit_mode(
    mode: SessionMode, segments: Sequence[SegmentSpec | dict[str, Any]]
) -> tuple[str, str] | None:
    """(field, message) when a segment does not fit ``mode``: a CPM template's segments leave
    the direction to the patient's push, as a plan's must; None when they fit."""
    for index, segment in enumerate(segments):
        direction = segment.get("direction") if isinstance(segment, dict) else segment.direction
        if mode == "cpm" and direction is not None:
            return (
                f"segments.{index}.direction",
                "must be null for mode 'cpm' (the patient's push sets the shuttle's heading)",
            )
    return None


def _labels_storable(segments: list[SegmentSpec]) -> list[SegmentSpec]:
    for segment in segments:
        check_texts(segment.label, multiline=False)
    return segments


class ProgramTemplateCreate(RequestModel):
    """A template to save: for the subject ``subject_id``, or for the clinic (null)."""

    name: TemplateName
    subject_id: DbId | None = Field(
        default=None, description="the subject it is for (null: for the clinic)"
    )
    mode: SessionMode
    segments: Segments
    notes: TemplateNotes | None = None

    _storable_labels = field_validator("segments")(_labels_storable)


class ProgramTemplateUpdate(ChangeModel):
    """Fields to change (name, mode, segments, notes); a template keeps its scope."""

    clearable = frozenset({"notes"})

    name: TemplateName | None = None
    mode: SessionMode | None = None
    segments: Segments | None = None
    notes: TemplateNotes | None = None

    @field_validator("segments")
    @classmethod
    def _storable_labels(cls, segments: list[SegmentSpec] | None) -> list[SegmentSpec] | None:
        return None if segments is None else _labels_storable(segments)


class ProgramTemplatePublic(ResponseModel):
    """A stored template. ``notes`` (free text) is null unless the caller has full access to
    the template's subject (clinic templates: every clinician)."""

    id: int
    name: str
    scope: ProgramScope
    subject_id: int | None
    mode: SessionMode
    segments: list[SegmentSpec]
    total_duration_s: float = Field(description="the segments' running time, s")
    notes: str | None
    created_by_id: int | None
    created_at: dt.datetime
    updated_at: dt.datetime


class ProgramTemplatesPublic(ResponseModel):
    items: list[ProgramTemplatePublic]
    count: int = Field(description="matching templates in all pages")
