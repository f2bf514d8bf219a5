"""The patient's screen: a view-only token bound to one session — issued (with its page address
and QR code), refused by every other route, read through its own live stream, expired, revoked
by the therapist and by the session's end, and its stop request carried out and audited."""

from __future__ import annotations

import json
from typing import Any

import pytest
import sqlalchemy as sa
from fastapi import FastAPI
from fastapi.routing import APIWebSocketRoute, iter_route_contexts
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session
from starlette.routing import Mount
from starlette.websockets import WebSocketDisconnect

from backend.api.routes import patient_view as patient_routes
from backend.api.routes.patient_view import SCREEN_COLUMNS, SUBPROTOCOL, screen_message
from backend.models import AuditEvent, PatientViewToken, Robot, TrainingSession
from tests.backend.conftest import FakeClock, UserClient
from tests.backend.link_support import linked_robot, state_event, telemetry
from tests.factories import make_session

LIVE = "/api/v1/patient-view/live"
PATIENT_ROUTES = {("WS", LIVE), ("POST", "/api/v1/patient-view/stop")}


def issue(client: UserClient, session_id: int, **body: Any) -> dict[str, Any]:
    response = client.post(f"/api/v1/sessions/{session_id}/patient-view", json=body)
    assert response.status_code == 201, response.text
    answer: dict[str, Any] = response.json()
    return answer


def open_screen(client: TestClient, token: str) -> Any:
    return client.websocket_connect(LIVE, subprotocols=[SUBPROTOCOL, token])


def receive(websocket: Any) -> dict[str, Any]:
    message: dict[str, Any] = json.loads(websocket.receive_text())
    return message


def refused(client: TestClient, token: str | None) -> tuple[int, str]:
    protocols = [SUBPROTOCOL] if token is None else [SUBPROTOCOL, token]
    with (
        client.websocket_connect(LIVE, subprotocols=protocols) as websocket,
        pytest.raises(WebSocketDisconnect) as closed,
    ):
        websocket.receive_text()
    return closed.value.code, closed.value.reason


def actions(db: Session) -> list[tuple[str, str]]:
    db.expire_all()
    rows = db.execute(sa.select(AuditEvent.action, AuditEvent.actor).order_by(AuditEvent.id))
    return [(a, b) for a, b in rows if a.startswith("patient_view.")]


def test_issue_gives_a_link_and_qr_and_is_audited(
    therapist_client: UserClient, db: Session
) -> None:
    session = make_session(db, therapist=therapist_client.user)
    answer = issue(therapist_client, session.id, minutes=30)
    assert answer["token"].startswith("hlp_")
    assert answer["url"].endswith(f"/patient#token={answer['token']}")
    assert answer["qr_svg"].startswith("data:image/svg+xml")
    assert answer["allow_stop"] is True
    row = db.get(PatientViewToken, answer["token_id"])
    assert row is not None and row.session_id == session.id
    assert answer["token"] not in {row.token_hash, row.prefix}  # only its hash is kept
    assert actions(db) == [("patient_view.issue", therapist_client.user.username)]


@pytest.mark.parametrize(
    ("body", "field"),
    [({"minutes": 1}, "minutes"), ({"minutes": "30"}, "minutes"), ({"allow_stop": 1}, "allow_stop"),
     ({"token": "x"}, "token")],
)  # fmt: skip
def test_issue_refuses_bad_input_naming_the_field(
    therapist_client: UserClient, db: Session, body: dict[str, Any], field: str
) -> None:
    session = make_session(db, therapist=therapist_client.user)
    response = therapist_client.post(f"/api/v1/sessions/{session.id}/patient-view", json=body)
    assert response.status_code == 422
    assert field in response.text


def test_an_ended_session_gets_no_patient_screen(therapist_client: UserClient, db: Session) -> None:
    session = make_session(db, therapist=therapist_client.user, status="completed")
    response = therapist_client.post(f"/api/v1/sessions/{session.id}/patient-view", json={})
    assert response.status_code == 409
    assert "nothing live" in response.json()["detail"]


