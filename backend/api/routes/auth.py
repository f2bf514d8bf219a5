"""Sign-in and sign-out (browser session cookies), the current user, personal API tokens.

``POST /auth/login`` sets two cookies: ``helrr_session`` (HttpOnly, SameSite=Strict: the
credential) and ``helrr_csrf`` (readable by the page's JavaScript, which echoes it in the
``X-CSRF-Token`` header of every state-changing request). Both live as long as the session's
absolute timeout. Failed sign-ins make the next attempts wait, progressively, per account
and per client address (``backend.throttle``); an admin can lift an account's delays
(``POST /users/{id}/unlock``).
"""

from __future__ import annotations

import datetime as dt
import logging
import math

from fastapi import APIRouter, Request, Response, status
from sqlalchemy import select

from backend.api.deps import (
    ClockDep,
    CurrentPrincipal,
    CurrentUser,
    IdPath,
    LoginThrottleDep,
    PasswordHasherDep,
    SessionDep,
    SettingsDep,
    TotpKeysDep,
)
from backend.api.routes.totp import TotpSecretUnreadableError, stored_secret
from backend.audit import SYSTEM_ACTOR, record_audit
from backend.errors import Forbidden, InvalidInput, NotFound, TooManyRequests, Unauthorized
from backend.models import ApiToken, User, WebSession
from backend.schemas.auth import (
    LoginRequest,
    PasswordChange,
    TokenCreate,
    TokenCreated,
    TokenPublic,
    TokensPublic,
)
from backend.schemas.users import UserPublic
from backend.security import (
    CSRF_COOKIE,
    SESSION_COOKIE,
    create_web_session,
    end_web_session,
    hash_password,
    hash_token,
    new_token,
    password_problem,
    token_display_prefix,
    verify_password,
)
from backend.settings import Settings
from backend.throttle import Wait
from backend.totp import matching_step

logger = logging.getLogger(__name__)

router = APIRouter(prefix="/auth", tags=["auth"])


def needs_totp(user: User) -> bool:
    """Whether ``user`` signs in with a one-time code as well as the password."""
    return user.totp_enabled and user.totp_secret is not None


def _wait_text(seconds: float) -> str:
    if seconds < 90:
        whole = max(1, math.ceil(seconds))
        return f"in {whole} second{'s' if whole != 1 else ''}"
    return f"in {math.ceil(seconds / 60)} minutes"


def _wait_message(wait: Wait) -> str:
    if wait.scope == "address":
        return f"too many failed sign-ins from your address: try again {_wait_text(wait.seconds)}"
    return (
        "too many failed sign-ins for this account from your address: "
        f"try again {_wait_text(wait.seconds)}"
    )


def _set_session_cookies(
    response: Response, *, settings: Settings, cookie_value: str, csrf_token: str
) -> None:
    max_age = int(settings.session_absolute_timeout_s)
    secure = settings.secure_cookies
    response.set_cookie(
        SESSION_COOKIE,
        cookie_value,
        max_age=max_age,
        httponly=True,
        samesite="strict",
        secure=secure,
        path="/",
    )
    response.set_cookie(
        CSRF_COOKIE,
        csrf_token,
        max_age=max_age,
        httponly=False,
        samesite="strict",
        secure=secure,
        path="/",
    )


def _clear_session_cookies(response: Response, settings: Settings) -> None:
    for name, httponly in ((SESSION_COOKIE, True), (CSRF_COOKIE, False)):
        response.delete_cookie(
            name, path="/", secure=settings.secure_cookies, httponly=httponly, samesite="strict"
        )


