"""Passwords, tokens, browser sessions, CSRF, login throttling and WebSocket origin checks.

- Passwords are hashed with Argon2id (argon2-cffi); the cost comes from Settings.
- Personal API tokens (``hlu_…``) and robot tokens (``hlr_…``) are 256-bit random strings; the
  database keeps only their SHA-256 (hex) and the first 8 characters for display. The prefix
  tells the two kinds apart before any lookup, so a robot token can never pass as a user's.
- Browser sessions are server-side rows keyed by the SHA-256 of the cookie value, with an idle
  and an absolute timeout. State-changing requests authenticated by the cookie must echo the
  session's CSRF token (also sent as the JS-readable ``helrr_csrf`` cookie) in ``X-CSRF-Token``
  (double submit); bearer-token requests carry no ambient credential and are exempt.
- Login throttling (progressive delays per account and per address, never a hard lock) is
  ``backend.throttle``; its class is re-exported here.

Time is injected (``now: Clock``) so timeouts and lockouts are testable without sleeping.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import hmac
import importlib.resources
import logging
import secrets
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from typing import Final, Literal
from urllib.parse import urlsplit

from argon2 import PasswordHasher
from argon2.exceptions import InvalidHashError, VerificationError, VerifyMismatchError
from sqlalchemy import delete, select
from sqlalchemy.orm import Session
from starlette.requests import HTTPConnection

from backend.errors import Forbidden
from backend.models import WebSession
from backend.settings import Settings
from backend.throttle import DelayPolicy, LoginThrottle

__all__ = ["DelayPolicy", "LoginThrottle"]  # re-exported for the app and its dependencies

logger = logging.getLogger(__name__)

Clock = Callable[[], dt.datetime]

SESSION_COOKIE: Final = "helrr_session"
CSRF_COOKIE: Final = "helrr_csrf"
CSRF_HEADER: Final = "X-CSRF-Token"
SAFE_METHODS: Final = frozenset({"GET", "HEAD", "OPTIONS"})

PERSONAL_TOKEN_PREFIX: Final = "hlu_"
ROBOT_TOKEN_PREFIX: Final = "hlr_"
PATIENT_VIEW_TOKEN_PREFIX: Final = "hlp_"
TOKEN_DISPLAY_CHARS: Final = 8
TOKEN_RANDOM_BYTES: Final = 32
TokenKind = Literal["personal", "robot", "patient_view"]

MIN_PASSWORD_CHARS: Final = 12
# Argon2 hashes whatever it is given; an unbounded input is a cheap way to burn CPU.
MAX_PASSWORD_CHARS: Final = 256

# A session's last_seen_at is written at most this often (one write per request is wasteful).
_LAST_SEEN_RESOLUTION_S: Final = 60.0


def system_clock() -> dt.datetime:
    """The current time, aware, UTC (the default clock)."""
    return dt.datetime.now(dt.UTC)


# --- passwords ---------------------------------------------------------------------------


def make_password_hasher(settings: Settings) -> PasswordHasher:
    """An Argon2id hasher with the cost configured in ``settings``."""
    return PasswordHasher(
        time_cost=settings.argon2_time_cost,
        memory_cost=settings.argon2_memory_kib,
        parallelism=settings.argon2_parallelism,
    )


def hash_password(hasher: PasswordHasher, password: str) -> str:
    """The Argon2id PHC string for ``password``."""
    return str(hasher.hash(password))


def verify_password(hasher: PasswordHasher, password_hash: str, password: str) -> bool:
    """Whether ``password`` matches ``password_hash``; a malformed hash is a mismatch."""
    try:
        return bool(hasher.verify(password_hash, password))
    except VerifyMismatchError:
        return False
    except (VerificationError, InvalidHashError):
        logger.warning("a stored password hash could not be verified (malformed?)")
        return False


def generate_password() -> str:
    """A strong random password (24 URL-safe characters, 144 bits)."""
    return secrets.token_urlsafe(18)


@cache
def common_passwords() -> frozenset[str]:
    """The common passwords shipped in ``backend/data/common-passwords.txt``, lower case.

    Generated from the zxcvbn package's list (scripts/common_passwords.py); read from the
    installed package, never from the network.
    """
    text = (importlib.resources.files("backend") / "data" / "common-passwords.txt").read_text(
        encoding="utf-8"
    )
    return frozenset(
        line.strip() for line in text.splitlines() if line.strip() and not line.startswith("#")
    )


# Stripped from both ends before the list is consulted: "Password2024!" is "password".
_DECORATION: Final = "0123456789 !\"#$%&'()*+,-./:;<=>?@[\\]^_`{|}~"


def password_problem(password: str, *, username: str | None = None) -> str | None:
    """Why ``password`` is refused, or None when acceptable.

    Refused: fewer than :data:`MIN_PASSWORD_CHARS` or more than :data:`MAX_PASSWORD_CHARS`
    characters; the username (in any case, with digits or punctuation around it); a common
    password (:func:`common_passwords`), also when only digits and punctuation are added
    before or after it, or when it is the same word repeated.
    """
    if len(password) < MIN_PASSWORD_CHARS:
        return f"must have at least {MIN_PASSWORD_CHARS} characters"
    if len(password) > MAX_PASSWORD_CHARS:
        return f"must have at most {MAX_PASSWORD_CHARS} characters"
    lowered = password.lower()
    core = lowered.strip(_DECORATION)
    if username and username.lower() in {lowered, core}:
        return "must differ from the username"
    common = common_passwords()
    candidates = {lowered, core}
    for size in range(1, len(core) // 2 + 1):
        if len(core) % size == 0 and core[:size] * (len(core) // size) == core:
            candidates.add(core[:size])
            break
    if any(candidate in common for candidate in candidates):
        return "is too common (it is on a list of leaked passwords): choose a passphrase"
    return None


# --- tokens ------------------------------------------------------------------------------


def new_token(kind: TokenKind) -> str:
    """A fresh token: ``hlu_`` (personal), ``hlr_`` (robot) or ``hlp_`` (a patient screen's
    view-only token, ``backend.patient_view``) + 43 URL-safe characters."""
    prefix = {
        "personal": PERSONAL_TOKEN_PREFIX,
        "robot": ROBOT_TOKEN_PREFIX,
        "patient_view": PATIENT_VIEW_TOKEN_PREFIX,
    }[kind]
    return prefix + secrets.token_urlsafe(TOKEN_RANDOM_BYTES)


def token_kind(token: str) -> TokenKind | None:
    """Which kind of token ``token`` looks like, from its prefix (None: neither)."""
    if token.startswith(PERSONAL_TOKEN_PREFIX):
        return "personal"
    if token.startswith(ROBOT_TOKEN_PREFIX):
        return "robot"
    if token.startswith(PATIENT_VIEW_TOKEN_PREFIX):
        return "patient_view"
    return None


def hash_token(token: str) -> str:
    """SHA-256 hex of a token or cookie value: what the database stores and looks up by.

    Plain SHA-256 suffices (no salt, no stretching) because the inputs are 256-bit random.
    """
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


def token_display_prefix(token: str) -> str:
    """The first characters of a token, stored and shown so a user can tell tokens apart."""
    return token[:TOKEN_DISPLAY_CHARS]


# --- browser sessions --------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class NewWebSession:
    """A session just created: the cookie values go to the browser once, the row stays."""

    cookie_value: str
    csrf_token: str
    row: WebSession


def create_web_session(
    db: Session, *, user_id: int, settings: Settings, now: Clock
) -> NewWebSession:
    """Start a browser session for ``user_id`` (added to ``db``, not committed).

    The absolute expiry is ``settings.session_absolute_timeout_s`` from now; the idle timeout is
    checked against ``last_seen_at`` on every lookup.
    """
    at = now()
    cookie_value = secrets.token_urlsafe(TOKEN_RANDOM_BYTES)
    csrf_token = secrets.token_urlsafe(TOKEN_RANDOM_BYTES)
    row = WebSession(
        id=hash_token(cookie_value),
        user_id=user_id,
        csrf_token=csrf_token,
        created_at=at,
        last_seen_at=at,
        expires_at=at + dt.timedelta(seconds=settings.session_absolute_timeout_s),
    )
    db.add(row)
    db.flush()
    return NewWebSession(cookie_value=cookie_value, csrf_token=csrf_token, row=row)


def lookup_web_session(
    db: Session, *, cookie_value: str, settings: Settings, now: Clock
) -> WebSession | None:
    """The live session for a cookie value, or None (unknown, idle too long, or expired).

    An expired session is deleted (committed) so that it cannot come back; a live one gets its
    ``last_seen_at`` moved forward (committed at most once a minute).
    """
    row = db.get(WebSession, hash_token(cookie_value))
    if row is None:
        return None
    at = now()
    idle_limit = row.last_seen_at + dt.timedelta(seconds=settings.session_idle_timeout_s)
    if at >= row.expires_at or at >= idle_limit:
        logger.info("session of user %s expired", row.user_id)
        db.delete(row)
        db.commit()
        return None
    if (at - row.last_seen_at).total_seconds() >= min(
        _LAST_SEEN_RESOLUTION_S, settings.session_idle_timeout_s / 10
    ):
        row.last_seen_at = at
        db.commit()
    return row


def end_web_session(db: Session, *, cookie_value: str) -> None:
    """Delete the session of a cookie value, if any (not committed)."""
    db.execute(delete(WebSession).where(WebSession.id == hash_token(cookie_value)))


def end_user_sessions(db: Session, *, user_id: int) -> int:
    """Delete every browser session of a user (not committed); returns how many."""
    ids = db.scalars(select(WebSession.id).where(WebSession.user_id == user_id)).all()
    db.execute(delete(WebSession).where(WebSession.user_id == user_id))
    return len(ids)


def check_csrf(connection: HTTPConnection, session: WebSession) -> None:
    """Require the double-submitted CSRF token on a state-changing cookie-authenticated request.

    Raises:
        Forbidden: when ``X-CSRF-Token`` is missing, differs from the ``helrr_csrf`` cookie, or
            differs from the session's token.
    """
    header = connection.headers.get(CSRF_HEADER, "")
    cookie = connection.cookies.get(CSRF_COOKIE, "")
    if (
        not header
        or not hmac.compare_digest(header, cookie)
        or not hmac.compare_digest(header, session.csrf_token)
    ):
        raise Forbidden(
            f"CSRF check failed: send the {CSRF_COOKIE} cookie's value in the {CSRF_HEADER} "
            "header on state-changing requests"
        )


# --- WebSocket origin --------------------------------------------------------------------


def check_origin(connection: HTTPConnection, settings: Settings) -> bool:
    """Whether a WebSocket handshake's ``Origin`` may open a cookie-authenticated stream.

    Browsers always send ``Origin`` on WebSocket handshakes; it is accepted when it equals the
    origin the request was addressed to (same-origin page) or one of
    ``settings.allowed_origins``. No ``Origin`` means a non-browser client (a script or a
    controller), which cannot carry a victim's cookies, and is accepted; ``null`` is refused.
    """
    origin = connection.headers.get("origin")
    if origin is None:
        return True
    origin = origin.strip().rstrip("/").lower()
    if not origin or origin == "null":
        return False
    if origin in {allowed.lower() for allowed in settings.allowed_origins}:
        return True
    host = connection.headers.get("host", "").strip().lower()
    # Compare host and port only: behind a TLS-terminating proxy the scheme seen here differs.
    return bool(host) and urlsplit(origin).netloc == host
