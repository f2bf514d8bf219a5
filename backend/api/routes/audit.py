"""The audit log, for admins: list (filtered, paged), export as CSV, verify the hash chain.

Filters, all optional and combined with AND: ``actor`` (username as recorded), ``user_id``,
``subject_id`` or ``subject_code`` (events on the subject and on its sessions), ``action``
(exact, or a prefix ending in ``.`` such as ``subject.``), ``outcome``, and the time range
``from`` (inclusive) / ``to`` (exclusive; a date includes that whole day). Newest first.
Reading or exporting the log is itself audited. "Who looked at subject S-014 this month":
``GET /api/v1/audit?subject_code=S-014&from=2026-12-01&to=2026-12-31`` (docs/api.md).
"""

from __future__ import annotations

import csv
import datetime as dt
import io
import json
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Annotated, Any, Final

import sqlalchemy as sa
from fastapi import APIRouter, Depends, Query
from fastapi.responses import StreamingResponse
from sqlalchemy.orm import Session, sessionmaker

from backend.api.deps import (
    MAX_ID,
    AdminUser,
    Pagination,
    QueryTime,
    SessionDep,
    query_time_bound,
)
from backend.audit import record_audit, verify_audit_chain
from backend.errors import InvalidInput, NotFound
from backend.models import AuditEvent, AuditOutcome, Subject
from backend.schemas.audit import AuditEventPublic, AuditEventsPublic, AuditVerifyPublic

router = APIRouter(prefix="/audit", tags=["audit"])

CSV_COLUMNS: Final = (
    "id", "at", "actor_id", "actor", "action", "object_type", "object_id", "subject_id",
    "subject_code", "outcome", "detail", "prev_hash", "row_hash",
)  # fmt: skip
_CSV_BATCH: Final = 500
# A cell starting with one of these is a formula to a spreadsheet: quote it as text.
_FORMULA_START: Final = ("=", "+", "-", "@", "\t", "\r")


@dataclass(frozen=True, slots=True)
class AuditFilter:
    """Validated filters, as SQL conditions and as the JSON the audit of the read records."""

    conditions: tuple[sa.ColumnElement[bool], ...]
    described: dict[str, Any]


def get_audit_filter(  # noqa: PLR0917 - FastAPI passes query parameters by keyword
    db: SessionDep,
    actor: Annotated[str | None, Query(max_length=128, description="username as recorded")] = None,
    user_id: Annotated[int | None, Query(ge=1, le=MAX_ID)] = None,
    subject_id: Annotated[int | None, Query(ge=1, le=MAX_ID)] = None,
    subject_code: Annotated[
        str | None, Query(min_length=1, max_length=64, description="the subject's current code")
    ] = None,
    action: Annotated[
        str | None,
        Query(max_length=64, description="exact action, or a prefix ending in '.' (subject.)"),
    ] = None,
    outcome: AuditOutcome | None = None,
    date_from: Annotated[
        QueryTime | None,
        Query(alias="from", description="at or after; a time without zone is UTC"),
    ] = None,
    date_to: Annotated[
        QueryTime | None,
        Query(alias="to", description="before; a date includes that whole day"),
    ] = None,
) -> AuditFilter:
    """The filters of the list and export routes.

    Filters combine with AND: a ``subject_id`` and a ``subject_code`` of different subjects
    select nothing.

    Raises:
        NotFound: an unknown ``subject_code`` (a typo must not read as "nobody looked").
        InvalidInput: ``to`` not after ``from``.
    """
    conditions: list[sa.ColumnElement[bool]] = []
    if subject_code is not None:
        found = db.scalar(sa.select(Subject.id).where(Subject.code == subject_code.strip()))
        if found is None:
            raise NotFound(f"subject_code: no subject with code {subject_code!r}")
        conditions.append(AuditEvent.subject_id == found)
    if subject_id is not None:
        conditions.append(AuditEvent.subject_id == subject_id)
    if actor:
        conditions.append(AuditEvent.actor == actor.strip())
    if user_id is not None:
        conditions.append(AuditEvent.actor_id == user_id)
    if action:
        if action.endswith("."):
            escaped = action.replace("\\", "\\\\").replace("%", "\\%").replace("_", "\\_")
            conditions.append(AuditEvent.action.like(escaped + "%", escape="\\"))
        else:
            conditions.append(AuditEvent.action == action)
    if outcome is not None:
        conditions.append(AuditEvent.outcome == outcome)
    start = None if date_from is None else query_time_bound(date_from, end=False)
    stop = None if date_to is None else query_time_bound(date_to, end=True)
    if start is not None and stop is not None and stop <= start:
        raise InvalidInput("to", "must be after from")
    if start is not None:
        conditions.append(AuditEvent.at >= start)
    if stop is not None:
        conditions.append(AuditEvent.at < stop)
    described = {
        "actor": actor, "user_id": user_id, "subject_id": subject_id,
        "subject_code": subject_code, "action": action,
        "outcome": outcome, "from": None if start is None else start.isoformat(),
        "to": None if stop is None else stop.isoformat(),
    }  # fmt: skip
    return AuditFilter(tuple(conditions), {k: v for k, v in described.items() if v is not None})


