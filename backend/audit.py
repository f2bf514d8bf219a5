"""The audit log: one row per read, export or change of subject data, and per security event.

:func:`record_audit` adds the row to the caller's session without committing, so the event and
the change it describes are stored in the same transaction. A refused request has nothing else
to commit: :func:`record_denied` commits its event on its own. ``detail`` holds ids, field names
and counts — never the identifying values themselves, nor secrets.
"""

from __future__ import annotations

import logging
from typing import Any

from sqlalchemy.orm import Session

from backend.models import AuditEvent, AuditOutcome, Robot, User

logger = logging.getLogger(__name__)

SYSTEM_ACTOR = "system"

Actor = User | Robot | str


def actor_name(actor: Actor) -> str:
    """The text stored in ``audit_events.actor``: a username, ``robot:<name>`` or ``system``."""
    if isinstance(actor, User):
        return actor.username
    if isinstance(actor, Robot):
        return f"robot:{actor.name}"
    return actor


def record_audit(
    db: Session,
    *,
    actor: Actor,
    action: str,
    object_type: str,
    object_id: object | None,
    outcome: AuditOutcome = "ok",
    detail: dict[str, Any] | None = None,
) -> AuditEvent:
    """Add an audit event to ``db`` (flushed, not committed).

    Args:
        db: the request's session; the caller commits it with the change being audited.
        actor: the user or robot acting, or a free text such as ``"system"``.
        action: a dotted verb, e.g. ``"subject.read"``, ``"subject.update"``, ``"auth.login"``.
        object_type: the kind of object, e.g. ``"subject"``, ``"session"``.
        object_id: its id (stored as text), or None for list reads and logins of unknown users.
        outcome: ``"ok"``, ``"denied"`` or ``"error"``.
        detail: JSON-serialisable context: ids, field names, counts — no identifying values.
    Returns:
        The new event.
    """
    event = AuditEvent(
        actor_id=actor.id if isinstance(actor, User) else None,
        actor=actor_name(actor)[:128],
        action=action,
        object_type=object_type,
        object_id=None if object_id is None else str(object_id),
        outcome=outcome,
        detail=detail,
    )
    db.add(event)
    db.flush()
    return event


def record_denied(
    db: Session,
    *,
    actor: Actor,
    action: str,
    object_type: str,
    object_id: object | None = None,
    detail: dict[str, Any] | None = None,
) -> None:
    """Store a refused attempt at once: the request is about to fail and roll back."""
    db.rollback()
    record_audit(
        db,
        actor=actor,
        action=action,
        object_type=object_type,
        object_id=object_id,
        outcome="denied",
        detail=detail,
    )
    db.commit()
    logger.info("denied %s on %s %s to %s", action, object_type, object_id, actor_name(actor))
