"""405 Method Not Allowed with a correct ``Allow`` header.

Starlette answers 405 from the first route whose path matches, so its ``Allow`` names only
that route's methods: ``PUT /api/v1/users/3`` said ``Allow: GET`` although PATCH and DELETE
exist too (each method is a route of its own in FastAPI). RFC 9110 §15.5.6 wants the target
resource's whole set, so the handler here asks every route of the app whether it fully
matches the same path with each method.
"""

from __future__ import annotations

from typing import Final

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

CANDIDATE_METHODS: Final = ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS")


def allowed_methods(app: FastAPI, request: Request) -> list[str]:
    """The methods some route of ``app`` accepts on the request's path, sorted."""
    allowed: set[str] = set()
    for method in CANDIDATE_METHODS:
        scope = {**request.scope, "method": method}
        for route in app.router.routes:
            match, _child = route.matches(scope)
            if match == Match.FULL:
                allowed.add(method)
                break
    return sorted(allowed)


async def _method_not_allowed(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, StarletteHTTPException)
    app = request.app
    assert isinstance(app, FastAPI)
    allow = allowed_methods(app, request)
    return JSONResponse(
        {"detail": f"method {request.method} not allowed here; allowed: {', '.join(allow)}"},
        status_code=405,
        headers={"Allow": ", ".join(allow)},
    )


def install_method_not_allowed(app: FastAPI) -> None:
    """Answer every 405 of ``app`` with the full ``Allow`` set of the path."""
    app.add_exception_handler(405, _method_not_allowed)
