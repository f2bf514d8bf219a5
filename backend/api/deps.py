"""FastAPI dependencies, as ``Annotated`` aliases: settings, database session, clock, the
authenticated user or robot, role checks, pagination and bounded path ids.

Credentials, checked in this order:
1. ``Authorization: Bearer hlu_…`` — a personal API token (scripts); no CSRF check.
2. The ``helrr_session`` cookie — a browser session; a state-changing request must carry the
   CSRF header (see :func:`backend.security.check_csrf`), a WebSocket handshake a good Origin.
A robot token (``hlr_…``) is accepted only by :data:`CurrentRobot`, i.e. by the routes under
``/api/v1/robot/``; those routes refuse user credentials, and user routes refuse robot tokens.
"""

from __future__ import annotations

import datetime as dt
import logging
import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Annotated, Final, Literal

from argon2 import PasswordHasher
from fastapi import Depends, Path, Query
from fastapi.exceptions import RequestValidationError
from pydantic import BeforeValidator
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker
from starlette.requests import HTTPConnection

from backend.audit import record_denied
from backend.errors import Forbidden, InvalidInput, Unauthorized
from backend.models import ApiToken, Robot, Role, User, WebSession
from backend.secret_box import SecretKeys
from backend.security import (
    SAFE_METHODS,
    SESSION_COOKIE,
    Clock,
    LoginThrottle,
    check_csrf,
    check_origin,
    hash_token,
    lookup_web_session,
    token_kind,
)
from backend.settings import Settings
from backend.text import text_problem

logger = logging.getLogger(__name__)

#: Largest id accepted in a path: the range of a 32-bit INTEGER primary key.
MAX_ID: Final = 2**31 - 1
#: Largest pagination offset (PostgreSQL's OFFSET is a BIGINT; nobody pages this far).
MAX_OFFSET: Final = 2**31 - 1
ROBOT_ROUTE_PREFIX: Final = "/api/v1/robot/"
_LAST_USED_RESOLUTION_S: Final = 60.0


def get_settings(connection: HTTPConnection) -> Settings:
    settings: Settings = connection.app.state.settings
    return settings


def get_clock(connection: HTTPConnection) -> Clock:
    clock: Clock = connection.app.state.clock
    return clock


def get_db(connection: HTTPConnection) -> Iterator[Session]:
    """One database session per request, rolled back unless the route committed."""
    factory: sessionmaker[Session] = connection.app.state.session_factory
    with factory() as db:
        yield db


def get_password_hasher(connection: HTTPConnection) -> PasswordHasher:
    hasher: PasswordHasher = connection.app.state.password_hasher
    return hasher


def get_login_throttle(connection: HTTPConnection) -> LoginThrottle:
    throttle: LoginThrottle = connection.app.state.login_throttle
    return throttle


def get_totp_keys(connection: HTTPConnection) -> SecretKeys:
    keys: SecretKeys = connection.app.state.totp_keys
    return keys


def check_query_text(connection: HTTPConnection) -> None:
    """Refuse (422, naming the parameter) a query parameter holding a character that cannot be
    stored or searched for (NUL, control characters): one check for every route's query, so
    ``search=a%00b`` never reaches the database."""
    if connection.scope["type"] != "http":
        return  # a WebSocket's query is read by its route, and stores nothing
    errors = []
    for name, value in connection.query_params.multi_items():
        problem = text_problem(name) or text_problem(value)
        if problem:
            errors.append({"loc": ("query", name), "msg": problem, "type": "string_character"})
    if errors:
        raise RequestValidationError(errors)


_ISO_DATE_START: Final = re.compile(r"^[0-9]{4}-[0-9]{2}-[0-9]{2}")


def _query_flag(value: object) -> object:
    if isinstance(value, str) and value not in {"true", "false"}:
        raise ValueError("must be true or false")  # not 0/1, yes/no, on/off
    return value


def _query_time(value: object) -> object:
    if isinstance(value, str) and not _ISO_DATE_START.match(value):
        raise ValueError("must be an ISO 8601 date or date and time (2026-12-01, 2026-12-01T08:00)")
    return value  # a number would otherwise be taken as seconds since 1970


#: A flag in a query: exactly ``true`` or ``false``, as the document's boolean says.
QueryFlag = Annotated[bool, BeforeValidator(_query_flag)]
#: A date or a date and time in a query, ISO 8601 only.
QueryTime = Annotated[dt.date | dt.datetime, BeforeValidator(_query_time)]


def query_time_bound(value: dt.date | dt.datetime, *, end: bool) -> dt.datetime:
    """A ``QueryTime`` bound as an aware datetime: a naive time is UTC; a date is its whole
    day (as ``to``, the end of that day, so that it includes it)."""
    if isinstance(value, dt.datetime):
        return value if value.tzinfo is not None else value.replace(tzinfo=dt.UTC)
    day = dt.datetime.combine(value, dt.time(), tzinfo=dt.UTC)
    return day + dt.timedelta(days=1) if end else day


SettingsDep = Annotated[Settings, Depends(get_settings)]
SessionDep = Annotated[Session, Depends(get_db)]
ClockDep = Annotated[Clock, Depends(get_clock)]
PasswordHasherDep = Annotated[PasswordHasher, Depends(get_password_hasher)]
LoginThrottleDep = Annotated[LoginThrottle, Depends(get_login_throttle)]
TotpKeysDep = Annotated[SecretKeys, Depends(get_totp_keys)]


def _bearer_token(connection: HTTPConnection) -> str | None:
    header = connection.headers.get("authorization")
    if header is None:
        return None
    scheme, _, value = header.partition(" ")
    if scheme.lower() != "bearer" or not value.strip():
        raise Unauthorized("Authorization header: expected 'Bearer <token>'")
    return value.strip()


