"""View-only tokens for the patient's screen of one session: issue, verify, revoke.

A therapist issues a token from the live page (``POST /api/v1/sessions/{id}/patient-view``);
the patient's screen opens ``/patient#token=hlp_…`` (the token in the fragment, which browsers
never send to a server nor write to its logs) and reads that session's live stream with it
(``/api/v1/patient-view/live``). The token grants nothing else: every other route refuses it
(``backend.api.deps``). It is a 256-bit random string of which only the SHA-256 is stored, like
the other tokens (``backend.security``).

A token stops working when it expires (``minutes`` after issue, at most
:data:`MAX_MINUTES`), when a therapist revokes the session's tokens, or when the session ends:
:func:`revoke_session_tokens` runs inside every status change to an end
(``backend.api.routes.sessions.apply_status``), and :func:`verify_token` refuses a token of an
ended session even if that revocation was somehow missed.
"""

from __future__ import annotations

import datetime as dt
from typing import Final

import segno
import sqlalchemy as sa
from sqlalchemy.orm import Session

from backend.audit import SYSTEM_ACTOR, record_audit
from backend.errors import Conflict, Unauthorized
from backend.models import PatientViewToken, TrainingSession, User
from backend.security import TOKEN_DISPLAY_CHARS, hash_token, new_token, token_kind

DEFAULT_MINUTES: Final = 60
MAX_MINUTES: Final = 240
"""Longest life of a token, min: a long session plus its set-up, and no longer."""
ENDED: Final = frozenset({"completed", "aborted", "fault"})
PAGE_PATH: Final = "/patient"


def actor_of(row: PatientViewToken) -> str:
    """The audit log's actor for what a patient screen did: the token, not a person."""
    return f"patient-view:{row.id}"


def issue_token(
    db: Session,
    *,
    session: TrainingSession,
    user: User,
    minutes: int,
    allow_stop: bool,
    now: dt.datetime,
) -> tuple[str, PatientViewToken]:
    """A new token for ``session``'s patient screen (flushed and audited, not committed).

    Returns the token (shown once) and its row.

    Raises:
        Conflict: the session has ended (nothing live to show).
    """
    if session.status in ENDED:
        raise Conflict(f"session {session.id} is {session.status}: there is nothing live to show")
    token = new_token("patient_view")
    row = PatientViewToken(
        session_id=session.id,
        issued_by_id=user.id,
        token_hash=hash_token(token),
        prefix=token[:TOKEN_DISPLAY_CHARS],
        allow_stop=allow_stop,
        created_at=now,
        expires_at=now + dt.timedelta(minutes=minutes),
    )
    db.add(row)
    db.flush()
    record_audit(
        db, actor=user, action="patient_view.issue", object_type="session", object_id=session.id,
        detail={"token_id": row.id, "minutes": minutes, "allow_stop": allow_stop},
    )  # fmt: skip
    return token, row


def verify_token(db: Session, token: str, *, now: dt.datetime) -> PatientViewToken:
    """The live token row of ``token``.

    Raises:
        Unauthorized: not a patient-screen token, unknown, revoked, expired, or its session
            has ended — the message says which, for the screen to show.
    """
    if token_kind(token) != "patient_view":
        raise Unauthorized("not a patient-screen token: open the link the therapist gave")
    row = db.scalar(
        sa.select(PatientViewToken).where(PatientViewToken.token_hash == hash_token(token))
    )
    if row is None:
        raise Unauthorized("unknown patient-screen token")
    if row.revoked_at is not None:
        raise Unauthorized(f"this patient screen was closed ({row.revoked_reason or 'revoked'})")
    if now >= row.expires_at:
        raise Unauthorized("this patient screen's link has expired: ask for a new one")
    status = db.scalar(
        sa.select(TrainingSession.status).where(TrainingSession.id == row.session_id)
    )
    if status is None or status in ENDED:
        raise Unauthorized("the session has ended")
    return row


def revoke_session_tokens(
    db: Session, session_id: int, *, now: dt.datetime, reason: str, actor: User | str = SYSTEM_ACTOR
) -> int:
    """Revoke every live token of the session (flushed, audited when any, not committed).

    Returns how many were revoked.
    """
    rows = db.scalars(
        sa.select(PatientViewToken).where(
            PatientViewToken.session_id == session_id, PatientViewToken.revoked_at.is_(None)
        )
    ).all()
    for row in rows:
        row.revoked_at = now
        row.revoked_reason = reason[:120]
    if rows:
        db.flush()
        record_audit(
            db, actor=actor, action="patient_view.revoke", object_type="session",
            object_id=session_id,
            detail={"token_ids": [row.id for row in rows], "reason": reason[:120]},
        )  # fmt: skip
    return len(rows)


def page_url(origin: str, token: str) -> str:
    """The patient screen's address on ``origin`` (scheme://host[:port]), the token in the
    fragment."""
    return f"{origin.rstrip('/')}{PAGE_PATH}#token={token}"


def qr_svg_data_uri(url: str) -> str:
    """The QR code of ``url`` as an SVG ``data:`` URI (an <img> shows it; made here, so the
    page needs no network and no extra script)."""
    data_uri: str = segno.make(url, error="m").svg_data_uri(scale=6, border=2)
    return data_uri
