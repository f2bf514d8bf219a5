"""A link worker: a process that serves nothing but the robot link (``/api/v1/robot/link``) and
stores what the robots send, apart from the API (``docs/clinic.md``, "Processes and live
sessions").

``helrr serve`` binds the link port itself and starts its workers on that socket
(``backend.link.supervisor``), so the kernel hands each new robot connection to one of them and
a worker restarted after a crash accepts on the same port at once. A worker has its own event
loop, its own database connections and its own group-commit writer; no request of the API can
take its CPU time slices through the GIL or queue in front of a robot's frame. What crosses to
the API process goes through the hub's broker (Redis when configured, else the API process's
Unix socket, ``backend.link.ipc``): presence and status, live streams, relayed commands and
their replies.

Run by the supervisor as ``python -m backend.link.worker --fd N --index I``.
"""

from __future__ import annotations

import argparse
import ctypes
import logging
import os
import signal
import sys
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Final

from fastapi import APIRouter, FastAPI, Request

from backend.db import engine_from_settings, make_session_factory
from backend.link import endpoint
from backend.link.hub import LinkHub
from backend.security import system_clock
from backend.settings import Settings

logger = logging.getLogger(__name__)

API_PREFIX: Final = "/api/v1"
PR_SET_PDEATHSIG: Final = 1
GRACEFUL_S: Final = 3
"""On SIGTERM (the supervisor's stop) open links get this long to finish their frame."""

health_router = APIRouter()


@health_router.get("/health", include_in_schema=False)
def link_health(request: Request) -> dict[str, object]:
    """The worker's liveness: its id and how many robots it holds."""
    hub: LinkHub = request.app.state.link_hub
    return {"status": "ok", "role": "link", "worker": hub.worker_id, "links": hub.link_count()}


def create_link_app(settings: Settings, *, worker_id: str) -> FastAPI:
    """The ASGI application of one link worker: the robot link and a health check."""
    engine = engine_from_settings(settings)

    @asynccontextmanager
    async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
        async with app.state.link_hub.running():
            yield
        engine.dispose()

    app = FastAPI(lifespan=lifespan, docs_url=None, redoc_url=None, openapi_url=None)
    app.state.settings = settings
    app.state.engine = engine
    app.state.session_factory = make_session_factory(engine)
    app.state.clock = system_clock
    app.state.link_hub = LinkHub(
        settings=settings,
        session_factory=app.state.session_factory,
        clock=system_clock,
        worker_id=worker_id,
    )
    app.include_router(endpoint.router, prefix=API_PREFIX)
    app.include_router(health_router, prefix=API_PREFIX)
    return app


def die_with_parent() -> None:
    """Ask the kernel to kill this process when its parent (the API process) dies, however it
    dies: at once, so that a backend restarted on the same ports finds the link port free.
    Nothing acknowledged is lost by it (an ack follows the commit); the robots resend the rest.
    """
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):  # not Linux: the supervisor's stop is all there is
        return


def main(argv: list[str] | None = None) -> int:
    import uvicorn  # noqa: PLC0415 - the worker's server

    parser = argparse.ArgumentParser(prog="helrr-link-worker", description=__doc__)
    parser.add_argument("--fd", type=int, required=True, help="the listening socket, inherited")
    parser.add_argument("--index", type=int, default=0, help="the worker's number")
    parser.add_argument("--parent", type=int, default=0, help="exit when this pid is gone")
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO, format=f"%(asctime)s link-{args.index} %(levelname)s %(name)s: "
        "%(message)s",
    )  # fmt: skip
    die_with_parent()
    if args.parent and os.getppid() != args.parent:
        return 1  # the parent died before the kernel could be asked to tell us
    settings = Settings(link_ipc_serve=False)
    app = create_link_app(settings, worker_id=f"link-{args.index}-{os.getpid()}")
    uvicorn.run(
        app, fd=args.fd, log_level="warning", lifespan="on",
        timeout_graceful_shutdown=GRACEFUL_S,
    )  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
