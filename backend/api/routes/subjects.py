"""Subjects: pseudonymous records (all roles read), identifying details apart, and erasure
(admins). Identifying details, free-text notes and changes are for admins and the subject's
care team (``backend.care_team``); other therapists and researchers get the pseudonymous record,
and a refusal is audited. A therapist who registers a subject joins its care team.

Every read, list, change and erasure of subject data writes an audit event, in the same
transaction as the change.

**Erasure** (``DELETE /subjects/{id}``) keeps what the research record needs and removes what
identifies the person:
- the identity row (full name, date of birth, contact) is deleted;
- the code is replaced by a fresh random pseudonym ``erased-<hex>``, which cuts the link to any
  key list kept outside this system;
- the free-text fields (``notes``, ``diagnosis``) and the birth year are cleared;
- sex, affected side and body measurements stay (they are needed to interpret the telemetry);
- ``erased_at`` is set; an erased subject can no longer be changed and is left out of lists
  unless ``include_erased=true``.
The subject's training sessions, telemetry, questionnaires and safety events are kept, attached
to the pseudonymised record; so is the audit trail (which never stored identifying values).
"""

from __future__ import annotations

import logging
import secrets
from typing import Annotated, Any

import sqlalchemy as sa
from fastapi import APIRouter, Query, status
from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from backend.api.deps import (
    AdminUser,
    ClinicalUser,
    ClockDep,
    CurrentUser,
    IdPath,
    Pagination,
    QueryFlag,
    SessionDep,
)
from backend.api.routes.users import like_pattern
from backend.audit import record_audit
from backend.care_team import Access, access_by_subject, access_of, add_member, require_care_team
from backend.errors import Conflict, NotFound
from backend.models import Subject, SubjectIdentity
from backend.schemas.subjects import (
    SubjectCreate,
    SubjectIdentityIn,
    SubjectIdentityPublic,
    SubjectPublic,
    SubjectsPublic,
    SubjectUpdate,
)

logger = logging.getLogger(__name__)

router = APIRouter(prefix="/subjects", tags=["subjects"])

ERASED_CODE_PREFIX = "erased-"
# Cleared on erasure: free text may name the person; the birth year narrows them down.
_ERASED_FIELDS = ("notes", "diagnosis", "birth_year")
# Never null in the table: a PATCH sending null for these is refused, not applied.
_REQUIRED_FIELDS = ("code", "affected_side", "spasm_response")
_PUBLIC_FIELDS = tuple(name for name in SubjectPublic.model_fields if name != "access")


def get_subject(*, db: Session, subject_id: int) -> Subject:
    """The subject with ``subject_id``, or NotFound."""
    subject = db.get(Subject, subject_id)
    if subject is None:
        raise NotFound(f"no subject {subject_id}")
    return subject


def subject_view(subject: Subject, access: Access) -> SubjectPublic:
    """The subject as a caller with ``access`` may see it (no free-text notes unless full)."""
    public = SubjectPublic.model_validate(
        {**{name: getattr(subject, name) for name in _PUBLIC_FIELDS}, "access": access}
    )
    if access != "full":
        public = public.model_copy(update={"notes": None})
    return public


def _refuse_if_erased(subject: Subject) -> None:
    if subject.erased_at is not None:
        raise Conflict(f"subject {subject.id} was erased and cannot be changed")


def _commit_unique_code(db: Session, code: str) -> None:
    try:
        db.commit()
    except IntegrityError as exc:
        db.rollback()
        raise Conflict(f"subject code {code!r} is taken") from exc


@router.post("", response_model=SubjectPublic, status_code=status.HTTP_201_CREATED)
def create_subject(body: SubjectCreate, user: ClinicalUser, db: SessionDep) -> SubjectPublic:
    """Register a subject under a pseudonymous code, optionally with identifying details."""
    if db.scalar(select(Subject.id).where(Subject.code == body.code)) is not None:
        raise Conflict(f"subject code {body.code!r} is taken")
    subject = Subject(**body.model_dump(exclude={"identity"}))
    db.add(subject)
    db.flush()
    if body.identity is not None:
        db.add(SubjectIdentity(subject_id=subject.id, **body.identity.model_dump()))
    joined = user.role == "therapist" and add_member(
        db, subject_id=subject.id, user_id=user.id, added_by=user
    )
    record_audit(
        db,
        actor=user,
        action="subject.create",
        object_type="subject",
        object_id=subject.id,
        detail={"identity": body.identity is not None, "care_team": [user.id] if joined else []},
    )
    _commit_unique_code(db, body.code)
    return subject_view(subject, "full")


@router.get("", response_model=SubjectsPublic)
def list_subjects(
    user: CurrentUser,
    db: SessionDep,
    page: Pagination,
    search: Annotated[
        str | None, Query(max_length=100, description="part of the code or the diagnosis")
    ] = None,
    include_erased: Annotated[QueryFlag, Query(description="list erased subjects too")] = False,
) -> SubjectsPublic:
    """Subjects by code; ``search`` matches code or diagnosis, case-insensitively."""
    query = select(Subject)
    if not include_erased:
        query = query.where(Subject.erased_at.is_(None))
    if search:
        pattern = like_pattern(search)
        query = query.where(
            sa.or_(
                func.lower(Subject.code).like(pattern, escape="\\"),
                func.lower(Subject.diagnosis).like(pattern, escape="\\"),
            )
        )
    count = db.scalar(select(func.count()).select_from(query.subquery())) or 0
    rows = db.scalars(
        query.order_by(Subject.code, Subject.id).limit(page.limit).offset(page.offset)
    ).all()
    access = access_by_subject(db, user=user, subject_ids=[row.id for row in rows])
    record_audit(
        db,
        actor=user,
        action="subject.list",
        object_type="subject",
        object_id=None,
        detail={"ids": [row.id for row in rows], "count": count, "search": bool(search),
                "full": [row.id for row in rows if access[row.id] == "full"]},
    )  # fmt: skip
    db.commit()
    return SubjectsPublic(items=[subject_view(row, access[row.id]) for row in rows], count=count)