def _routes(app: FastAPI) -> list[tuple[str, str]]:
    found = []
    for context in iter_route_contexts(app.routes):
        if isinstance(context.original_route, Mount) or context.path is None:
            continue
        if context.name == "client_route":
            continue  # the web UI's pages: static files holding no data
        path = context.path.replace("{path:path}", "index.html")
        for name in ("session_id", "subject_id", "user_id", "robot_id", "model_id", "token_id"):
            path = path.replace("{" + name + "}", "1")
        if isinstance(context.original_route, APIWebSocketRoute):
            found.append(("WS", path))
        else:
            found.extend((m, path) for m in sorted((context.methods or set()) - {"HEAD"}))
    return found


PUBLIC = {("POST", "/api/v1/auth/login"), ("GET", "/api/v1/health"),
          ("GET", "/api/v1/openapi.json"), ("GET", "/openapi.json"), ("GET", "/docs")}  # fmt: skip


def test_the_token_opens_nothing_but_its_screen(
    app: FastAPI, therapist_client: UserClient, db: Session
) -> None:
    session = make_session(db, therapist=therapist_client.user, status="running")
    token = issue(therapist_client, session.id)["token"]
    failures = []
    checked = 0
    with TestClient(app, headers={"Authorization": f"Bearer {token}"}) as holder:
        for method, path in _routes(app):
            if (method, path) in PATIENT_ROUTES or (method, path) in PUBLIC:
                continue
            checked += 1
            if method == "WS":
                try:
                    with holder.websocket_connect(path, subprotocols=[SUBPROTOCOL, token]) as ws:
                        ws.receive_text()
                    failures.append(f"WS {path}: served")
                except WebSocketDisconnect as exc:
                    if exc.code != 1008:
                        failures.append(f"WS {path}: {exc.code}")
                continue
            response = holder.request(method, path)
            if response.status_code not in {401, 403}:
                failures.append(f"{method} {path}: {response.status_code} {response.text[:80]}")
        forbidden = holder.get("/api/v1/auth/me")
    assert checked > 40
    assert failures == []
    assert forbidden.status_code == 403
    assert "patient-screen token can only read" in forbidden.json()["detail"]


def test_the_screen_reads_its_session_live_and_nothing_more(
    client: TestClient, therapist_client: UserClient, db: Session, robot: Robot, robot_token: str
) -> None:
    session = make_session(db, therapist=therapist_client.user, robot=robot)
    other = make_session(db, therapist=therapist_client.user, robot=robot)
    token = issue(therapist_client, session.id, allow_stop=False)["token"]
    with linked_robot(client, robot_token) as controller, open_screen(client, token) as screen:
        hello = receive(screen)
        assert hello["type"] == "hello"
        assert hello["session"]["id"] == session.id
        assert hello["session"]["params_current"]["f_i_n"] == 10.0
        assert hello["session"]["duration_target_s"] == 600.0
        assert "subject_code" not in hello["session"] and hello["allow_stop"] is False
        assert hello["robot"] == {"type": "robot", "online": True, "state": "ready"}
        controller.send(state_event(other.id, 0, 0, "running", "ready"))
        controller.send(telemetry(other.id, 0, 0))
        controller.send(state_event(session.id, 1, 0, "running", "ready"))
        controller.send(telemetry(session.id, 0, 0))
        seen = []
        while True:
            message = receive(screen)
            seen.append(message["type"])
            if message["type"] == "telemetry":
                break
        assert message["session_id"] == session.id
        assert set(message["columns"]) == set(SCREEN_COLUMNS)
        assert "event" not in seen  # state changes reach it as session status only
    assert ("patient_view.open", f"patient-view:{hello_token_id(db, session.id)}") in actions(db)


def hello_token_id(db: Session, session_id: int) -> int:
    return int(
        db.scalar(sa.select(PatientViewToken.id).where(PatientViewToken.session_id == session_id))
        or 0
    )


