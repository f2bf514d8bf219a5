"""``GET /api/v1/health``: unauthenticated liveness and database check (for load balancers)."""

from __future__ import annotations

import logging
from importlib.metadata import PackageNotFoundError, version
from typing import Literal

from fastapi import APIRouter
from fastapi.responses import JSONResponse
from pydantic import BaseModel
from sqlalchemy import text
from sqlalchemy.exc import SQLAlchemyError

from backend.api.deps import SessionDep

logger = logging.getLogger(__name__)

router = APIRouter(tags=["health"])

try:
    VERSION = version("helrr-studio")
except PackageNotFoundError:  # a source tree that was never installed
    VERSION = "0.0.0"


class Health(BaseModel):
    status: Literal["ok", "degraded"]
    database: Literal["ok", "unavailable"]
    version: str


@router.get(
    "/health",
    response_model=Health,
    responses={503: {"model": Health, "description": "the database does not answer"}},
)
def health(db: SessionDep) -> Health | JSONResponse:
    """Whether the service and its database answer; 503 when the database does not."""
    try:
        db.execute(text("SELECT 1"))
    except SQLAlchemyError as exc:
        logger.warning("health check: database unavailable: %s", exc)
        body = Health(status="degraded", database="unavailable", version=VERSION)
        return JSONResponse(body.model_dump(), status_code=503)
    return Health(status="ok", database="ok", version=VERSION)
