"""Subjects: pseudonymous patients (a code), and their identifying details kept apart."""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Literal

from pydantic import Field, StringConstraints, field_validator

from backend.models import AffectedSide, Sex, SpasmResponse
from backend.schemas.common import MULTILINE, ChangeModel, RequestModel, ResponseModel

SubjectCode = Annotated[
    str,
    StringConstraints(
        strip_whitespace=True, min_length=1, max_length=64, pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]*$"
    ),
]
ShortText = Annotated[str, StringConstraints(strip_whitespace=True, max_length=500)]
LongText = Annotated[str, StringConstraints(strip_whitespace=True, max_length=5000), MULTILINE]
BirthYear = Annotated[int, Field(ge=1900, le=2100)]
HeightMm = Annotated[float, Field(ge=500, le=2500, description="body height, mm")]
WeightKg = Annotated[float, Field(ge=10, le=400, description="body mass, kg")]
SegmentMm = Annotated[float, Field(ge=150, le=800, description="segment length, mm")]
HipFlexionDeg = Annotated[
    float, Field(ge=0, le=150, description="most hip flexion, ° (null: the norm, 120°)")
]
HipExtensionDeg = Annotated[
    float,
    Field(ge=-90, le=60, description="most hip extension beyond neutral, ° (null: the norm, 30°)"),
]
KneeFlexionDeg = Annotated[
    float, Field(ge=0, le=160, description="most knee flexion, ° (null: the norm, 135°)")
]
KneeExtensionDeg = Annotated[
    float,
    Field(ge=0, le=120, description="least knee flexion, ° (0: full extension; null: 0°)"),
]
SPASM_RESPONSE_TEXT = (
    "what the robot does on a spasm: hold (stop and hold, then resume), release (back off "
    "along the path a short distance at low speed, then hold) or reverse (go on the other way); "
    "a plan's safety.spasm_response overrides it"
)
ROM_FIELDS = (
    "rom_hip_flexion_deg", "rom_hip_extension_deg", "rom_knee_flexion_deg",
    "rom_knee_extension_deg",
)  # fmt: skip


def _not_future(value: int | None) -> int | None:
    if value is not None and value > dt.datetime.now(dt.UTC).year:
        raise ValueError("must not be in the future")
    return value


class SubjectIdentityIn(RequestModel):
    """Identifying details; only admins and therapists ever see them."""

    full_name: Annotated[
        str, StringConstraints(strip_whitespace=True, min_length=1, max_length=200)
    ]
    date_of_birth: dt.date | None = None
    contact: ShortText | None = None

    @field_validator("date_of_birth")
    @classmethod
    def _dob_not_future(cls, value: dt.date | None) -> dt.date | None:
        if value is not None and (value > dt.datetime.now(dt.UTC).date() or value.year < 1900):
            raise ValueError("must be between 1900 and today")
        return value


class SubjectIdentityPublic(ResponseModel):
    subject_id: int
    full_name: str
    date_of_birth: dt.date | None
    contact: str | None


class SubjectCreate(RequestModel):
    code: SubjectCode = Field(description="the pseudonym: letters, digits, '.', '_', '-'; no names")
    sex: Sex | None = None
    birth_year: BirthYear | None = None
    height_mm: HeightMm | None = None
    weight_kg: WeightKg | None = None
    thigh_length_mm: SegmentMm | None = None
    calf_length_mm: SegmentMm | None = None
    rom_hip_flexion_deg: HipFlexionDeg | None = None
    rom_hip_extension_deg: HipExtensionDeg | None = None
    rom_knee_flexion_deg: KneeFlexionDeg | None = None
    rom_knee_extension_deg: KneeExtensionDeg | None = None
    affected_side: AffectedSide = "none"
    spasm_response: SpasmResponse = Field(default="hold", description=SPASM_RESPONSE_TEXT)
    diagnosis: ShortText | None = None
    notes: LongText | None = None
    identity: SubjectIdentityIn | None = Field(
        default=None, description="identifying details, stored apart from the pseudonymous record"
    )

    _birth_year_not_future = field_validator("birth_year")(_not_future)


class SubjectUpdate(ChangeModel):
    """Fields to change; absent fields stay, ``null`` clears an optional one; ``{}`` is 422."""

    clearable = frozenset(
        {"sex", "birth_year", "height_mm", "weight_kg", "thigh_length_mm", "calf_length_mm",
         "diagnosis", "notes", *ROM_FIELDS}
    )  # fmt: skip

    code: SubjectCode | None = None
    sex: Sex | None = None
    birth_year: BirthYear | None = None
    height_mm: HeightMm | None = None
    weight_kg: WeightKg | None = None
    thigh_length_mm: SegmentMm | None = None
    calf_length_mm: SegmentMm | None = None
    rom_hip_flexion_deg: HipFlexionDeg | None = None
    rom_hip_extension_deg: HipExtensionDeg | None = None
    rom_knee_flexion_deg: KneeFlexionDeg | None = None
    rom_knee_extension_deg: KneeExtensionDeg | None = None
    affected_side: AffectedSide | None = None
    spasm_response: SpasmResponse | None = Field(default=None, description=SPASM_RESPONSE_TEXT)
    diagnosis: ShortText | None = None
    notes: LongText | None = None

    _birth_year_not_future = field_validator("birth_year")(_not_future)


class SubjectPublic(ResponseModel):
    """The pseudonymous record. ``notes`` (free text, which may identify) is null unless the
    caller has full access (admins and the subject's care team); identifying details are never
    part of it (see ``/subjects/{id}/identity``)."""

    id: int
    code: str
    sex: Sex | None
    birth_year: int | None
    height_mm: float | None
    weight_kg: float | None
    thigh_length_mm: float | None
    calf_length_mm: float | None
    rom_hip_flexion_deg: float | None
    rom_hip_extension_deg: float | None
    rom_knee_flexion_deg: float | None
    rom_knee_extension_deg: float | None
    affected_side: AffectedSide
    spasm_response: SpasmResponse
    diagnosis: str | None
    notes: str | None
    created_at: dt.datetime
    updated_at: dt.datetime
    erased_at: dt.datetime | None
    access: Literal["full", "pseudonymous"] = Field(
        description="full: the caller is an admin or on the care team (identity, notes, "
        "planning); pseudonymous: everyone else"
    )


class SubjectsPublic(ResponseModel):
    items: list[SubjectPublic]
    count: int = Field(description="matching subjects in all pages")
