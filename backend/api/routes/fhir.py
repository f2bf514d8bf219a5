"""HL7 FHIR R4 bundles (``backend.fhir``): one session's, a subject's, and the questionnaire.

Bundles are pseudonymous unless ``identity=true`` is asked for by a role that may read the
subject's identifying details (admins and therapists; a researcher asking is refused with 403);
every bundle served is audited like an export, an identified one as an identity read too.
"""

from __future__ import annotations

import json
from typing import Annotated, Any

from fastapi import APIRouter, Query
from fastapi.responses import Response

from backend.api.deps import ClockDep, CurrentUser, IdPath, SessionDep, SettingsDep
from backend.api.routes.sessions import get_session_or_404
from backend.api.routes.subjects import get_subject
from backend.audit import record_audit
from backend.errors import Forbidden
from backend.fhir import QUESTIONNAIRE_ID, participation_questionnaire
from backend.fhir_records import session_fhir, subject_fhir
from backend.models import User

router = APIRouter(tags=["fhir"])

FHIR_JSON = "application/fhir+json"
IdentityQuery = Annotated[
    bool,
    Query(description="include the subject's name and date of birth (admins and therapists only)"),
]


def _fhir(resource: dict[str, Any]) -> Response:
    return Response(json.dumps(resource, ensure_ascii=False), media_type=FHIR_JSON)


def _check_identity(user: User, identity: bool) -> None:
    if identity and user.role not in ("admin", "therapist"):
        raise Forbidden("identity: identifying details are for admins and therapists only")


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
    _check_identity(user, identity)
    row = get_session_or_404(db, session_id)
    bundle = session_fhir(db, row, system=settings.fhir_system, with_identity=identity,
                          free_text=user.role != "researcher", now=clock())  # fmt: skip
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
    _check_identity(user, identity)
    subject = get_subject(db=db, subject_id=subject_id)
    bundle = subject_fhir(db, subject, system=settings.fhir_system, with_identity=identity,
                          free_text=user.role != "researcher", now=clock())  # fmt: skip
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
