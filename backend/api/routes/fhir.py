"""HL7 FHIR R4 bundles (``backend.fhir``): one session's, a subject's, and the questionnaire.

Bundles are pseudonymous unless ``identity=true`` is asked for by someone who may read the
subject's identifying details (admins and the subject's care team; anyone else asking is
refused with 403, audited as denied); free text (a questionnaire's comment) only for them too.
Every bundle served is audited like an export.
"""

from __future__ import annotations

import json
from typing import Annotated, Any

from fastapi import APIRouter, Query
from fastapi.responses import Response
from sqlalchemy.orm import Session

from backend.api.deps import (
    ClockDep,
    CurrentUser,
    IdPath,
    QueryFlag,
    SessionDep,
    SettingsDep,
)
from backend.api.routes.sessions import get_session_or_404
from backend.api.routes.subjects import get_subject
from backend.audit import record_audit
from backend.care_team import access_of, require_care_team
from backend.fhir import QUESTIONNAIRE_ID, participation_questionnaire
from backend.fhir_records import session_fhir, subject_fhir
from backend.models import Subject, User

router = APIRouter(tags=["fhir"])

FHIR_JSON = "application/fhir+json"
IdentityQuery = Annotated[
    QueryFlag,
    Query(description="include the subject's name and date of birth (admins and therapists only)"),
]


def _fhir(resource: dict[str, Any]) -> Response:
    return Response(json.dumps(resource, ensure_ascii=False), media_type=FHIR_JSON)


def _access(db: Session, user: User, subject: Subject, *, identity: bool, audit_as: str) -> bool:
    """Whether ``user`` reads the subject in full; refuses ``identity`` for anyone else."""
    if identity:
        require_care_team(db, user=user, subject=subject, action=audit_as,
                          doing="see the identifying details of")  # fmt: skip
    return access_of(db, user=user, subject_id=subject.id) == "full"


@router.get(
    "/sessions/{session_id}/fhir",
    response_class=Response,
    responses={200: {"content": {FHIR_JSON: {}}, "description": "a FHIR R4 Bundle"}},
)
def session_fhir_bundle(
    session_id: IdPath, user: CurrentUser, db: SessionDep, settings: SettingsDep,
    clock: ClockDep, *, identity: IdentityQuery = False,
) -> Response:  # fmt: skip
    """The session as a FHIR R4 ``Bundle`` (collection): Patient, Device, Practitioner,
    Procedure, Observations, QuestionnaireResponse."""
    row = get_session_or_404(db, session_id)
    subject = db.get(Subject, row.subject_id)
    assert subject is not None  # a RESTRICT foreign key
    full = _access(db, user, subject, identity=identity, audit_as="export.fhir")
    bundle = session_fhir(db, row, system=settings.fhir_system, with_identity=identity,
                          free_text=full, now=clock())  # fmt: skip
    record_audit(db, actor=user, action="export.fhir", object_type="session", object_id=row.id,
                 detail={"identity": identity})  # fmt: skip
    db.commit()
    return _fhir(bundle)


@router.get(
    "/subjects/{subject_id}/fhir",
    response_class=Response,
    responses={200: {"content": {FHIR_JSON: {}}, "description": "a FHIR R4 Bundle"}},
)
def subject_fhir_bundle(
    subject_id: IdPath, user: CurrentUser, db: SessionDep, settings: SettingsDep,
    clock: ClockDep, *, identity: IdentityQuery = False,
) -> Response:  # fmt: skip
    """The subject and every session of it as one FHIR R4 ``Bundle`` (collection)."""
    subject = get_subject(db=db, subject_id=subject_id)
    full = _access(db, user, subject, identity=identity, audit_as="export.fhir")
    bundle = subject_fhir(db, subject, system=settings.fhir_system, with_identity=identity,
                          free_text=full, now=clock())  # fmt: skip
    record_audit(db, actor=user, action="export.fhir", object_type="subject",
                 object_id=subject.id, detail={"identity": identity})  # fmt: skip
    db.commit()
    return _fhir(bundle)


@router.get(
    f"/fhir/Questionnaire/{QUESTIONNAIRE_ID}",
    response_class=Response,
    responses={200: {"content": {FHIR_JSON: {}}, "description": "a FHIR R4 Questionnaire"}},
)
def questionnaire(user: CurrentUser, settings: SettingsDep) -> Response:
    """The ``Questionnaire`` the bundles' QuestionnaireResponses answer."""
    return _fhir(participation_questionnaire(settings.fhir_system))
