"""The audit log: one row per read, export or change of subject data, and per security event.

:func:`record_audit` adds the row to the caller's session without committing, so the event and
the change it describes are stored in the same transaction. A refused request has nothing else
to commit: :func:`record_denied` commits its event on its own. ``detail`` holds ids, field names
and counts — never the identifying values themselves, nor secrets.

Rows are chained (``backend.audit_chain``). Writers are serialised by updating the chain head
before reading the previous hash: on PostgreSQL the UPDATE takes the head row's lock, held to
the end of the transaction, so the next writer reads the committed hash only afterwards; on
SQLite the UPDATE is the transaction's first write (or a later one), so it holds the database's
write lock. The lock is held until the caller commits, so callers commit promptly.
:func:`verify_audit_chain` checks the whole table (``helrr audit verify``).
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from typing import Any, Final

import sqlalchemy as sa
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.orm import Session

from backend.audit_chain import GENESIS_HASH, ChainResult, ChainRow, row_hash, verify_chain
from backend.models import (
    AuditChainHead,
    AuditEvent,
    AuditOutcome,
    Robot,
    TrainingSession,
    User,
    utcnow,
)

logger = logging.getLogger(__name__)

SYSTEM_ACTOR = "system"
HEAD_ID: Final = 1
_VERIFY_BATCH: Final = 1000

Actor = User | Robot | str


def actor_name(actor: Actor) -> str:
    """The text stored in ``audit_events.actor``: a username, ``robot:<name>`` or ``system``."""
    if isinstance(actor, User):
        return actor.username
    if isinstance(actor, Robot):
        return f"robot:{actor.name}"
    return actor


def _lock_chain_head(db: Session) -> AuditChainHead:
    """Take the chain's write lock and return its head (created when missing: an empty table)."""
    bump = (
        sa.update(AuditChainHead)
        .where(AuditChainHead.id == HEAD_ID)
        .values(n_events=AuditChainHead.n_events)
        .execution_options(synchronize_session=False)
    )
    result: sa.CursorResult[Any] = db.execute(bump)  # type: ignore[assignment]
    if result.rowcount == 0:
        dialect = db.get_bind().dialect.name
        insert = postgresql.insert if dialect == "postgresql" else sqlite.insert
        db.execute(
            insert(AuditChainHead)
            .values(id=HEAD_ID, last_event_id=None, last_hash=GENESIS_HASH, n_events=0)
            .on_conflict_do_nothing(index_elements=["id"])
        )
        db.execute(bump)
    head = db.get(AuditChainHead, HEAD_ID, populate_existing=True)
    assert head is not None
    return head


def _next_event_id(db: Session) -> int:
    if db.get_bind().dialect.name == "postgresql":
        value = db.scalar(sa.text("SELECT nextval(pg_get_serial_sequence('audit_events', 'id'))"))
    else:
        value = db.scalar(sa.select(sa.func.coalesce(sa.func.max(AuditEvent.id), 0) + 1))
    assert value is not None
    return int(value)


def _subject_of(db: Session, object_type: str, object_id: object | None) -> int | None:
    if object_id is None:
        return None
    if object_type == "subject":
        return int(str(object_id)) if str(object_id).isdigit() else None
    if object_type == "session" and str(object_id).isdigit():
        return db.scalar(
            sa.select(TrainingSession.subject_id).where(TrainingSession.id == int(str(object_id)))
        )
    return None


def record_audit(
    db: Session,
    *,
    actor: Actor,
    action: str,
    object_type: str,
    object_id: object | None,
    outcome: AuditOutcome = "ok",
    detail: dict[str, Any] | None = None,
    subject_id: int | None = None,
) -> AuditEvent:
    """Add an audit event to ``db`` (flushed, chained, not committed).

    Args:
        db: the request's session; the caller commits it with the change being audited.
        actor: the user or robot acting, or a free text such as ``"system"``.
        action: a dotted verb, e.g. ``"subject.read"``, ``"subject.update"``, ``"auth.login"``.
        object_type: the kind of object, e.g. ``"subject"``, ``"session"``.
        object_id: its id (stored as text), or None for list reads and logins of unknown users.
        outcome: ``"ok"``, ``"denied"`` or ``"error"``.
        detail: JSON-serialisable context: ids, field names, counts — no identifying values.
        subject_id: the subject concerned; derived from a subject or session object when None.
    Returns:
        The new event.
    """
    if subject_id is None:
        subject_id = _subject_of(db, object_type, object_id)
    head = _lock_chain_head(db)
    event = AuditEvent(
        id=_next_event_id(db),
        at=utcnow(),
        actor_id=actor.id if isinstance(actor, User) else None,
        actor=actor_name(actor)[:128],
        action=action,
        object_type=object_type,
        object_id=None if object_id is None else str(object_id),
        subject_id=subject_id,
        outcome=outcome,
        detail=detail,
        prev_hash=head.last_hash,
    )
    # The hash covers the id, so the id is taken before the insert (the row can never be
    # updated afterwards): still under the head's lock, hence in chain order.
    event.row_hash = row_hash(_chain_row(event))
    db.add(event)
    head.last_event_id = event.id
    head.last_hash = event.row_hash
    head.n_events = head.n_events + 1
    db.flush()
    return event


def _chain_row(event: AuditEvent) -> ChainRow:
    return ChainRow(
        id=event.id,
        at=event.at,
        actor_id=event.actor_id,
        actor=event.actor,
        action=event.action,
        object_type=event.object_type,
        object_id=event.object_id,
        subject_id=event.subject_id,
        outcome=event.outcome,
        detail=event.detail,
        prev_hash=event.prev_hash,
        row_hash=event.row_hash,
    )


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


def _iter_chain_rows(db: Session) -> Iterator[ChainRow]:
    after = 0
    while True:
        batch = db.scalars(
            sa.select(AuditEvent).where(AuditEvent.id > after).order_by(AuditEvent.id)
            .limit(_VERIFY_BATCH)
        ).all()  # fmt: skip
        if not batch:
            return
        for event in batch:
            yield _chain_row(event)
        after = batch[-1].id
        db.expunge_all()


def verify_audit_chain(db: Session) -> ChainResult:
    """Walk the whole audit table in id order and check its hash chain and head.

    Returns:
        The rows checked and, when tampered with, the first broken row's id and why.
    """
    head = db.get(AuditChainHead, HEAD_ID)
    return verify_chain(
        _iter_chain_rows(db),
        head_id=None if head is None else head.last_event_id,
        head_hash=None if head is None else head.last_hash,
        head_count=None if head is None else head.n_events,
    )
