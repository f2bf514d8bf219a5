"""Users: the clinic's staff accounts (admin, therapist, researcher)."""

from __future__ import annotations

import datetime as dt
from typing import Annotated

from pydantic import Field, StringConstraints

from backend.models import Role
from backend.schemas.common import ChangeModel, RequestModel, ResponseModel
from backend.security import MAX_PASSWORD_CHARS, MIN_PASSWORD_CHARS

Username = Annotated[
    str,
    StringConstraints(
        strip_whitespace=True,
        to_lower=True,
        min_length=3,
        max_length=64,
        pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]*$",
    ),
]
DisplayName = Annotated[str, StringConstraints(strip_whitespace=True, max_length=128)]
# The length bounds are stated here so that the OpenAPI document shows them (and an absurd
# input never reaches the hasher); backend.security.password_problem checks the rest (common
# passwords, the username).
Password = Annotated[
    str,
    StringConstraints(
        strip_whitespace=False, min_length=MIN_PASSWORD_CHARS, max_length=MAX_PASSWORD_CHARS
    ),
    Field(description=f"{MIN_PASSWORD_CHARS} to {MAX_PASSWORD_CHARS} characters, not a common one"),
]


class UserCreate(RequestModel):
    username: Username = Field(description="lower-case letters, digits, '.', '_', '-'")
    display_name: DisplayName = ""
    role: Role
    password: Password | None = Field(
        default=None, description="omit to have a strong password generated and returned once"
    )


class UserUpdate(ChangeModel):
    """Fields to change (absent: unchanged; null is 422); ``{}`` is 422."""

    display_name: DisplayName | None = None
    role: Role | None = None
    active: bool | None = Field(default=None, description="false deactivates the account")


class PasswordReset(RequestModel):
    password: Password | None = Field(
        default=None, description="omit to have a strong password generated and returned once"
    )


class UserPublic(ResponseModel):
    id: int
    username: str
    display_name: str
    role: Role
    active: bool
    failed_logins: int = Field(description="recent failed sign-ins (cleared by success or unlock)")
    locked_until: dt.datetime | None = Field(
        description="sign-ins from the addresses that failed wait until then (not a lock)"
    )
    created_at: dt.datetime
    totp_enabled: bool = Field(description="signs in with a one-time code as well")


class UserCreated(UserPublic):
    """The new user, with the generated password when none was given (shown this once)."""

    password: str | None = None


class PasswordResetDone(ResponseModel):
    """The generated password when none was given (shown this once)."""

    password: str | None = None


class UsersPublic(ResponseModel):
    items: list[UserPublic]
    count: int
