"""``GET /api/v1/health``: unauthenticated liveness and database check (for load balancers),
with the free space of the backend's data directory (where the embedded database, the secret
and the exports live): a full disk is what stops a session's telemetry from being stored."""

from __future__ import annotations

import logging
import os
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Literal

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse
from pydantic import BaseModel
from sqlalchemy import text
from sqlalchemy.exc import SQLAlchemyError

from backend.api.deps import SessionDep, SettingsDep

logger = logging.getLogger(__name__)

router = APIRouter(tags=["health"])

try:
    VERSION = version("helrr-studio")
except PackageNotFoundError:  # a source tree that was never installed
    VERSION = "0.0.0"


class DiskSpace(BaseModel):
    """The file system of the backend's data directory."""

    path: str
    free_bytes: int
    total_bytes: int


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
    disk: DiskSpace | None = None
    """None when the data directory cannot be examined (it does not exist yet)."""


def disk_space(path: Path) -> DiskSpace | None:
    """Free and total bytes of the file system that holds (or will hold) ``path``: its own, or
    its nearest existing parent's; None if that cannot be read."""
    where = path.absolute()
    while not where.exists() and where != where.parent:
        where = where.parent
    try:
        stat = os.statvfs(where)
    except OSError as exc:
        logger.warning("health check: cannot examine %s: %s", where, exc)
        return None
    return DiskSpace(path=os.fspath(path), free_bytes=stat.f_bavail * stat.f_frsize,
                     total_bytes=stat.f_blocks * stat.f_frsize)  # fmt: skip


@router.get(
    "/health",
    response_model=Health,
    responses={503: {"model": Health, "description": "the database does not answer"}},
)
def health(db: SessionDep, settings: SettingsDep, request: Request) -> Health | JSONResponse:
    """Whether the service and its database answer (503 when the database does not), the free
    space of the data directory, and the link workers (one down, being restarted, makes the
    status ``degraded``)."""
    disk = disk_space(settings.data_dir)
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
            status="degraded", database="unavailable", version=VERSION, disk=disk,
            link_workers=workers,
        )  # fmt: skip
        return JSONResponse(body.model_dump(), status_code=503)
    return Health(
        status="ok" if links_ok else "degraded", database="ok", version=VERSION, disk=disk,
        link_workers=workers,
    )  # fmt: skip
