"""The TOTP second factor: enrolment, confirmation, removal."""

from __future__ import annotations

from typing import Annotated

from pydantic import Field, StringConstraints

from backend.schemas.auth import TotpCode
from backend.schemas.common import RequestModel, ResponseModel

CurrentPassword = Annotated[
    str, StringConstraints(strip_whitespace=False, min_length=1, max_length=256)
]


class TotpSetupRequest(RequestModel):
    current_password: CurrentPassword


class TotpSetup(ResponseModel):
    """A new secret, not in force until a code confirms it (POST /auth/totp/enable)."""

    secret: str = Field(description="base32, for typing into an authenticator app by hand")
    otpauth_uri: str = Field(description="the otpauth://totp/… URI the QR code holds")
    qr_svg: str = Field(description="the QR code, an SVG data: URI for an <img>")


class TotpEnable(RequestModel):
    code: TotpCode = Field(description="a code the authenticator app shows now")


class TotpDisable(RequestModel):
    current_password: CurrentPassword
    code: TotpCode
