"""A subject's care team: the therapists who treat it (see ``backend.care_team``)."""

from __future__ import annotations

import datetime as dt

from pydantic import Field

from backend.schemas.common import ResponseModel


class CareTeamUser(ResponseModel):
    user_id: int
    username: str
    display_name: str


class CareTeamMemberPublic(CareTeamUser):
    added_at: dt.datetime
    added_by: str | None = Field(description="username of who added them (None: the migration)")


class CareTeamPublic(ResponseModel):
    subject_id: int
    members: list[CareTeamMemberPublic]
    can_manage: bool = Field(description="whether the caller may add and remove members")
    candidates: list[CareTeamUser] = Field(
        description="active therapists not on the team (empty unless the caller may manage)"
    )
