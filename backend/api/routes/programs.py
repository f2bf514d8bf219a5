"""Program templates (``/programs``) and "repeat the last session"
(``/subjects/{id}/last-plan``).

Who may do what: every signed-in role reads templates, as it reads sessions (a template names
no one); only admins and therapists write them, a subject's templates only admins and the
subject's care team (``backend.care_team``), and a subject's template's free-text ``notes`` are
shown only to them. Clinic templates (no subject) are written by any admin or therapist. Every
create, change and deletion is audited, in the same transaction; a refusal is audited too.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Annotated, Any

import sqlalchemy as sa
from fastapi import APIRouter, Query, status
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from backend.api.deps import ClinicalUser, CurrentUser, IdPath, Pagination, SessionDep
from backend.api.routes.subjects import get_subject
from backend.audit import record_audit
from backend.care_team import access_by_subject, access_of, require_care_team
from backend.errors import Conflict, InvalidInput, NotFound
from backend.models import ProgramTemplate, SessionMode, Subject, TrainingSession, User
from backend.schemas.programs import (
    ProgramScope,
    ProgramTemplateCreate,
    ProgramTemplatePublic,
    ProgramTemplatesPublic,
    ProgramTemplateUpdate,
    segments_fit_mode,
)
from backend.schemas.sessions import SessionCreate, session_spec, trajectory_json
from controller.session import SegmentSpec

router = APIRouter(tags=["programs"])

PROGRAMS = "/programs"


def _template_view(template: ProgramTemplate, *, full: bool) -> ProgramTemplatePublic:
    return ProgramTemplatePublic(
        id=template.id,
        name=template.name,
        scope="clinic" if template.subject_id is None else "subject",
        subject_id=template.subject_id,
        mode=template.mode,
        segments=[SegmentSpec.model_validate(segment) for segment in template.segments],
        total_duration_s=math.fsum(float(s["duration_s"]) for s in template.segments),
        notes=template.notes if full else None,
        created_by_id=template.created_by_id,
        created_at=template.created_at,
        updated_at=template.updated_at,
    )


def _full_access(db: Session, user: User, template: ProgramTemplate) -> bool:
    if template.subject_id is None:
        return user.role in ("admin", "therapist")
    return access_of(db, user=user, subject_id=template.subject_id) == "full"


def _get_template(db: Session, template_id: int) -> ProgramTemplate:
    template = db.get(ProgramTemplate, template_id)
    if template is None:
        raise NotFound(f"no program template {template_id}")
    return template


def _require_writer(db: Session, user: User, subject_id: int | None, action: str) -> None:
    """Admins and therapists write clinic templates (ClinicalUser already checked the role);
    a subject's only its care team."""
    if subject_id is None:
        return
    subject = get_subject(db=db, subject_id=subject_id)
    require_care_team(db, user=user, subject=subject, action=action,
                      doing="change the program templates of")  # fmt: skip


def _check_fits_mode(mode: SessionMode, segments: Sequence[SegmentSpec | dict[str, Any]]) -> None:
    problem = segments_fit_mode(mode, segments)
    if problem is not None:
        raise InvalidInput(*problem)


def _name_taken(db: Session, *, name: str, subject_id: int | None, other_than: int | None) -> bool:
    scope = (
        ProgramTemplate.subject_id.is_(None)
        if subject_id is None
        else ProgramTemplate.subject_id == subject_id
    )
    query = sa.select(ProgramTemplate.id).where(scope, ProgramTemplate.name == name)
    if other_than is not None:
        query = query.where(ProgramTemplate.id != other_than)
    return db.scalar(query) is not None


def _taken_message(name: str, subject_id: int | None) -> str:
    where = "the clinic's" if subject_id is None else f"subject {subject_id}'s"
    return f"name: {name!r} is taken among {where} program templates"


def _commit_unique_name(db: Session, name: str, subject_id: int | None) -> None:
    # The unique indexes decide when two requests race past the check before it.
    try:
        db.commit()
    except IntegrityError as exc:
        db.rollback()
        raise Conflict(_taken_message(name, subject_id)) from exc


@router.post(PROGRAMS, response_model=ProgramTemplatePublic, status_code=status.HTTP_201_CREATED)
def create_template(
    body: ProgramTemplateCreate, user: ClinicalUser, db: SessionDep
) -> ProgramTemplatePublic:
    """Save a program template for a subject (its care team) or for the clinic."""
    if body.subject_id is not None:
        subject = db.get(Subject, body.subject_id)
        if subject is None:
            raise NotFound(f"subject_id: no subject with id {body.subject_id}")
        if subject.erased_at is not None:
            raise Conflict(f"subject_id: subject {subject.code} has been erased")
    _require_writer(db, user, body.subject_id, "program.create")
    _check_fits_mode(body.mode, body.segments)
    if _name_taken(db, name=body.name, subject_id=body.subject_id, other_than=None):
        raise Conflict(_taken_message(body.name, body.subject_id))
    template = ProgramTemplate(
        name=body.name,
        subject_id=body.subject_id,
        mode=body.mode,
        segments=[segment.model_dump(mode="json") for segment in body.segments],
        notes=body.notes,
        created_by_id=user.id,
    )
    db.add(template)
    db.flush()
    record_audit(
        db, actor=user, action="program.create", object_type="program_template",
        object_id=template.id, subject_id=template.subject_id,
        detail={"scope": "clinic" if body.subject_id is None else "subject",
                "segments": len(body.segments)},
    )  # fmt: skip
    _commit_unique_name(db, body.name, body.subject_id)
    return _template_view(template, full=True)


