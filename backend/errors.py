"""The backend's domain errors and their one translation to HTTP.

Tree::

    ApiError                     any error the API reports with {"detail": "..."}
    ├── InvalidInput     422     a field is wrong (names it in ``detail`` and ``errors``)
    ├── Unauthorized     401     no or bad credentials
    ├── Forbidden        403     authenticated, but not allowed
    ├── NotFound         404
    ├── Conflict         409     the request clashes with the stored state
    ├── PayloadTooLarge  413
    └── TooManyRequests  429     throttled; carries Retry-After

Every error body has a string ``detail`` (validation errors add ``errors``, one entry per
field). A failure nobody foresaw becomes 500 ``{"detail": "internal error", "error_id": ...}``
and its traceback goes to the server log under that id, never to the client.
"""

from __future__ import annotations

import logging
import math
import secrets
from collections.abc import Mapping, Sequence
from typing import Any

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel
from starlette.exceptions import HTTPException as StarletteHTTPException

logger = logging.getLogger(__name__)


class ApiError(Exception):
    """Base of the errors the API reports to the client as they are."""

    status_code = 400

    def __init__(self, detail: str, *, headers: dict[str, str] | None = None) -> None:
        super().__init__(detail)
        self.detail = detail
        self.headers = headers or {}


class InvalidInput(ApiError):  # noqa: N818 - the HTTP status names read best
    """A request field has a value the service refuses; ``field`` names it."""

    status_code = 422

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


class Unauthorized(ApiError):  # noqa: N818 - the HTTP status names read best
    status_code = 401

    def __init__(self, detail: str = "authentication required") -> None:
        super().__init__(detail, headers={"WWW-Authenticate": "Bearer"})


class Forbidden(ApiError):  # noqa: N818 - the HTTP status names read best
    status_code = 403


class NotFound(ApiError):  # noqa: N818 - the HTTP status names read best
    status_code = 404


class Conflict(ApiError):  # noqa: N818 - the HTTP status names read best
    status_code = 409


class PayloadTooLarge(ApiError):  # noqa: N818 - the HTTP status names read best
    status_code = 413


class TooManyRequests(ApiError):  # noqa: N818 - the HTTP status names read best
    status_code = 429

    def __init__(self, detail: str, *, retry_after_s: float) -> None:
        super().__init__(detail, headers={"Retry-After": str(max(1, math.ceil(retry_after_s)))})
        self.retry_after_s = retry_after_s


class ErrorBody(BaseModel):
    """The body of every error response."""

    detail: str


class FieldError(BaseModel):
    loc: list[str | int]
    msg: str
    type: str


class ValidationErrorBody(BaseModel):
    """422: ``detail`` sums up every field error in one line; ``errors`` lists them."""

    detail: str
    errors: list[FieldError]


class InternalErrorBody(BaseModel):
    detail: str
    error_id: str


_FASTAPI_BODY_PARSE_ERROR = "There was an error parsing the body"


def _field_name(loc: Sequence[Any]) -> str:
    # FastAPI prefixes the source ("body", "query", "path"); the field is what the client sent.
    parts = [str(part) for part in loc]
    if len(parts) > 1 and parts[0] in {"body", "query", "path", "header", "cookie"}:
        parts = parts[1:]
    return ".".join(parts) or "body"


def validation_body(errors: Sequence[Any]) -> dict[str, Any]:
    """The 422 body for pydantic/FastAPI error dicts (``loc``, ``msg``, ``type``)."""
    items = [
        {
            "loc": [part if isinstance(part, int) else str(part) for part in error.get("loc", ())],
            "msg": str(error.get("msg", "invalid")),
            "type": str(error.get("type", "value_error")),
        }
        for error in errors
    ]
    summary = "; ".join(
        # A JSON syntax error's location is a character offset in the body, not a field.
        f"{'body' if item['type'] == 'json_invalid' else _field_name(item['loc'])}: {item['msg']}"
        for item in items
    )
    return {"detail": summary or "invalid request", "errors": items}


def _error_response(
    status_code: int, body: dict[str, Any], headers: Mapping[str, str] | None = None
) -> JSONResponse:
    return JSONResponse(jsonable_encoder(body), status_code=status_code, headers=headers)


async def _api_error(_request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, ApiError)
    if isinstance(exc, InvalidInput):
        body = {
            "detail": exc.detail,
            "errors": [{"loc": exc.field.split("."), "msg": exc.message, "type": "value_error"}],
        }
        return _error_response(exc.status_code, body, exc.headers)
    return _error_response(exc.status_code, {"detail": exc.detail}, exc.headers)


async def _request_validation_error(_request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    return _error_response(422, validation_body(exc.errors()))


async def _http_exception(_request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, StarletteHTTPException)
    detail = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
    if exc.status_code == 400 and detail == _FASTAPI_BODY_PARSE_ERROR:
        detail = "body: not valid JSON"
    return _error_response(exc.status_code, {"detail": detail}, exc.headers)


async def _unexpected_error(request: Request, exc: Exception) -> JSONResponse:
    error_id = secrets.token_hex(6)
    logger.error(
        "internal error %s on %s %s", error_id, request.method, request.url.path, exc_info=exc
    )
    return _error_response(500, {"detail": "internal error", "error_id": error_id})


def install_error_handlers(app: FastAPI) -> None:
    """Register the one mapping from exceptions to HTTP responses on ``app``."""
    app.add_exception_handler(ApiError, _api_error)
    app.add_exception_handler(RequestValidationError, _request_validation_error)
    app.add_exception_handler(StarletteHTTPException, _http_exception)
    app.add_exception_handler(Exception, _unexpected_error)
