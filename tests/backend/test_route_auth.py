"""Every route of the app, enumerated from ``app.routes``, refuses requests without credentials;
robot-only routes (``/api/v1/robot/...``) refuse user credentials and every other route refuses
robot tokens. Public: login, health, the OpenAPI document and docs, the web UI's static files.
Every route about one subject is classified for care teams and checked with a therapist on the
subject's team and one off it."""

from __future__ import annotations

import re
from collections.abc import Callable, Iterator

import pytest
import sqlalchemy as sa
from fastapi import FastAPI
from fastapi.routing import APIWebSocketRoute, iter_route_contexts
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session
from starlette.routing import Mount
from starlette.websockets import WebSocketDisconnect

from backend.api.deps import ROBOT_ROUTE_PREFIX
from backend.models import AuditEvent
from tests.backend.conftest import UserClient
from tests.factories import make_session, make_subject, make_user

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


# --- Care teams: every route about one subject (or one of its sessions), on-team vs off-team ---

TEAM = "team"  # admins and the subject's care team only: off-team therapists get 403
OPEN = "open"  # every clinician (pseudonymous answers, or halting a robot)
ADMIN = "admin"  # admins only, whatever the team
SUBJECT_ROUTES: dict[tuple[str, str], str] = {
    ("GET", "/api/v1/subjects/{subject_id}"): OPEN,
    ("PATCH", "/api/v1/subjects/{subject_id}"): TEAM,
    ("DELETE", "/api/v1/subjects/{subject_id}"): ADMIN,
    ("GET", "/api/v1/subjects/{subject_id}/identity"): TEAM,
    ("PUT", "/api/v1/subjects/{subject_id}/identity"): TEAM,
    ("GET", "/api/v1/subjects/{subject_id}/care-team"): OPEN,
    ("PUT", "/api/v1/subjects/{subject_id}/care-team/{user_id}"): TEAM,
    ("DELETE", "/api/v1/subjects/{subject_id}/care-team/{user_id}"): TEAM,
    ("GET", "/api/v1/subjects/{subject_id}/export.zip"): OPEN,
    ("GET", "/api/v1/subjects/{subject_id}/fhir"): OPEN,
    ("POST", "/api/v1/subjects/{subject_id}/participation"): OPEN,
    ("GET", "/api/v1/subjects/{subject_id}/participation"): OPEN,
    ("GET", "/api/v1/subjects/{subject_id}/recommendation"): OPEN,
    ("GET", "/api/v1/subjects/{subject_id}/progress"): OPEN,
    ("GET", "/api/v1/subjects/{subject_id}/last-plan"): OPEN,
    ("POST", "/api/v1/sessions"): TEAM,
    ("GET", "/api/v1/sessions/{session_id}"): OPEN,
    ("GET", "/api/v1/sessions/{session_id}/summary"): OPEN,
    ("PATCH", "/api/v1/sessions/{session_id}"): TEAM,
    ("PUT", "/api/v1/sessions/{session_id}/questionnaire"): TEAM,
    ("GET", "/api/v1/sessions/{session_id}/questionnaire"): OPEN,
    ("POST", "/api/v1/sessions/{session_id}/parameters"): TEAM,
    ("GET", "/api/v1/sessions/{session_id}/parameter-changes"): OPEN,
    ("GET", "/api/v1/sessions/{session_id}/safety-events"): OPEN,
    ("GET", "/api/v1/sessions/{session_id}/events"): OPEN,
    ("GET", "/api/v1/sessions/{session_id}/telemetry"): OPEN,
    ("GET", "/api/v1/sessions/{session_id}/telemetry/verify"): OPEN,
    ("GET", "/api/v1/sessions/{session_id}/export.csv"): OPEN,
    ("GET", "/api/v1/sessions/{session_id}/export.json"): OPEN,
    ("GET", "/api/v1/sessions/{session_id}/fhir"): OPEN,
    ("GET", "/api/v1/sessions/{session_id}/export.parquet"): OPEN,
    ("POST", "/api/v1/sessions/{session_id}/start"): TEAM,
    ("POST", "/api/v1/sessions/{session_id}/pause"): OPEN,
    ("POST", "/api/v1/sessions/{session_id}/resume"): TEAM,
    ("POST", "/api/v1/sessions/{session_id}/stop"): OPEN,
    ("POST", "/api/v1/sessions/{session_id}/reverse"): TEAM,  # it moves the leg, as resume
    ("POST", "/api/v1/sessions/{session_id}/estop"): OPEN,
    ("POST", "/api/v1/sessions/{session_id}/reset"): OPEN,
    ("POST", "/api/v1/sessions/{session_id}/patient-view"): TEAM,
    ("GET", "/api/v1/sessions/{session_id}/mechanics"): OPEN,
    ("DELETE", "/api/v1/sessions/{session_id}/patient-view"): OPEN,
}


