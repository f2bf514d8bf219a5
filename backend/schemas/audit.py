"""The audit log, as admins read it (``/api/v1/audit``)."""

from __future__ import annotations

import datetime as dt
from typing import Any

from pydantic import Field

from backend.models import AuditOutcome
from backend.schemas.common import ResponseModel


class AuditEventPublic(ResponseModel):
    id: int
    at: dt.datetime
    actor_id: int | None = Field(description="the user's id (None: a robot or the system)")
    actor: str = Field(description="username, robot:<name> or system, as it was then")
    action: str
    object_type: str
    object_id: str | None
    subject_id: int | None = Field(description="the subject concerned, when there is one")
    subject_code: str | None = Field(description="that subject's current code")
    outcome: AuditOutcome
    detail: dict[str, Any] | None
    row_hash: str


class AuditEventsPublic(ResponseModel):
    items: list[AuditEventPublic]
    count: int = Field(description="matching events in all pages")


class AuditVerifyPublic(ResponseModel):
    ok: bool
    n_events: int
    last_id: int | None
    broken_id: int | None = Field(description="the first row whose chain is broken")
    message: str