def test_screen_message_keeps_only_what_the_screen_draws() -> None:
    assert screen_message('{"type":"event","event":{}}') is None
    robot = json.loads(screen_message('{"type":"robot","online":true,"state":"x","cause":1}') or "")
    assert robot == {"type": "robot", "online": True, "state": "x"}
    session = '{"type":"session","session_id":1,"status":"completed"}'
    assert screen_message(session) == session


def test_no_unknown_expired_or_revoked_token_opens_a_screen(
    client: TestClient, therapist_client: UserClient, db: Session, clock: FakeClock
) -> None:
    session = make_session(db, therapist=therapist_client.user, status="running")
    assert refused(client, None)[0] == 1008
    assert refused(client, "hlp_" + "x" * 43) == (1008, "unknown patient-screen token")
    assert client.post("/api/v1/patient-view/stop").status_code == 401

    short = issue(therapist_client, session.id, minutes=5)["token"]
    clock.advance(5 * 60 + 1)
    code, reason = refused(client, short)
    assert code == 1008 and "expired" in reason

    token = issue(therapist_client, session.id)["token"]
    with open_screen(client, token) as screen:
        assert receive(screen)["type"] == "hello"
    answer = therapist_client.delete(f"/api/v1/sessions/{session.id}/patient-view")
    assert answer.json() == {"session_id": session.id, "revoked": 2}
    code, reason = refused(client, token)
    assert code == 1008 and f"closed by {therapist_client.user.username}" in reason
    assert [a for a, _ in actions(db)].count("patient_view.revoke") == 1


def test_an_open_screen_closes_when_revoked_and_tokens_end_with_the_session(
    client: TestClient,
    therapist_client: UserClient,
    db: Session,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(patient_routes, "REVALIDATE_S", 0.05)
    session = make_session(db, therapist=therapist_client.user, status="running")
    token = issue(therapist_client, session.id)["token"]
    with open_screen(client, token) as screen:
        assert receive(screen)["type"] == "hello"
        therapist_client.delete(f"/api/v1/sessions/{session.id}/patient-view")
        with pytest.raises(WebSocketDisconnect) as closed:
            receive(screen)
        assert closed.value.code == 1008

    token = issue(therapist_client, session.id)["token"]
    ended = therapist_client.patch(
        f"/api/v1/sessions/{session.id}", json={"status": "completed", "reason": "done"}
    )
    assert ended.status_code == 200, ended.text
    code, reason = refused(client, token)
    assert code == 1008 and "session completed" in reason
    db.expire_all()
    rows = db.scalars(sa.select(PatientViewToken).where(PatientViewToken.session_id == session.id))
    assert all(row.revoked_at is not None for row in rows)


def test_the_patients_stop_request_stops_the_session_and_is_audited(
    client: TestClient, therapist_client: UserClient, db: Session, robot: Robot, robot_token: str
) -> None:
    session = make_session(db, therapist=therapist_client.user, robot=robot)
    token = issue(therapist_client, session.id)["token"]
    no_stop = issue(therapist_client, session.id, allow_stop=False)["token"]
    with linked_robot(client, robot_token, serve=True):
        assert therapist_client.post(f"/api/v1/sessions/{session.id}/start").status_code == 200
        refused_stop = client.post(
            "/api/v1/patient-view/stop", headers={"Authorization": f"Bearer {no_stop}"}
        )
        assert refused_stop.status_code == 403
        stopped = client.post(
            "/api/v1/patient-view/stop", headers={"Authorization": f"Bearer {token}"}
        )
        assert stopped.status_code == 200, stopped.text
        assert stopped.json() == {"session_id": session.id, "status": "completed"}
    db.expire_all()
    row = db.get(TrainingSession, session.id)
    assert row is not None and row.status == "completed"
    stop = db.scalars(sa.select(AuditEvent).where(AuditEvent.action == "patient_view.stop")).one()
    assert stop.actor.startswith("patient-view:")
    assert stop.detail == {
        "token_id": stop.detail["token_id"],
        "issued_by": therapist_client.user.username,
    }
    # The session's end revoked the token: asking again is refused.
    again = client.post("/api/v1/patient-view/stop", headers={"Authorization": f"Bearer {token}"})
    assert again.status_code == 401