def _bodies(subject_id: int) -> dict[tuple[str, str], object]:
    """A valid body per route, so that the care-team check, not validation, answers."""
    return {
        ("PATCH", "/api/v1/subjects/{subject_id}"): {"notes": "x"},
        ("PUT", "/api/v1/subjects/{subject_id}/identity"): {"full_name": "A B"},
        ("POST", "/api/v1/subjects/{subject_id}/participation"): {},
        ("POST", "/api/v1/sessions"): {
            "subject_id": subject_id,
            "mode": "cpm",
            "duration_s": 60.0,
        },
        ("PATCH", "/api/v1/sessions/{session_id}"): {"status": "running"},
        ("PUT", "/api/v1/sessions/{session_id}/questionnaire"): {
            "feeling": "boredom",
            "score": 1,
        },
        ("POST", "/api/v1/sessions/{session_id}/parameters"): {"params": {"f_i_n": 11.0}},
        ("POST", "/api/v1/sessions/{session_id}/patient-view"): {},
    }


def test_every_subject_route_is_classified_for_care_teams(app: FastAPI) -> None:
    templates = {
        (method, context.path)
        for context in iter_route_contexts(app.routes)
        if context.path
        and ("{subject_id}" in context.path or "{session_id}" in context.path)
        and not _is_robot_route(context.path)
        for method in (context.methods or {"WS"}) - {"HEAD"}
    }
    templates.discard(("WS", "/api/v1/sessions/{session_id}/live"))  # pseudonymous telemetry
    assert templates <= set(SUBJECT_ROUTES), sorted(templates - set(SUBJECT_ROUTES))


def test_on_team_and_off_team_therapists_by_route(
    user_client_factory: Callable[..., UserClient], db: Session
) -> None:
    """The role-by-route matrix for therapists: on the subject's care team, every route but the
    admin's answers without 403; off the team, exactly the TEAM routes answer 403."""
    on_team, off_team = user_client_factory("therapist"), user_client_factory("therapist")
    colleague = make_user(db, role="therapist")
    failures = []
    for (method, template), rule in SUBJECT_ROUTES.items():
        subject = make_subject(db, care_team=[on_team.user, colleague])
        session = make_session(db, subject=subject, therapist=on_team.user, status="paused")
        path = template.format(subject_id=subject.id, session_id=session.id, user_id=colleague.id)
        body = _bodies(subject.id).get((method, template))
        for label, client in (("on-team", on_team), ("off-team", off_team)):
            status = client.request(method, path, json=body).status_code
            refused = rule == ADMIN or (rule == TEAM and label == "off-team")
            if (status == 403) != refused:
                failures.append(f"{label} {method} {template}: {status}")
    assert failures == []
    db.expire_all()
    denied = db.scalars(
        sa.select(AuditEvent).where(
            AuditEvent.outcome == "denied", AuditEvent.actor_id == off_team.user.id
        )
    ).all()
    # Every refusal for the team is audited (other refusals here: the robot is offline).
    for_team = [e for e in denied if "care team" in str((e.detail or {}).get("reason"))]
    assert len(for_team) == sum(rule == TEAM for rule in SUBJECT_ROUTES.values())
    assert [e.action for e in denied if e.action == "auth.role"] == ["auth.role"]