@router.get(PROGRAMS, response_model=ProgramTemplatesPublic)
def list_templates(
    user: CurrentUser,
    db: SessionDep,
    page: Pagination,
    subject_id: Annotated[
        int | None,
        Query(ge=1, le=2**31 - 1, description="the clinic's templates and this subject's"),
    ] = None,
    scope: Annotated[
        ProgramScope | None,
        Query(description="clinic: the clinic's only; subject: subjects' only (of subject_id)"),
    ] = None,
) -> ProgramTemplatesPublic:
    """Templates by scope (the clinic's first) and name."""
    query = sa.select(ProgramTemplate)
    if scope == "clinic":
        query = query.where(ProgramTemplate.subject_id.is_(None))
    elif scope == "subject":
        query = query.where(ProgramTemplate.subject_id.is_not(None))
        if subject_id is not None:
            query = query.where(ProgramTemplate.subject_id == subject_id)
    elif subject_id is not None:
        query = query.where(
            sa.or_(ProgramTemplate.subject_id.is_(None), ProgramTemplate.subject_id == subject_id)
        )
    count = db.scalar(sa.select(sa.func.count()).select_from(query.subquery())) or 0
    rows = db.scalars(
        query.order_by(
            ProgramTemplate.subject_id.is_not(None), ProgramTemplate.name, ProgramTemplate.id
        )
        .limit(page.limit)
        .offset(page.offset)
    ).all()
    access = access_by_subject(
        db, user=user, subject_ids={row.subject_id for row in rows if row.subject_id is not None}
    )
    clinician = user.role in ("admin", "therapist")
    return ProgramTemplatesPublic(
        items=[
            _template_view(
                row,
                full=clinician if row.subject_id is None else access[row.subject_id] == "full",
            )
            for row in rows
        ],
        count=count,
    )


@router.get(PROGRAMS + "/{template_id}", response_model=ProgramTemplatePublic)
def read_template(template_id: IdPath, user: CurrentUser, db: SessionDep) -> ProgramTemplatePublic:
    template = _get_template(db, template_id)
    return _template_view(template, full=_full_access(db, user, template))


@router.patch(PROGRAMS + "/{template_id}", response_model=ProgramTemplatePublic)
def update_template(
    template_id: IdPath, body: ProgramTemplateUpdate, user: ClinicalUser, db: SessionDep
) -> ProgramTemplatePublic:
    """Change the fields given (``notes: null`` clears them); the scope stays."""
    template = _get_template(db, template_id)
    _require_writer(db, user, template.subject_id, "program.update")
    changes: dict[str, Any] = body.model_dump(mode="json", exclude_unset=True)
    segments = body.segments if body.segments is not None else template.segments
    _check_fits_mode(body.mode or template.mode, segments)
    name = changes.get("name", template.name)
    if "name" in changes and _name_taken(
        db, name=name, subject_id=template.subject_id, other_than=template.id
    ):
        raise Conflict(_taken_message(name, template.subject_id))
    changed = sorted(key for key, value in changes.items() if getattr(template, key) != value)
    for key in changed:
        setattr(template, key, changes[key])
    if changed:
        record_audit(
            db, actor=user, action="program.update", object_type="program_template",
            object_id=template.id, subject_id=template.subject_id, detail={"fields": changed},
        )  # fmt: skip
    _commit_unique_name(db, name, template.subject_id)
    return _template_view(template, full=True)


@router.delete(PROGRAMS + "/{template_id}", status_code=status.HTTP_204_NO_CONTENT)
def delete_template(template_id: IdPath, user: ClinicalUser, db: SessionDep) -> None:
    template = _get_template(db, template_id)
    _require_writer(db, user, template.subject_id, "program.delete")
    record_audit(
        db, actor=user, action="program.delete", object_type="program_template",
        object_id=template.id, subject_id=template.subject_id, detail={"name": template.name},
    )  # fmt: skip
    db.delete(template)
    db.commit()


# Unset fields stay out: the trajectory's of the other kind would be refused by POST /sessions.
@router.get(
    "/subjects/{subject_id}/last-plan",
    response_model=SessionCreate,
    response_model_exclude_unset=True,
)
def last_plan(subject_id: IdPath, user: CurrentUser, db: SessionDep) -> dict[str, Any]:
    """The plan of the subject's latest session, as a ``POST /sessions`` body with its current
    parameters (those changed during it included), to plan the same again. The leg keeps a
    hip measured at set-up and the ankle's offset; its limits are the subject's as they are
    now. 404 when the subject has no session."""
    subject = get_subject(db=db, subject_id=subject_id)
    row = db.scalars(
        sa.select(TrainingSession)
        .where(TrainingSession.subject_id == subject.id)
        .order_by(TrainingSession.created_at.desc(), TrainingSession.id.desc())
        .limit(1)
    ).first()
    if row is None:
        raise NotFound(f"subject {subject.code} has no session to repeat")
    spec = session_spec(row)
    body = spec.model_dump(mode="json", exclude={"session_id", "leg"})
    body["trajectory"] = trajectory_json(spec.trajectory)
    if spec.leg is not None:
        body["leg"] = {"ankle_offset_mm": list(spec.leg.ankle_offset_mm)}
        if spec.leg.hip_source == "measured":
            body["leg"]["hip_mm"] = list(spec.leg.hip_mm)
    record_audit(
        db, actor=user, action="session.last_plan.read", object_type="session",
        object_id=row.id, detail={"subject_id": subject.id},
    )  # fmt: skip
    db.commit()
    return {**body, "subject_id": subject.id, "robot_id": row.robot_id, "synthetic": row.synthetic}
