"""The ``/api/v1`` router: one router per resource, assembled here and nowhere else."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends

from backend.api.deps import check_query_text
from backend.api.routes import (
    audit,
    auth,
    care_team,
    events,
    exports,
    fhir,
    health,
    live,
    mechanics,
    participation,
    patient_view,
    programs,
    progress,
    questionnaires,
    robots,
    session_control,
    sessions,
    subjects,
    telemetry,
    totp,
    users,
)
from backend.errors import ErrorBody, InternalErrorBody
from backend.link import endpoint as robot_link

#: Error responses every authenticated route may give, documented once for the OpenAPI schema.
COMMON_ERRORS: dict[int | str, dict[str, Any]] = {
    400: {"model": ErrorBody, "description": "malformed request (e.g. a body that is not JSON)"},
    401: {"model": ErrorBody, "description": "no valid credentials"},
    403: {"model": ErrorBody, "description": "not allowed (role, CSRF, token kind)"},
    404: {"model": ErrorBody, "description": "no such object"},
    409: {"model": ErrorBody, "description": "clashes with the stored state"},
    413: {"model": ErrorBody, "description": "request body too large"},
    500: {"model": InternalErrorBody, "description": "internal error (logged under error_id)"},
}

api_router = APIRouter(dependencies=[Depends(check_query_text)])
api_router.include_router(health.router)
api_router.include_router(auth.router, responses=COMMON_ERRORS)
api_router.include_router(totp.router, responses=COMMON_ERRORS)
api_router.include_router(users.router, responses=COMMON_ERRORS)
api_router.include_router(subjects.router, responses=COMMON_ERRORS)
api_router.include_router(care_team.router, responses=COMMON_ERRORS)
api_router.include_router(audit.router, responses=COMMON_ERRORS)
api_router.include_router(robots.router, responses=COMMON_ERRORS)
api_router.include_router(robots.robot_router, responses=COMMON_ERRORS)
api_router.include_router(sessions.router, responses=COMMON_ERRORS)
api_router.include_router(questionnaires.router, responses=COMMON_ERRORS)
api_router.include_router(events.router, responses=COMMON_ERRORS)
api_router.include_router(telemetry.router, responses=COMMON_ERRORS)
api_router.include_router(mechanics.router, responses=COMMON_ERRORS)
api_router.include_router(exports.router, responses=COMMON_ERRORS)
api_router.include_router(fhir.router, responses=COMMON_ERRORS)
api_router.include_router(session_control.router, responses=COMMON_ERRORS)
api_router.include_router(participation.router, responses=COMMON_ERRORS)
api_router.include_router(progress.router, responses=COMMON_ERRORS)
api_router.include_router(patient_view.router, responses=COMMON_ERRORS)
api_router.include_router(programs.router, responses=COMMON_ERRORS)
api_router.include_router(live.router)
api_router.include_router(robot_link.router)
