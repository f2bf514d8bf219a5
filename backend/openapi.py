"""The OpenAPI document as the server really behaves: FastAPI's schema, completed with what it
cannot know by itself.

- Error bodies: the 422 body as this API sends it (a one-line ``detail`` plus ``errors``).
- Security: the schemes (browser session cookie with its CSRF header, personal bearer token,
  robot token) and each operation's requirement. Routes under ``/api/v1/robot/`` take a robot
  token only; :data:`PUBLIC_OPERATIONS` need nothing; every other operation takes a personal
  token or the session cookie, the cookie with the CSRF header on state-changing methods
  (see ``backend.api.deps``). The schemathesis run checks these claims (``ignored_auth``).
- Limits that come from settings: a page's ``limit`` is at most ``page_size_max``.
- Query text: every query value is refused when it holds a control character
  (``backend.api.deps.check_query_text``), so each text parameter carries that pattern.
- Links: a created object's id leads to the operations on it (read, update, delete, …), so
  that a client generator or schemathesis' stateful phase can chain create → read → update →
  delete.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Final

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi

from backend.api.deps import ROBOT_ROUTE_PREFIX
from backend.security import CSRF_HEADER, SAFE_METHODS, SESSION_COOKIE
from backend.settings import Settings
from backend.text import text_pattern

SESSION_SCHEME: Final = "sessionCookie"
CSRF_SCHEME: Final = "csrfHeader"
BEARER_SCHEME: Final = "personalToken"
ROBOT_SCHEME: Final = "robotToken"

SECURITY_SCHEMES: Final[dict[str, dict[str, Any]]] = {
    SESSION_SCHEME: {
        "type": "apiKey",
        "in": "cookie",
        "name": SESSION_COOKIE,
        "description": "The browser session of POST /api/v1/auth/login (HttpOnly cookie).",
    },
    CSRF_SCHEME: {
        "type": "apiKey",
        "in": "header",
        "name": CSRF_HEADER,
        "description": (
            "With the session cookie, every state-changing request echoes the value of the "
            f"helrr_csrf cookie in {CSRF_HEADER} (double submit)."
        ),
    },
    BEARER_SCHEME: {
        "type": "http",
        "scheme": "bearer",
        "bearerFormat": "hlu_<43 characters>",
        "description": (
            "A personal API token (hlu_…) for scripts, made in the web UI (Account page) or "
            "with POST /api/v1/auth/tokens from a browser session; no CSRF header needed."
        ),
    },
    ROBOT_SCHEME: {
        "type": "http",
        "scheme": "bearer",
        "bearerFormat": "hlr_<43 characters>",
        "description": (
            "A robot token (hlr_…), given once when an admin registers the robot; it opens "
            "the routes under /api/v1/robot/ and the robot link, nothing else."
        ),
    },
}

#: Operations anyone may call: (method, path) as in the document.
PUBLIC_OPERATIONS: Final = frozenset({("post", "/api/v1/auth/login"), ("get", "/api/v1/health")})

Requirement = list[dict[str, list[str]]]
_READ_REQUIREMENT: Final[Requirement] = [{BEARER_SCHEME: []}, {SESSION_SCHEME: []}]
_WRITE_REQUIREMENT: Final[Requirement] = [
    {BEARER_SCHEME: []},
    {SESSION_SCHEME: [], CSRF_SCHEME: []},
]
_ROBOT_REQUIREMENT: Final[Requirement] = [{ROBOT_SCHEME: []}]


@dataclass(frozen=True, slots=True)
class Link:
    """From a response of one operation to another operation, by the ids in the body."""

    source: tuple[str, str, str]
    """(method, path, status) whose response body carries the id."""
    target: tuple[str, str]
    """(method, path) of the operation the id leads to."""
    parameters: tuple[tuple[str, str], ...]
    """(target's path parameter, runtime expression): ("user_id", "$response.body#/id")."""


def _item_links(
    create: tuple[str, str, str], item_path: str, param: str, methods: tuple[str, ...]
) -> list[Link]:
    expression = ((param, "$response.body#/id"),)
    return [Link(create, (method, item_path), expression) for method in methods]


_V1: Final = "/api/v1"
LINKS: Final[tuple[Link, ...]] = (
    *_item_links(
        ("post", f"{_V1}/users", "201"),
        f"{_V1}/users/{{user_id}}",
        "user_id",
        ("get", "patch", "delete"),
    ),
    *_item_links(
        ("post", f"{_V1}/users", "201"), f"{_V1}/users/{{user_id}}/password", "user_id", ("post",)
    ),
    *_item_links(
        ("patch", f"{_V1}/users/{{user_id}}", "200"),
        f"{_V1}/users/{{user_id}}",
        "user_id",
        ("get", "delete"),
    ),
    *_item_links(
        ("post", f"{_V1}/subjects", "201"),
        f"{_V1}/subjects/{{subject_id}}",
        "subject_id",
        ("get", "patch", "delete"),
    ),
    *_item_links(
        ("post", f"{_V1}/subjects", "201"),
        f"{_V1}/subjects/{{subject_id}}/identity",
        "subject_id",
        ("get", "put"),
    ),
    *_item_links(
        ("patch", f"{_V1}/subjects/{{subject_id}}", "200"),
        f"{_V1}/subjects/{{subject_id}}",
        "subject_id",
        ("get", "delete"),
    ),
    *_item_links(
        ("post", f"{_V1}/robots", "201"),
        f"{_V1}/robots/{{robot_id}}",
        "robot_id",
        ("get", "delete"),
    ),
    *_item_links(
        ("post", f"{_V1}/robots", "201"), f"{_V1}/robots/{{robot_id}}/token", "robot_id", ("post",)
    ),
    *_item_links(
        ("post", f"{_V1}/sessions", "201"),
        f"{_V1}/sessions/{{session_id}}",
        "session_id",
        ("get", "patch"),
    ),
    *_item_links(
        ("patch", f"{_V1}/sessions/{{session_id}}", "200"),
        f"{_V1}/sessions/{{session_id}}",
        "session_id",
        ("get",),
    ),
    *_item_links(
        ("post", f"{_V1}/auth/tokens", "201"),
        f"{_V1}/auth/tokens/{{token_id}}",
        "token_id",
        ("delete",),
    ),
)


def _error_bodies(schema: dict[str, Any]) -> None:
    components = schema.setdefault("components", {}).setdefault("schemas", {})
    components["ValidationError"] = {
        "title": "ValidationError",
        "type": "object",
        "required": ["loc", "msg", "type"],
        "properties": {
            "loc": {"type": "array", "items": {"anyOf": [{"type": "string"}, {"type": "integer"}]}},
            "msg": {"type": "string"},
            "type": {"type": "string"},
        },
    }
    components["HTTPValidationError"] = {
        "title": "HTTPValidationError",
        "type": "object",
        "required": ["detail", "errors"],
        "properties": {
            "detail": {"type": "string", "description": "every field error, in one line"},
            "errors": {"type": "array", "items": {"$ref": "#/components/schemas/ValidationError"}},
        },
    }


def security_requirement(method: str, path: str) -> Requirement:
    """The OpenAPI security requirement of the operation ``method`` (lower case) on ``path``."""
    if (method, path) in PUBLIC_OPERATIONS:
        return []
    if path.startswith(ROBOT_ROUTE_PREFIX):
        return [dict(item) for item in _ROBOT_REQUIREMENT]
    requirement = _READ_REQUIREMENT if method.upper() in SAFE_METHODS else _WRITE_REQUIREMENT
    return [dict(item) for item in requirement]


def _security(schema: dict[str, Any]) -> None:
    schema["components"]["securitySchemes"] = SECURITY_SCHEMES
    for path, operations in schema.get("paths", {}).items():
        for method, operation in operations.items():
            operation["security"] = security_requirement(method, path)


def _integer_branches(parameter_schema: dict[str, Any]) -> list[dict[str, Any]]:
    branches = parameter_schema.get("anyOf", [parameter_schema])
    return [branch for branch in branches if branch.get("type") == "integer"]


def _page_limits(schema: dict[str, Any], settings: Settings) -> None:
    for operations in schema.get("paths", {}).values():
        for operation in operations.values():
            for parameter in operation.get("parameters", []):
                if parameter.get("in") != "query" or parameter.get("name") != "limit":
                    continue
                for branch in _integer_branches(parameter.get("schema", {})):
                    branch["maximum"] = settings.page_size_max
                parameter["description"] = (
                    f"rows per page: at most {settings.page_size_max}, "
                    f"{settings.page_size_default} when omitted"
                )


def _query_text_rule(parameter_schema: dict[str, Any]) -> None:
    for arm in parameter_schema.get("anyOf", [parameter_schema]):
        if arm.get("type") == "array" and isinstance(arm.get("items"), dict):
            _query_text_rule(arm["items"])
        elif arm.get("type") == "string" and not {"pattern", "enum", "const", "format"} & set(arm):
            arm["pattern"] = text_pattern(multiline=False, stripped=False)


def _query_texts(schema: dict[str, Any]) -> None:
    for operations in schema.get("paths", {}).values():
        for operation in operations.values():
            for parameter in operation.get("parameters", []):
                if parameter.get("in") == "query":
                    _query_text_rule(parameter.get("schema", {}))


def _links(schema: dict[str, Any]) -> None:
    paths = schema.get("paths", {})
    for link in LINKS:
        method, path, status = link.source
        target_method, target_path = link.target
        target = paths.get(target_path, {}).get(target_method)
        response = paths.get(path, {}).get(method, {}).get("responses", {}).get(status)
        if target is None or response is None:
            raise RuntimeError(f"OpenAPI link {link}: no such operation or response")
        name = target["operationId"]
        response.setdefault("links", {})[name] = {
            "operationId": name,
            "parameters": dict(link.parameters),
        }


def build_openapi(app: FastAPI, settings: Settings) -> dict[str, Any]:
    """The app's OpenAPI document (built once, then cached on ``app.openapi_schema``)."""
    if app.openapi_schema is not None:
        return app.openapi_schema
    schema = get_openapi(
        title=app.title,
        version=app.version,
        description=app.description,
        routes=app.routes,
    )
    _error_bodies(schema)
    _security(schema)
    _page_limits(schema, settings)
    _query_texts(schema)
    _links(schema)
    app.openapi_schema = schema
    return schema
