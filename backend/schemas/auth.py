"""Sign-in, the current user, and personal API tokens."""

from __future__ import annotations

import datetime as dt
from typing import Annotated

from pydantic import Field, StringConstraints

from backend.schemas.common import RequestModel, ResponseModel
from backend.schemas.users import Password
from backend.totp import CODE_PATTERN

TotpCode = Annotated[str, StringConstraints(pattern=CODE_PATTERN)]

MAX_TOKEN_DAYS = 366


class LoginRequest(RequestModel):
    # Stripped before the length check, so blanks alone are no username; the document's
    # pattern (added for every text, ``backend.schemas.common``) says so too.
    username: Annotated[str, StringConstraints(strip_whitespace=True, min_length=1, max_length=64)]
    # Not stripped: a password is taken exactly as typed.
    password: Annotated[
        str, StringConstraints(strip_whitespace=False, min_length=1, max_length=256)
    ]
    totp_code: TotpCode | None = Field(
        default=None,
        description="the 6-digit one-time code, for an account with a second factor",
    )


class PasswordChange(RequestModel):
    current_password: Annotated[
        str, StringConstraints(strip_whitespace=False, min_length=1, max_length=256)
    ]
    new_password: Password


class TokenCreate(RequestModel):
    name: Annotated[str, StringConstraints(strip_whitespace=True, min_length=1, max_length=100)]
    expires_in_days: int | None = Field(
        default=90, ge=1, le=MAX_TOKEN_DAYS, description="null for a token that never expires"
    )


class TokenPublic(ResponseModel):
    id: int
    name: str
    prefix: str = Field(description="the token's first characters, to tell tokens apart")
    created_at: dt.datetime
    last_used_at: dt.datetime | None
    expires_at: dt.datetime | None
    revoked_at: dt.datetime | None


class TokenCreated(TokenPublic):
    token: str = Field(description="the token itself: shown this once, store it now")


class TokensPublic(ResponseModel):
    items: list[TokenPublic]
    count: int
