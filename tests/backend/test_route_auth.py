"""Every route of the app, enumerated from ``app.routes``, refuses requests without credentials;
robot-only routes (``/api/v1/robot/...``) refuse user credentials and every other route refuses
robot tokens. Public: login, health, the OpenAPI document and docs, the web UI's static files."""

from __future__ import annotations

import re
from collections.abc import Iterator

import pytest
from fastapi import FastAPI
from fastapi.routing import APIWebSocketRoute, iter_route_contexts
from fastapi.testclient import TestClient
from starlette.routing import Mount
from starlette.websockets import WebSocketDisconnect

from backend.api.deps import ROBOT_ROUTE_PREFIX
from tests.backend.conftest import UserClient

PUBLIC_HTTP = {
    ("POST", "/api/v1/auth/login"),
    ("GET", "/api/v1/health"),
    ("GET", "/api/v1/openapi.json"),
    ("GET", "/openapi.json"),
    ("GET", "/docs"),
}
# The single-page web UI: static HTML/JS that holds no data; the data comes from the API.
PUBLIC_ENDPOINT_NAMES = {"client_route"}
WS_POLICY_VIOLATION = 1008


def _concrete(path: str) -> str:
    """A request path for a route template: every parameter becomes a plausible value."""
    path = re.sub(r"\{[^}:]+:path\}", "index.html", path)
    return re.sub(r"\{[^}]+\}", "1", path)


def _routes(app: FastAPI) -> Iterator[tuple[str, str, bool]]:
    """(method or "WS", concrete path, public?) for every route the app serves."""
    for context in iter_route_contexts(app.routes):
        route = context.original_route
        if isinstance(route, Mount):
            continue  # /assets, /docs/assets: static files of the web UI and of the API docs
        path = context.path
        assert path is not None
        if isinstance(route, APIWebSocketRoute):
            yield "WS", _concrete(path), False
            continue
        public_name = context.name in PUBLIC_ENDPOINT_NAMES
        for method in sorted((context.methods or set()) - {"HEAD"}):
            yield method, _concrete(path), public_name or (method, path) in PUBLIC_HTTP


def _is_robot_route(path: str) -> bool:
    return path.startswith(ROBOT_ROUTE_PREFIX)


def _ws_refusal(client: TestClient, path: str) -> tuple[int, str] | None:
    """The close code and reason when the socket is refused, None when it is served."""
    try:
        with client.websocket_connect(path) as socket:
            socket.receive_text()
    except WebSocketDisconnect as exc:
        return exc.code, exc.reason
    return None


def test_the_enumeration_sees_every_router(app: FastAPI) -> None:
    seen = {(method, path) for method, path, _ in _routes(app)}
    for expected in (
        ("GET", "/api/v1/auth/me"),
        ("DELETE", "/api/v1/users/1"),
        ("PUT", "/api/v1/subjects/1/identity"),
        ("POST", "/api/v1/robots/1/token"),
        ("GET", "/api/v1/robot/me"),
    ):
        assert expected in seen
    assert len(seen) > 25


def test_every_non_public_route_answers_401_without_credentials(
    app: FastAPI, client: TestClient
) -> None:
    failures = []
    checked = 0
    for method, path, public in _routes(app):
        if public:
            continue
        checked += 1
        if method == "WS":
            refusal = _ws_refusal(client, path)
            if refusal is None or refusal[0] != WS_POLICY_VIOLATION:
                failures.append(f"WS {path}: {refusal}")
            continue
        response = client.request(method, path)
        if response.status_code != 401 or "detail" not in response.json():
            failures.append(f"{method} {path}: {response.status_code} {response.text[:80]}")
    assert checked > 25
    assert failures == []


def test_public_routes_answer_without_credentials(client: TestClient) -> None:
    assert client.get("/api/v1/health").status_code == 200
    assert client.get("/api/v1/openapi.json").status_code == 200
    assert client.get("/openapi.json").status_code == 200
    assert client.get("/docs").status_code == 200
    assert client.get("/docs/assets/swagger-ui-bundle.js").status_code == 200
    response = client.post("/api/v1/auth/login", json={"username": "x", "password": "y"})
    assert response.status_code == 401


def test_robot_routes_refuse_user_credentials(app: FastAPI, admin_client: UserClient) -> None:
    token = admin_client.post("/api/v1/auth/tokens", json={"name": "t"}).json()["token"]
    failures = []
    with TestClient(app, headers={"Authorization": f"Bearer {token}"}) as script:
        for method, path, _public in _routes(app):
            if not _is_robot_route(path):
                continue
            for label, user_client in (("cookie", admin_client), ("token", script)):
                if method == "WS":
                    refusal = _ws_refusal(user_client, path)
                    if refusal is None or refusal[0] != WS_POLICY_VIOLATION:
                        failures.append(f"{label} WS {path}: {refusal}")
                    continue
                response = user_client.request(method, path)
                if response.status_code != 403:
                    failures.append(f"{label} {method} {path}: {response.status_code}")
    assert failures == []


def test_user_routes_refuse_robot_tokens(app: FastAPI, robot_client: TestClient) -> None:
    failures = []
    checked = 0
    for method, path, public in _routes(app):
        if public or _is_robot_route(path):
            continue
        checked += 1
        if method == "WS":
            refusal = _ws_refusal(robot_client, path)
            if refusal is None or refusal[0] != WS_POLICY_VIOLATION:
                failures.append(f"WS {path}: {refusal}")
            continue
        response = robot_client.request(method, path)
        if response.status_code not in {401, 403}:
            failures.append(f"{method} {path}: {response.status_code} {response.text[:80]}")
    assert checked > 25
    assert failures == []


@pytest.mark.parametrize("path", ["/api/v1/auth/me", "/api/v1/subjects", "/api/v1/users"])
def test_a_robot_token_is_refused_with_a_reason(robot_client: TestClient, path: str) -> None:
    response = robot_client.get(path)
    assert response.status_code == 403
    assert "robot token can only use the robot routes" in response.json()["detail"]