@router.post(
    "/login",
    response_model=UserPublic,
    responses={
        401: {"description": "wrong username or password"},
        403: {"description": "the account is deactivated"},
        429: {"description": "too many failed sign-ins: wait Retry-After seconds"},
    },
)
def login(
    *,
    body: LoginRequest,
    request: Request,
    response: Response,
    db: SessionDep,
    settings: SettingsDep,
    clock: ClockDep,
    hasher: PasswordHasherDep,
    throttle: LoginThrottleDep,
    keys: TotpKeysDep,
) -> User:
    """Check a username and password; on success start a browser session (cookies) and
    return the user. Failures make further attempts wait, progressively, per account and per
    address (429 with Retry-After; see ``backend.throttle``) — never a hard lock."""
    now = clock()
    now_s = now.timestamp()
    username = body.username.lower()
    # The peer as the server sees it: a forwarded header counts only when uvicorn was told to
    # trust the proxy that sent it (``helrr serve --forwarded-allow-ips``).
    address = request.client.host if request.client else "unknown"
    account = f"user:{username}"

    wait = throttle.wait(account=account, address=address, now_s=now_s)
    if wait is not None:
        logger.info("sign-in for %r from %s refused for %.0f s (%s)",
                    username, address, wait.seconds, wait.scope)  # fmt: skip
        raise TooManyRequests(_wait_message(wait), retry_after_s=wait.seconds)
    user = db.scalar(select(User).where(User.username == username))

    # An unknown user costs one hash too, so timing does not reveal which usernames exist.
    stored_hash = user.password_hash if user is not None else request.app.state.dummy_password_hash
    password_ok = user is not None and verify_password(hasher, stored_hash, body.password)
    # A wrong one-time code counts as a failed sign-in, like a wrong password.
    totp_step = None
    totp_wrong = False
    if password_ok and user is not None and needs_totp(user) and body.totp_code is not None:
        try:
            secret = stored_secret(user, keys)
        except TotpSecretUnreadableError:
            record_audit(db, actor=user, action="auth.login", object_type="user",
                         object_id=user.id, outcome="denied",
                         detail={"reason": "one-time-code key unreadable"})  # fmt: skip
            db.commit()
            raise
        totp_step = matching_step(secret, body.totp_code, now=now, last_step=user.totp_last_step)
        totp_wrong = totp_step is None
    if user is None or not password_ok or totp_wrong:
        wait, failures = throttle.fail(account=account, address=address, now_s=now_s)
        record_audit(
            db,
            actor=user if user is not None else "anonymous",
            action="auth.login",
            object_type="user",
            object_id=user.id if user is not None else None,
            outcome="denied",
            detail={
                "reason": "unknown user"
                if user is None
                else ("wrong one-time code" if totp_wrong else "wrong password")
            },
        )
        if user is not None:
            user.failed_logins = failures
            if wait is not None and wait.scope == "account":
                user.locked_until = now + dt.timedelta(seconds=wait.seconds)
                record_audit(
                    db,
                    actor=SYSTEM_ACTOR,
                    action="auth.throttle",
                    object_type="user",
                    object_id=user.id,
                    detail={"failures": failures, "delay_s": round(wait.seconds, 3)},
                )
                logger.warning("sign-ins to account %s delayed %.0f s after %d failures",
                               user.id, wait.seconds, failures)  # fmt: skip
        db.commit()
        if wait is not None:
            raise TooManyRequests(_wait_message(wait), retry_after_s=wait.seconds)
        if totp_wrong:
            raise Unauthorized("wrong or already used one-time code")
        raise Unauthorized("wrong username or password")

    if not user.active:
        record_audit(
            db,
            actor=user,
            action="auth.login",
            object_type="user",
            object_id=user.id,
            outcome="denied",
            detail={"reason": "deactivated"},
        )
        db.commit()
        raise Forbidden("this account is deactivated: ask an administrator")

    if needs_totp(user) and totp_step is None:
        record_audit(
            db,
            actor=user,
            action="auth.login",
            object_type="user",
            object_id=user.id,
            outcome="denied",
            detail={"reason": "one-time code missing"},
        )
        db.commit()
        raise InvalidInput("totp_code", "required: this account signs in with a one-time code")
    if totp_step is not None:
        user.totp_last_step = totp_step

    throttle.succeed(account=account, address=address)
    user.failed_logins = 0
    user.locked_until = None
    if hasher.check_needs_rehash(user.password_hash):
        user.password_hash = hash_password(hasher, body.password)
    new_session = create_web_session(db, user_id=user.id, settings=settings, now=clock)
    record_audit(db, actor=user, action="auth.login", object_type="user", object_id=user.id)
    db.commit()
    _set_session_cookies(
        response,
        settings=settings,
        cookie_value=new_session.cookie_value,
        csrf_token=new_session.csrf_token,
    )
    return user


