"""The optional TOTP second factor of admins (see ``backend.totp``).

Enrolment happens from a signed-in browser session and needs the current password, so that
neither a stolen API token nor a browser left unlocked for a minute can tie an account to
someone else's phone: ``setup`` gives a secret (QR code), ``enable`` puts it in force once a
code from the app confirms it, ``disable`` needs the password and a code. From then on
``POST /auth/login`` needs ``totp_code`` too. An admin who lost their phone asks another admin
(``DELETE /users/{id}/totp``).
"""

from __future__ import annotations

import logging

from fastapi import APIRouter, status

from backend.api.deps import (
    ClockDep,
    CurrentPrincipal,
    PasswordHasherDep,
    SessionDep,
    TotpKeysDep,
)
from backend.audit import record_audit
from backend.errors import Conflict, Forbidden, InvalidInput
from backend.models import User
from backend.schemas.totp import TotpDisable, TotpEnable, TotpSetup, TotpSetupRequest
from backend.secret_box import SecretKeys, SecretUnreadableError
from backend.security import verify_password
from backend.totp import (
    matching_step,
    new_secret,
    open_secret,
    provisioning_uri,
    qr_svg,
    seal_secret,
)

logger = logging.getLogger(__name__)

router = APIRouter(prefix="/auth/totp", tags=["auth"])


class TotpSecretUnreadableError(Conflict):
    """The stored secret opens under no key: the server's secret key changed without
    ``previous_secret_keys`` naming the old one."""

    def __init__(self, user: User) -> None:
        super().__init__(
            "the one-time-code key of this account cannot be read (the server's secret key "
            "changed): the operator adds the old key to HELRR_PREVIOUS_SECRET_KEYS, or another "
            f"admin removes the second factor (DELETE /api/v1/users/{user.id}/totp)"
        )


def stored_secret(user: User, keys: SecretKeys) -> str:
    """The TOTP secret of ``user`` (who has one), re-sealed under the current key when a
    previous key sealed it (not committed).

    Raises:
        TotpSecretUnreadableError: no key opens it.
    """
    if user.totp_secret is None:
        raise Conflict("no second factor is set up")
    try:
        secret, stale = open_secret(user.totp_secret, user_id=user.id, keys=keys)
    except SecretUnreadableError as exc:
        logger.error("the TOTP secret of user %s cannot be opened: %s", user.id, exc)
        raise TotpSecretUnreadableError(user) from exc
    if stale:
        user.totp_secret = seal_secret(secret, user_id=user.id, keys=keys)
        logger.info("re-sealed the TOTP secret of user %s under the current key", user.id)
    return secret


def _browser_admin(principal: CurrentPrincipal) -> User:
    if principal.via != "cookie":
        raise Forbidden("the second factor is managed from a signed-in browser session")
    if principal.user.role != "admin":
        raise Forbidden("a one-time-code second factor is for admin accounts")
    return principal.user


@router.post("/setup", response_model=TotpSetup)
def setup_totp(
    body: TotpSetupRequest,
    principal: CurrentPrincipal,
    db: SessionDep,
    hasher: PasswordHasherDep,
    keys: TotpKeysDep,
) -> TotpSetup:
    """Start enrolment: a new secret and its QR code (shown once; in force after ``enable``)."""
    user = _browser_admin(principal)
    if user.totp_enabled:
        raise Conflict("a second factor is already in force: disable it first")
    if not verify_password(hasher, user.password_hash, body.current_password):
        raise Forbidden("current_password is wrong")
    secret = new_secret()
    user.totp_secret = seal_secret(secret, user_id=user.id, keys=keys)
    user.totp_last_step = None
    record_audit(db, actor=user, action="auth.totp_setup", object_type="user", object_id=user.id)
    db.commit()
    uri = provisioning_uri(secret, username=user.username)
    return TotpSetup(secret=secret, otpauth_uri=uri, qr_svg=qr_svg(uri))


@router.post("/enable", status_code=status.HTTP_204_NO_CONTENT)
def enable_totp(
    body: TotpEnable,
    principal: CurrentPrincipal,
    db: SessionDep,
    clock: ClockDep,
    keys: TotpKeysDep,
) -> None:
    """Confirm the secret of ``setup`` with a current code; sign-in asks for codes from now."""
    user = _browser_admin(principal)
    if user.totp_enabled:
        raise Conflict("the second factor is already in force")
    if user.totp_secret is None:
        raise Conflict("no enrolment is under way: start with POST /api/v1/auth/totp/setup")
    step = matching_step(stored_secret(user, keys), body.code, now=clock(), last_step=None)
    if step is None:
        raise InvalidInput("code", "is not the code the app shows now (check the phone's clock)")
    user.totp_enabled = True
    user.totp_last_step = step
    record_audit(db, actor=user, action="auth.totp_enable", object_type="user", object_id=user.id)
    db.commit()


@router.post("/disable", status_code=status.HTTP_204_NO_CONTENT)
def disable_totp(
    *,
    body: TotpDisable,
    principal: CurrentPrincipal,
    db: SessionDep,
    clock: ClockDep,
    hasher: PasswordHasherDep,
    keys: TotpKeysDep,
) -> None:
    """Remove one's own second factor (the password and a current code are required)."""
    user = _browser_admin(principal)
    if not user.totp_enabled or user.totp_secret is None:
        raise Conflict("no second factor is in force")
    if not verify_password(hasher, user.password_hash, body.current_password):
        raise Forbidden("current_password is wrong")
    secret = stored_secret(user, keys)
    step = matching_step(secret, body.code, now=clock(), last_step=user.totp_last_step)
    if step is None:
        raise InvalidInput("code", "is wrong or already used")
    clear_totp(user)
    record_audit(db, actor=user, action="auth.totp_disable", object_type="user", object_id=user.id)
    db.commit()


def clear_totp(user: User) -> None:
    """Take the second factor off ``user`` (not committed)."""
    user.totp_secret = None
    user.totp_enabled = False
    user.totp_last_step = None