@dataclass(frozen=True, slots=True)
class Principal:
    """Who is calling, and through which credential."""

    user: User
    via: Literal["cookie", "token"]
    web_session: WebSession | None = None
    api_token: ApiToken | None = None


def _principal_from_token(db: Session, token: str, now: dt.datetime) -> Principal:
    kind = token_kind(token)
    if kind == "robot":
        raise Forbidden("a robot token can only use the robot routes (/api/v1/robot/...)")
    if kind == "patient_view":
        raise Forbidden(
            "a patient-screen token can only read its session's patient view "
            "(/api/v1/patient-view/...)"
        )
    if kind != "personal":
        raise Unauthorized("unknown API token")
    row = db.scalar(select(ApiToken).where(ApiToken.token_hash == hash_token(token)))
    if row is None:
        raise Unauthorized("unknown API token")
    if row.revoked_at is not None:
        raise Unauthorized("this API token was revoked")
    if row.expires_at is not None and now >= row.expires_at:
        raise Unauthorized("this API token has expired")
    user = db.get(User, row.user_id)
    if user is None or not user.active:
        raise Unauthorized("the account of this API token is deactivated")
    if row.last_used_at is None or (now - row.last_used_at).total_seconds() >= (
        _LAST_USED_RESOLUTION_S
    ):
        row.last_used_at = now
        db.commit()
    return Principal(user=user, via="token", api_token=row)


def get_principal(
    connection: HTTPConnection, db: SessionDep, settings: SettingsDep, clock: ClockDep
) -> Principal:
    """The authenticated user and credential of the request.

    Raises:
        Unauthorized: no credentials, or credentials that are unknown, expired or revoked.
        Forbidden: a robot token, a missing CSRF header, or a WebSocket from a foreign origin.
    """
    token = _bearer_token(connection)
    if token is not None:
        return _principal_from_token(db, token, clock())
    cookie = connection.cookies.get(SESSION_COOKIE)
    if not cookie:
        raise Unauthorized("authentication required: sign in or send 'Authorization: Bearer'")
    web_session = lookup_web_session(db, cookie_value=cookie, settings=settings, now=clock)
    if web_session is None:
        raise Unauthorized("your session has expired or ended: sign in again")
    user = db.get(User, web_session.user_id)
    if user is None or not user.active:
        raise Unauthorized("this account is deactivated")
    if connection.scope["type"] == "websocket":
        if not check_origin(connection, settings):
            raise Forbidden("WebSocket origin not allowed")
    elif connection.scope.get("method", "GET") not in SAFE_METHODS:
        check_csrf(connection, web_session)
    return Principal(user=user, via="cookie", web_session=web_session)


CurrentPrincipal = Annotated[Principal, Depends(get_principal)]


def get_current_user(principal: CurrentPrincipal) -> User:
    return principal.user


CurrentUser = Annotated[User, Depends(get_current_user)]


def require_role(*roles: Role) -> Callable[..., User]:
    """A dependency admitting only users with one of ``roles``; a refusal is audited."""
    allowed = frozenset(roles)

    def dependency(connection: HTTPConnection, user: CurrentUser, db: SessionDep) -> User:
        if user.role in allowed:
            return user
        record_denied(
            db,
            actor=user,
            action="auth.role",
            object_type="route",
            detail={
                "method": connection.scope.get("method"),
                "path": connection.url.path,
                "role": user.role,
            },
        )
        raise Forbidden(f"this needs the role {' or '.join(roles)}; you are {user.role}")

    return dependency


AdminUser = Annotated[User, Depends(require_role("admin"))]
ClinicalUser = Annotated[User, Depends(require_role("admin", "therapist"))]


def get_current_robot(connection: HTTPConnection, db: SessionDep) -> Robot:
    """The robot whose token authenticates the request (routes under ``/api/v1/robot/``).

    Raises:
        Unauthorized: no token, or an unknown one.
        Forbidden: user credentials (a personal token or a browser session).
    """
    token = _bearer_token(connection)
    if token is None:
        if connection.cookies.get(SESSION_COOKIE):
            raise Forbidden("this route is for robots: authenticate with the robot's token")
        raise Unauthorized("robot token required: send 'Authorization: Bearer hlr_...'")
    kind = token_kind(token)
    if kind == "personal":
        raise Forbidden("this route is for robots: a personal API token cannot use it")
    if kind != "robot":
        raise Unauthorized("unknown robot token")
    robot = db.scalar(select(Robot).where(Robot.token_hash == hash_token(token)))
    if robot is None:
        raise Unauthorized("unknown robot token")
    return robot


CurrentRobot = Annotated[Robot, Depends(get_current_robot)]


@dataclass(frozen=True, slots=True)
class Page:
    """A validated window into a list: at most ``limit`` rows after skipping ``offset``."""

    limit: int
    offset: int


def get_pagination(
    settings: SettingsDep,
    limit: Annotated[
        int | None, Query(ge=1, description="rows per page; default and maximum from settings")
    ] = None,
    offset: Annotated[int, Query(ge=0, le=MAX_OFFSET, description="rows to skip")] = 0,
) -> Page:
    """``limit`` defaults to ``settings.page_size_default`` and may not exceed ``page_size_max``.

    Raises:
        InvalidInput: naming ``limit`` when it is above the maximum.
    """
    if limit is None:
        limit = settings.page_size_default
    if limit > settings.page_size_max:
        raise InvalidInput("limit", f"must be at most {settings.page_size_max}")
    return Page(limit=limit, offset=offset)


Pagination = Annotated[Page, Depends(get_pagination)]

#: A database id in a path, bounded so that the database never sees an out-of-range number.
IdPath = Annotated[int, Path(ge=1, le=MAX_ID)]
