"""``GET /api/v1/health``: unauthenticated liveness and database check (for load balancers)."""

from __future__ import annotations

import logging
from importlib.metadata import PackageNotFoundError, version
from typing import Literal

from fastapi import APIRouter, Request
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


class LinkWorkerHealth(BaseModel):
    """One link worker process (``helrr serve`` supervises them)."""

    index: int
    alive: bool
    pid: int | None
    restarts: int
    last_exit: int | None


class Health(BaseModel):
    status: Literal["ok", "degraded"]
    database: Literal["ok", "unavailable"]
    version: str
    link_workers: list[LinkWorkerHealth] | None = None
    """The robot link's worker processes; None when the link is served in this process."""


@router.get(
    "/health",
    response_model=Health,
    responses={503: {"model": Health, "description": "the database does not answer"}},
)
def health(db: SessionDep, request: Request) -> Health | JSONResponse:
    """Whether the service and its database answer; 503 when the database does not. A link
    worker that is down (being restarted) makes the status ``degraded``."""
    supervisor = getattr(request.app.state, "link_supervisor", None)
    workers = None
    if supervisor is not None:
        workers = [LinkWorkerHealth.model_validate(item) for item in supervisor.report()]
    links_ok = workers is None or all(worker.alive for worker in workers)
    try:
        db.execute(text("SELECT 1"))
    except SQLAlchemyError as exc:
        logger.warning("health check: database unavailable: %s", exc)
        body = Health(
            status="degraded", database="unavailable", version=VERSION, link_workers=workers
        )
        return JSONResponse(body.model_dump(), status_code=503)
    return Health(
        status="ok" if links_ok else "degraded", database="ok", version=VERSION,
        link_workers=workers,
    )  # fmt: skip
