"""The FastAPI application: ``create_app(settings)`` builds one, with everything it needs on
``app.state`` (settings, engine, session factory, clock, password hasher, login throttle).

Middleware, outermost first: security headers, the request body limit (413), CORS when origins
are configured. Errors are mapped to HTTP in ``backend.errors``, in one place.
"""

from __future__ import annotations

import json
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any, Final

from fastapi import FastAPI
from fastapi.middleware.cors import CORSMiddleware
from starlette.concurrency import run_in_threadpool
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from backend import totp, viser_proxy
from backend.api.main import api_router
from backend.api_docs import mount_docs
from backend.db import check_migrations_current, engine_from_settings, make_session_factory
from backend.errors import install_error_handlers
from backend.frontend_static import DEFAULT_DIST_DIR, mount_frontend
from backend.link.hub import LinkHub
from backend.method_not_allowed import install_method_not_allowed
from backend.openapi import build_openapi
from backend.security import (
    CSRF_HEADER,
    Clock,
    DelayPolicy,
    LoginThrottle,
    generate_password,
    hash_password,
    make_password_hasher,
    system_clock,
)
from backend.settings import Settings

logger = logging.getLogger(__name__)

API_PREFIX: Final = "/api/v1"

_SECURITY_HEADERS: Final[tuple[tuple[bytes, bytes], ...]] = (
    (b"x-content-type-options", b"nosniff"),
    (b"referrer-policy", b"no-referrer"),
    (b"x-frame-options", b"SAMEORIGIN"),
)


class BodySizeLimitMiddleware:
    """Answer 413 to an HTTP request whose body exceeds ``max_bytes``.

    A declared ``Content-Length`` above the limit is refused before reading; a chunked body is
    read up to the limit (bodies here are small JSON) and replayed to the application.
    """

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = None
        for name, value in scope["headers"]:
            if name == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    await _send_error(send, 400, "Content-Length header: not a number")
                    return
        if declared is not None and declared > self.max_bytes:
            await self._refuse(send)
            return
        chunks: list[bytes] = []
        total = 0
        while True:
            message = await receive()
            if message["type"] != "http.request":
                # The client left before sending its body; let the app see the disconnect.
                await self.app(scope, _replay([message], receive), send)
                return
            body = message.get("body", b"")
            total += len(body)
            if total > self.max_bytes:
                await self._refuse(send)
                return
            chunks.append(body)
            if not message.get("more_body", False):
                break
        whole: Message = {"type": "http.request", "body": b"".join(chunks), "more_body": False}
        await self.app(scope, _replay([whole], receive), send)

    async def _refuse(self, send: Send) -> None:
        await _send_error(send, 413, f"request body larger than {self.max_bytes} bytes")


def _replay(messages: list[Message], receive: Receive) -> Receive:
    pending = list(messages)

    async def replayed() -> Message:
        if pending:
            return pending.pop(0)
        return await receive()

    return replayed


async def _send_error(send: Send, status: int, detail: str) -> None:
    body = json.dumps({"detail": detail}).encode()
    await send(
        {
            "type": "http.response.start",
            "status": status,
            "headers": [
                (b"content-type", b"application/json"),
                (b"content-length", str(len(body)).encode()),
                (b"connection", b"close"),
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})


class SecurityHeadersMiddleware:
    """Add conservative security headers; API responses are never cached."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        is_api = str(scope.get("path", "")).startswith(API_PREFIX)

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", []))
                present = {name.lower() for name, _ in headers}
                headers.extend(item for item in _SECURITY_HEADERS if item[0] not in present)
                if is_api and b"cache-control" not in present:
                    headers.append((b"cache-control", b"no-store"))
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, send_with_headers)


def create_app(
    settings: Settings | None = None,
    *,
    clock: Clock | None = None,
    check_migrations: bool = True,
    frontend_dist: Path | None = DEFAULT_DIST_DIR,
) -> FastAPI:
    """Build the backend application.

    Args:
        settings: the process's settings; None reads them from the environment.
        clock: the source of "now" (aware UTC) for sessions, lockouts and timestamps.
        check_migrations: refuse to start (at lifespan start-up) on a database that is not at
            the code's migration head.
        frontend_dist: the built web UI to serve (``backend.frontend_static``); None serves none.
    Returns:
        The app; whoever runs it disposes ``app.state.engine`` when done (``helrr serve`` does).
    """
    settings = settings if settings is not None else Settings()
    engine = engine_from_settings(settings)

    @asynccontextmanager
    async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
        if check_migrations:
            await run_in_threadpool(check_migrations_current, engine)
        async with app.state.link_hub.running():
            yield
        # The engine is not disposed here: a test client runs the lifespan once per `with`
        # over the same app while other sessions may hold connections. Its owner disposes it.

    app = FastAPI(
        title="HE-LRR Studio",
        version="1",
        description=(
            "Clinical record service of HE-LRR Studio. Authenticate with the session cookie of "
            f"POST {API_PREFIX}/auth/login (state-changing requests echo the helrr_csrf cookie "
            f"in {CSRF_HEADER}) or with 'Authorization: Bearer <personal API token>'."
        ),
        lifespan=lifespan,
        # /docs is served by backend.api_docs, from local files instead of a CDN.
        docs_url=None,
        redoc_url=None,
        openapi_url=f"{API_PREFIX}/openapi.json",
    )
    hasher = make_password_hasher(settings)
    app.state.settings = settings
    app.state.engine = engine
    app.state.session_factory = make_session_factory(engine)
    app.state.clock = clock if clock is not None else system_clock
    app.state.password_hasher = hasher
    app.state.dummy_password_hash = hash_password(hasher, generate_password())
    app.state.totp_keys = totp.secret_keys(settings)
    app.state.login_throttle = LoginThrottle(
        window_s=settings.login_failure_window_s,
        account=DelayPolicy(
            free_failures=settings.login_free_failures,
            base_delay_s=settings.login_base_delay_s,
            max_delay_s=settings.login_account_max_delay_s,
        ),
        address=DelayPolicy(
            free_failures=settings.login_ip_free_failures,
            base_delay_s=settings.login_base_delay_s,
            max_delay_s=settings.login_ip_max_delay_s,
        ),
    )

    app.state.link_hub = LinkHub(
        settings=settings, session_factory=app.state.session_factory, clock=app.state.clock
    )

    install_error_handlers(app)
    install_method_not_allowed(app)
    app.include_router(api_router, prefix=API_PREFIX)
    app.include_router(viser_proxy.router)
    mount_docs(app, openapi_url=f"{API_PREFIX}/openapi.json", title=app.title)
    if frontend_dist is not None:
        mount_frontend(app, frontend_dist)

    if settings.allowed_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.allowed_origins,
            allow_credentials=True,
            allow_methods=["GET", "POST", "PUT", "PATCH", "DELETE"],
            allow_headers=["Authorization", "Content-Type", CSRF_HEADER],
        )
    app.add_middleware(BodySizeLimitMiddleware, max_bytes=settings.max_body_bytes)
    app.add_middleware(SecurityHeadersMiddleware)

    def openapi() -> dict[str, Any]:
        return build_openapi(app, settings)

    app.openapi = openapi  # type: ignore[method-assign]
    return app
