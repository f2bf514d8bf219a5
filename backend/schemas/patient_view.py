"""The patient's screen of a session: issuing its view-only token, and what the screen reads."""

from __future__ import annotations

import datetime as dt

from pydantic import Field

from backend.patient_view import DEFAULT_MINUTES, MAX_MINUTES
from backend.schemas.common import RequestModel, ResponseModel


class PatientViewCreate(RequestModel):
    """A new patient screen for the session."""

    minutes: int = Field(
        default=DEFAULT_MINUTES, ge=5, le=MAX_MINUTES,
        description="how long the link works, min (it also ends with the session)",
    )  # fmt: skip
    allow_stop: bool = Field(
        default=True,
        description="show the patient a stop request (a controlled stop, audited); off for a "
        "screen nobody can touch, e.g. a wall TV",
    )


class PatientViewPublic(ResponseModel):
    """An issued patient screen: the token is shown once, here."""

    session_id: int
    token_id: int
    token: str = Field(description="view-only token (hlp_...); shown once")
    url: str = Field(description="the patient screen's address, the token in its fragment")
    qr_svg: str = Field(description="the address as a QR code, an SVG data: URI")
    expires_at: dt.datetime
    allow_stop: bool


class PatientViewsRevoked(ResponseModel):
    session_id: int
    revoked: int = Field(description="how many live patient-screen tokens were revoked")


class PatientStopPublic(ResponseModel):
    """The patient's stop request, carried out as a controlled stop."""

    session_id: int
    status: str