@router.post("/logout", status_code=status.HTTP_204_NO_CONTENT)
def logout(
    request: Request, principal: CurrentPrincipal, db: SessionDep, settings: SettingsDep
) -> Response:
    """End the browser session of the cookie (a bearer token stays valid: revoke it)."""
    cookie = request.cookies.get(SESSION_COOKIE)
    if principal.via == "cookie" and cookie:
        end_web_session(db, cookie_value=cookie)
    record_audit(
        db,
        actor=principal.user,
        action="auth.logout",
        object_type="user",
        object_id=principal.user.id,
    )
    db.commit()
    response = Response(status_code=status.HTTP_204_NO_CONTENT)
    _clear_session_cookies(response, settings)
    return response


@router.get("/me", response_model=UserPublic)
def me(user: CurrentUser) -> User:
    """The signed-in user."""
    return user


@router.put("/me/password", status_code=status.HTTP_204_NO_CONTENT)
def change_password(
    body: PasswordChange, principal: CurrentPrincipal, db: SessionDep, hasher: PasswordHasherDep
) -> None:
    """Change one's own password (the current one is required); other browser sessions end."""
    user = principal.user
    if not verify_password(hasher, user.password_hash, body.current_password):
        # 403, not 422: the request is well formed, the caller just cannot prove who they are
        # (and not 401, which would sign the browser out).
        raise Forbidden("current_password is wrong: the password was not changed")
    problem = password_problem(body.new_password, username=user.username)
    if problem:
        raise InvalidInput("new_password", problem)
    user.password_hash = hash_password(hasher, body.new_password)
    keep = principal.web_session.id if principal.web_session is not None else None
    for row in db.scalars(select(WebSession).where(WebSession.user_id == user.id)).all():
        if row.id != keep:
            db.delete(row)
    record_audit(
        db, actor=user, action="auth.password_change", object_type="user", object_id=user.id
    )
    db.commit()


@router.post("/tokens", response_model=TokenCreated, status_code=status.HTTP_201_CREATED)
def create_token(
    body: TokenCreate, principal: CurrentPrincipal, db: SessionDep, clock: ClockDep
) -> TokenCreated:
    """Create a personal API token for scripts; its value is in this response only.

    Only a signed-in browser session may create tokens, so a leaked token cannot mint more.
    """
    if principal.via != "cookie":
        raise Forbidden("API tokens are created from a signed-in browser session")
    now = clock()
    token = new_token("personal")
    row = ApiToken(
        user_id=principal.user.id,
        name=body.name,
        token_hash=hash_token(token),
        prefix=token_display_prefix(token),
        created_at=now,
        expires_at=(
            None if body.expires_in_days is None else now + dt.timedelta(days=body.expires_in_days)
        ),
    )
    db.add(row)
    db.flush()
    record_audit(
        db,
        actor=principal.user,
        action="auth.token_create",
        object_type="api_token",
        object_id=row.id,
    )
    db.commit()
    return TokenCreated(**TokenPublic.model_validate(row).model_dump(), token=token)


@router.get("/tokens", response_model=TokensPublic)
def list_tokens(user: CurrentUser, db: SessionDep) -> TokensPublic:
    """The caller's own tokens (values are never shown again), newest first."""
    rows = db.scalars(
        select(ApiToken).where(ApiToken.user_id == user.id).order_by(ApiToken.id.desc())
    ).all()
    return TokensPublic(items=[TokenPublic.model_validate(row) for row in rows], count=len(rows))


@router.delete("/tokens/{token_id}", status_code=status.HTTP_204_NO_CONTENT)
def revoke_token(token_id: IdPath, user: CurrentUser, db: SessionDep, clock: ClockDep) -> None:
    """Revoke one of the caller's tokens (it stops working at once)."""
    row = db.get(ApiToken, token_id)
    if row is None or row.user_id != user.id:
        raise NotFound(f"no token {token_id} of yours")
    if row.revoked_at is None:
        row.revoked_at = clock()
        record_audit(
            db, actor=user, action="auth.token_revoke", object_type="api_token", object_id=row.id
        )
        db.commit()