@router.get("/{subject_id}", response_model=SubjectPublic)
def read_subject(subject_id: IdPath, user: CurrentUser, db: SessionDep) -> SubjectPublic:
    subject = get_subject(db=db, subject_id=subject_id)
    access = access_of(db, user=user, subject_id=subject.id)
    record_audit(db, actor=user, action="subject.read", object_type="subject",
                 object_id=subject.id, detail={"access": access})  # fmt: skip
    db.commit()
    return subject_view(subject, access)


@router.patch("/{subject_id}", response_model=SubjectPublic)
def update_subject(
    subject_id: IdPath, body: SubjectUpdate, user: ClinicalUser, db: SessionDep
) -> SubjectPublic:
    """Change the fields given; ``null`` clears an optional field (admins and the care team)."""
    subject = get_subject(db=db, subject_id=subject_id)
    require_care_team(db, user=user, subject=subject, action="subject.update", doing="change")
    _refuse_if_erased(subject)
    changes: dict[str, Any] = body.model_dump(exclude_unset=True)
    for name in _REQUIRED_FIELDS:
        if name in changes and changes[name] is None:
            del changes[name]
    if "code" in changes and changes["code"] != subject.code:
        taken = db.scalar(select(Subject.id).where(Subject.code == changes["code"]))
        if taken is not None:
            raise Conflict(f"subject code {changes['code']!r} is taken")
    changed = sorted(name for name, value in changes.items() if getattr(subject, name) != value)
    for name in changed:
        setattr(subject, name, changes[name])
    if changed:
        record_audit(
            db,
            actor=user,
            action="subject.update",
            object_type="subject",
            object_id=subject.id,
            detail={"fields": changed},
        )
    _commit_unique_code(db, subject.code)
    return subject_view(subject, "full")


@router.delete("/{subject_id}", response_model=SubjectPublic)
def erase_subject(
    subject_id: IdPath, admin: AdminUser, db: SessionDep, clock: ClockDep
) -> SubjectPublic:
    """Erase a subject's identifying details and pseudonymise the record (see the module
    docstring for what is kept); returns the erased record. Erasing twice is a no-op."""
    subject = get_subject(db=db, subject_id=subject_id)
    if subject.erased_at is not None:
        return subject_view(subject, "full")
    had_identity = db.get(SubjectIdentity, subject.id) is not None
    db.execute(sa.delete(SubjectIdentity).where(SubjectIdentity.subject_id == subject.id))
    subject.code = ERASED_CODE_PREFIX + secrets.token_hex(8)
    for name in _ERASED_FIELDS:
        setattr(subject, name, None)
    subject.erased_at = clock()
    record_audit(
        db,
        actor=admin,
        action="subject.erase",
        object_type="subject",
        object_id=subject.id,
        detail={"identity_deleted": had_identity, "cleared": list(_ERASED_FIELDS)},
    )
    db.commit()
    logger.info("subject %s erased", subject.id)
    return subject_view(subject, "full")


@router.get("/{subject_id}/identity", response_model=SubjectIdentityPublic)
def read_identity(subject_id: IdPath, user: ClinicalUser, db: SessionDep) -> SubjectIdentity:
    """The subject's identifying details (admins and the subject's care team only)."""
    subject = get_subject(db=db, subject_id=subject_id)
    require_care_team(db, user=user, subject=subject, action="subject.identity.read",
                      doing="see the identifying details of")  # fmt: skip
    identity = db.get(SubjectIdentity, subject.id)
    record_audit(
        db,
        actor=user,
        action="subject.identity.read",
        object_type="subject",
        object_id=subject.id,
        detail={"found": identity is not None},
    )
    db.commit()
    if identity is None:
        if subject.erased_at is not None:
            raise NotFound(f"subject {subject_id} was erased: no identifying details remain")
        raise NotFound(f"no identifying details stored for subject {subject_id}")
    return identity


@router.put("/{subject_id}/identity", response_model=SubjectIdentityPublic)
def put_identity(
    subject_id: IdPath, body: SubjectIdentityIn, user: ClinicalUser, db: SessionDep
) -> SubjectIdentity:
    """Store (replace) the subject's identifying details (admins and the care team only)."""
    subject = get_subject(db=db, subject_id=subject_id)
    require_care_team(db, user=user, subject=subject, action="subject.identity.update",
                      doing="change the identifying details of")  # fmt: skip
    _refuse_if_erased(subject)
    identity = db.get(SubjectIdentity, subject.id)
    values = body.model_dump()
    if identity is None:
        identity = SubjectIdentity(subject_id=subject.id, **values)
        db.add(identity)
        changed = sorted(values)
    else:
        changed = sorted(name for name, value in values.items() if getattr(identity, name) != value)
        for name in changed:
            setattr(identity, name, values[name])
    record_audit(
        db,
        actor=user,
        action="subject.identity.update",
        object_type="subject",
        object_id=subject.id,
        detail={"fields": changed},
    )
    db.commit()
    return identity
