from __future__ import annotations

import pytest
import sqlalchemy as sa
from fastapi import FastAPI
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session

from backend.models import AuditEvent, Robot, TrainingSession
from backend.security import hash_token
from helrr.cli import main
from tests.backend.conftest import UserClient
from tests.factories import make_session

ROBOTS = "/api/v1/robots"
ME = "/api/v1/robot/me"


def test_register_shows_the_token_once_and_stores_only_its_hash(
    admin_client: UserClient, db: Session
) -> None:
    response = admin_client.post(ROBOTS, json={"name": "sim-1"})
    assert response.status_code == 201, response.text
    body = response.json()
    token = body["token"]
    assert token.startswith("hlr_") and body["token_prefix"] == token[:8]
    stored = db.get(Robot, body["id"])
    assert stored is not None and stored.token_hash == hash_token(token)
    assert token not in admin_client.get(ROBOTS).text
    assert token not in admin_client.get(f"{ROBOTS}/{body['id']}").text
    assert admin_client.post(ROBOTS, json={"name": "sim-1"}).status_code == 409


def test_bad_names_are_refused_naming_the_field(admin_client: UserClient) -> None:
    for body in ({"name": "has space"}, {"name": ""}, {"name": "x" * 65}, {}):
        response = admin_client.post(ROBOTS, json=body)
        assert response.status_code == 422 and response.json()["detail"].startswith("name: ")


def test_the_robot_reads_itself_and_reports_its_device(
    robot_client: TestClient, robot: Robot, db: Session
) -> None:
    assert robot_client.get(ME).json()["name"] == robot.name
    hello = {"software_version": "0.1.0", "device": {"name": "helrr-sim", "limits": {"v": 1}}}
    response = robot_client.put(f"{ME}/device", json=hello)
    assert response.status_code == 200
    assert response.json()["device"] == hello["device"]
    db.expire_all()
    stored = db.get(Robot, robot.id)
    assert stored is not None and stored.software_version == "0.1.0"
    assert stored.last_seen_at is not None


def test_rotation_replaces_the_token_at_once(
    admin_client: UserClient, app: FastAPI, robot: Robot, robot_token: str
) -> None:
    with TestClient(app, headers={"Authorization": f"Bearer {robot_token}"}) as old:
        assert old.get(ME).status_code == 200
        response = admin_client.post(f"{ROBOTS}/{robot.id}/token")
        assert response.status_code == 200
        new_token = response.json()["token"]
        assert new_token != robot_token
        assert old.get(ME).status_code == 401
    with TestClient(app, headers={"Authorization": f"Bearer {new_token}"}) as new:
        assert new.get(ME).json()["id"] == robot.id


def test_deleting_a_robot_keeps_its_sessions(
    admin_client: UserClient, robot_client: TestClient, robot: Robot, db: Session
) -> None:
    session = make_session(db, robot=robot, status="completed")
    assert admin_client.delete(f"{ROBOTS}/{robot.id}").status_code == 204
    assert admin_client.get(f"{ROBOTS}/{robot.id}").status_code == 404
    assert robot_client.get(ME).status_code == 401
    db.expire_all()
    kept = db.get(TrainingSession, session.id)
    assert kept is not None and kept.robot_id is None
    actions = set(db.scalars(sa.select(AuditEvent.action).where(AuditEvent.object_type == "robot")))
    assert "robot.delete" in actions


def test_clinical_staff_see_robots_but_only_admins_manage_them(
    therapist_client: UserClient, researcher_client: UserClient, robot: Robot
) -> None:
    for client in (therapist_client, researcher_client):
        listed = client.get(ROBOTS).json()
        assert [item["name"] for item in listed["items"]] == [robot.name]
        assert client.get(f"{ROBOTS}/{robot.id}").status_code == 200
        assert client.post(ROBOTS, json={"name": "x"}).status_code == 403
        assert client.post(f"{ROBOTS}/{robot.id}/token").status_code == 403
        assert client.delete(f"{ROBOTS}/{robot.id}").status_code == 403


def test_robot_routes_refuse_user_credentials(therapist_client: UserClient, app: FastAPI) -> None:
    response = therapist_client.get(ME)
    assert response.status_code == 403 and "for robots" in response.json()["detail"]
    token = therapist_client.post("/api/v1/auth/tokens", json={"name": "t"}).json()["token"]
    with TestClient(app, headers={"Authorization": f"Bearer {token}"}) as script:
        response = script.get(ME)
        assert response.status_code == 403 and "personal API token" in response.json()["detail"]


def test_user_routes_refuse_robot_tokens(robot_client: TestClient) -> None:
    for url in ("/api/v1/auth/me", ROBOTS, "/api/v1/subjects"):
        response = robot_client.get(url)
        assert response.status_code == 403, url
        assert "robot token can only use the robot routes" in response.json()["detail"]


def test_cli_robot_register(
    db_url: str,
    tmp_path: object,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    app: FastAPI,
) -> None:
    monkeypatch.setenv("DATABASE_URL", db_url)
    monkeypatch.setenv("HELRR_DATA_DIR", f"{tmp_path}/cli")
    assert main(["robot", "register", "ward-3"]) == 0
    out = capsys.readouterr().out
    token = out.split("robot token (shown once): ")[1].strip()
    with TestClient(app, headers={"Authorization": f"Bearer {token}"}) as robot_client:
        assert robot_client.get(ME).json()["name"] == "ward-3"
    assert main(["robot", "register", "ward-3"]) == 2
    assert "robot name 'ward-3' is taken" in capsys.readouterr().err