AuditFilterDep = Annotated[AuditFilter, Depends(get_audit_filter)]


def _rows(
    db: Session,
    audit_filter: AuditFilter,
    *,
    limit: int,
    offset: int = 0,
    before: int | None = None,
) -> list[tuple[AuditEvent, str | None]]:
    query = (
        sa.select(AuditEvent, Subject.code)
        .outerjoin(Subject, Subject.id == AuditEvent.subject_id)
        .where(*audit_filter.conditions)
    )
    if before is not None:
        query = query.where(AuditEvent.id < before)
    query = query.order_by(AuditEvent.id.desc()).limit(limit).offset(offset)
    return [(event, code) for event, code in db.execute(query).all()]


def _public(event: AuditEvent, code: str | None) -> AuditEventPublic:
    return AuditEventPublic(
        id=event.id, at=event.at, actor_id=event.actor_id, actor=event.actor,
        action=event.action, object_type=event.object_type, object_id=event.object_id,
        subject_id=event.subject_id, subject_code=code, outcome=event.outcome,
        detail=event.detail, row_hash=event.row_hash,
    )  # fmt: skip


@router.get("", response_model=AuditEventsPublic)
def list_audit_events(
    admin: AdminUser, db: SessionDep, page: Pagination, audit_filter: AuditFilterDep
) -> AuditEventsPublic:
    """Audit events, newest first, filtered (see the module text); ``count`` is before paging."""
    count = db.scalar(
        sa.select(sa.func.count()).select_from(AuditEvent).where(*audit_filter.conditions)
    )
    items = [_public(event, code) for event, code in
             _rows(db, audit_filter, limit=page.limit, offset=page.offset)]  # fmt: skip
    record_audit(db, actor=admin, action="audit.read", object_type="audit", object_id=None,
                 detail={"filters": audit_filter.described, "returned": len(items)})  # fmt: skip
    db.commit()
    return AuditEventsPublic(items=items, count=count or 0)


def _csv_cell(value: object) -> str:
    if value is None:
        return ""
    if isinstance(value, dt.datetime):
        return value.isoformat()
    text = json.dumps(value, sort_keys=True) if isinstance(value, dict) else str(value)
    return "'" + text if text.startswith(_FORMULA_START) else text


def _csv_line(values: list[object]) -> str:
    buffer = io.StringIO()
    csv.writer(buffer, lineterminator="\r\n").writerow([_csv_cell(v) for v in values])
    return buffer.getvalue()


def _iter_csv(factory: sessionmaker[Session], audit_filter: AuditFilter) -> Iterator[bytes]:
    """Every matching event, newest first, in batches (each its own short read)."""
    yield _csv_line(list(CSV_COLUMNS)).encode()
    before: int | None = None
    while True:
        with factory() as db:
            batch = _rows(db, audit_filter, limit=_CSV_BATCH, before=before)
        if not batch:
            return
        yield "".join(
            _csv_line([event.id, event.at, event.actor_id, event.actor, event.action,
                       event.object_type, event.object_id, event.subject_id, code,
                       event.outcome, event.detail, event.prev_hash, event.row_hash])
            for event, code in batch
        ).encode()  # fmt: skip
        before = batch[-1][0].id


@router.get(
    "/export.csv",
    response_class=StreamingResponse,
    responses={200: {"content": {"text/csv": {}}, "description": "the matching events as CSV"}},
)
def export_audit_csv(
    admin: AdminUser, db: SessionDep, audit_filter: AuditFilterDep
) -> StreamingResponse:
    """Every matching event as CSV (UTF-8, header row, newest first; ``detail`` as JSON)."""
    record_audit(db, actor=admin, action="audit.export", object_type="audit", object_id=None,
                 detail={"filters": audit_filter.described})  # fmt: skip
    db.commit()
    factory = sessionmaker(bind=db.get_bind(), expire_on_commit=False)
    return StreamingResponse(
        _iter_csv(factory, audit_filter),
        media_type="text/csv; charset=utf-8",
        headers={"Content-Disposition": 'attachment; filename="audit-log.csv"'},
    )


@router.get("/verify", response_model=AuditVerifyPublic)
def verify_audit_log(admin: AdminUser, db: SessionDep) -> AuditVerifyPublic:
    """Check the whole hash chain (as ``helrr audit verify`` does); the check is audited."""
    result = verify_audit_chain(db)
    db.rollback()
    record_audit(db, actor=admin, action="audit.verify", object_type="audit", object_id=None,
                 outcome="ok" if result.ok else "error",
                 detail={"n_events": result.n_rows, "broken_id": result.broken_id})  # fmt: skip
    db.commit()
    return AuditVerifyPublic(ok=result.ok, n_events=result.n_rows, last_id=result.last_id,
                             broken_id=result.broken_id, message=result.message)  # fmt: skip
