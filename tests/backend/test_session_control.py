"""Session commands relayed to a (fake) controller over the real link: confirmation, refusals
with reasons, timeouts, roles, audit, and the robots' link status."""

from __future__ import annotations

import os

import pytest
import sqlalchemy as sa
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session

from backend.models import AuditEvent, ParameterChange, Robot, TrainingSession
from backend.settings import Settings
from controller.link.messages import EStop, Pause, Reset, SetParams, Start, Stop
from tests.backend.conftest import UserClient, make_test_settings
from tests.backend.link_support import linked_robot, status
from tests.factories import make_robot, make_session

TIMEOUT_S = 0.6


@pytest.fixture
def settings(tmp_path: os.PathLike[str], db_url: str) -> Settings:
    return make_test_settings(
        os.path.join(tmp_path, "data"), db_url, link_command_timeout_s=TIMEOUT_S
    )


def status_of(db: Session, session_id: int) -> str:
    db.expire_all()
    row = db.get(TrainingSession, session_id)
    assert row is not None
    return row.status


def audit_outcomes(db: Session, action: str) -> list[str]:
    db.expire_all()
    return list(
        db.scalars(sa.select(AuditEvent.outcome).where(AuditEvent.action == action).order_by(
            AuditEvent.id))
    )  # fmt: skip


def test_start_relays_the_plan_and_answers_once_the_robot_runs_it(
    client: TestClient, therapist_client: UserClient, db: Session, robot: Robot, robot_token: str
) -> None:
    session = make_session(db, robot=robot)
    with linked_robot(client, robot_token, serve=True) as controller:
        response = therapist_client.post(f"/api/v1/sessions/{session.id}/start")
        assert response.status_code == 200, response.text
        body = response.json()
        assert (body["command"], body["robot_id"], body["robot_state"]) == (
            "start",
            robot.id,
            "running",
        )
        assert body["session"]["status"] == "running"
        assert body["session"]["started_at"] is not None
        start = next(message for message in controller.received if isinstance(message, Start))
        assert start.request_id == body["request_id"]
        assert start.spec.session_id == str(session.id)
        assert start.spec.mode == "motomed"
        assert start.spec.params.f_i_n == 10.0
        assert start.spec.duration_s == 600.0
    assert status_of(db, session.id) == "running"
    assert audit_outcomes(db, "session.start") == ["ok"]


def test_pause_resume_and_stop_follow_the_robot(
    client: TestClient, therapist_client: UserClient, db: Session, robot: Robot, robot_token: str
) -> None:
    session = make_session(db, robot=robot)
    with linked_robot(client, robot_token, serve=True) as controller:
        base = f"/api/v1/sessions/{session.id}"
        assert therapist_client.post(f"{base}/start").status_code == 200
        paused = therapist_client.post(f"{base}/pause")
        assert paused.status_code == 200, paused.text
        assert paused.json()["session"]["status"] == "paused"
        again = therapist_client.post(f"{base}/pause")
        assert again.status_code == 409
        assert "paused" in again.json()["detail"]
        assert therapist_client.post(f"{base}/resume").json()["session"]["status"] == "running"
        stopped = therapist_client.post(f"{base}/stop")
        assert stopped.status_code == 200, stopped.text
        assert stopped.json()["robot_state"] == "stopped"
        assert stopped.json()["session"]["status"] == "completed"
        kinds = [type(message) for message in controller.received]
        assert kinds.count(Pause) == 1 and kinds.count(Stop) == 1
        assert all(
            message.session_id == str(session.id)
            for message in controller.received
            if isinstance(message, Pause | Stop)
        )
    assert status_of(db, session.id) == "completed"


def test_an_offline_robot_gets_409_with_the_reason_and_the_refusal_is_audited(
    therapist_client: UserClient, db: Session, robot: Robot
) -> None:
    session = make_session(db, robot=robot)
    response = therapist_client.post(f"/api/v1/sessions/{session.id}/start")
    assert response.status_code == 409
    assert response.json()["detail"] == (
        f"robot {robot.name!r} is offline: it has no link to the backend"
    )
    assert status_of(db, session.id) == "planned"
    assert audit_outcomes(db, "session.start") == ["denied"]


@pytest.mark.parametrize(
    ("status", "command", "fragment"),
    [
        ("running", "start", "start needs a session that is planned"),
        ("planned", "pause", "pause needs a session that is running"),
        ("running", "resume", "resume needs a session that is paused"),
        ("completed", "stop", "stop needs a session that is paused or running"),
    ],
)
def test_a_status_that_forbids_the_command_is_409(
    *,
    client: TestClient,
    therapist_client: UserClient,
    db: Session,
    robot: Robot,
    robot_token: str,
    status: str,
    command: str,
    fragment: str,
) -> None:
    session = make_session(db, robot=robot, status=status)
    with linked_robot(client, robot_token, serve=True) as controller:
        response = therapist_client.post(f"/api/v1/sessions/{session.id}/{command}")
        assert response.status_code == 409
        assert fragment in response.json()["detail"]
        assert controller.received == []


def test_a_session_without_robot_cannot_start(therapist_client: UserClient, db: Session) -> None:
    session = make_session(db)
    response = therapist_client.post(f"/api/v1/sessions/{session.id}/start")
    assert response.status_code == 409
    assert "has no robot" in response.json()["detail"]
    assert therapist_client.post("/api/v1/sessions/999999/start").status_code == 404


@pytest.mark.parametrize(
    ("state", "fragment"), [("running", "is running with session"), ("fault", "reset it")]
)
def test_a_busy_or_latched_robot_cannot_start_a_session(
    *,
    client: TestClient,
    therapist_client: UserClient,
    db: Session,
    robot: Robot,
    robot_token: str,
    state: str,
    fragment: str,
) -> None:
    session = make_session(db, robot=robot)
    with linked_robot(client, robot_token, serve=True, state=state):
        response = therapist_client.post(f"/api/v1/sessions/{session.id}/start")
    assert response.status_code == 409
    assert fragment in response.json()["detail"]


def test_the_controllers_refusal_is_409_quoting_its_reason(
    client: TestClient, therapist_client: UserClient, db: Session, robot: Robot, robot_token: str
) -> None:
    session = make_session(db, robot=robot)
    with linked_robot(client, robot_token, serve=True) as controller:
        controller.behaviour = "refuse"
        response = therapist_client.post(f"/api/v1/sessions/{session.id}/start")
    assert response.status_code == 409
    assert response.json()["detail"] == (
        f"robot {robot.name!r} refused the command: start refused by test"
    )
    assert status_of(db, session.id) == "planned"
    assert audit_outcomes(db, "session.start") == ["denied"]


def test_no_answer_within_the_timeout_is_504(
    client: TestClient, therapist_client: UserClient, db: Session, robot: Robot, robot_token: str
) -> None:
    session = make_session(db, robot=robot)
    with linked_robot(client, robot_token, serve=True) as controller:
        controller.behaviour = "silent"
        response = therapist_client.post(f"/api/v1/sessions/{session.id}/start")
    assert response.status_code == 504
    assert response.json()["detail"] == (
        f"robot {robot.name!r} did not confirm within {TIMEOUT_S:g} s"
    )
    assert audit_outcomes(db, "session.start") == ["error"]


def test_any_signed_in_user_may_emergency_stop_but_only_clinical_users_reset(
    *,
    client: TestClient,
    therapist_client: UserClient,
    researcher_client: UserClient,
    db: Session,
    robot: Robot,
    robot_token: str,
) -> None:
    session = make_session(db, robot=robot)
    with linked_robot(client, robot_token, serve=True) as controller:
        base = f"/api/v1/sessions/{session.id}"
        assert therapist_client.post(f"{base}/start").status_code == 200
        stopped = researcher_client.post(f"{base}/estop")
        assert stopped.status_code == 200, stopped.text
        assert stopped.json()["robot_state"] == "estop"
        assert stopped.json()["session"]["status"] == "aborted"
        assert any(isinstance(message, EStop) for message in controller.received)
        denied = researcher_client.post(f"{base}/reset")
        assert denied.status_code == 403
        reset = therapist_client.post(f"{base}/reset")
        assert reset.status_code == 200, reset.text
        assert reset.json()["robot_state"] == "idle"
        assert reset.json()["session"]["status"] == "aborted"
        resets = [message for message in controller.received if isinstance(message, Reset)]
        assert [message.by for message in resets] == [therapist_client.user.username]
        nothing = therapist_client.post(f"{base}/reset")
        assert nothing.status_code == 409
        assert "nothing to reset" in nothing.json()["detail"]
    assert audit_outcomes(db, "session.estop") == ["ok"]
    assert audit_outcomes(db, "session.reset") == ["ok", "denied"]


def test_robot_level_estop_and_reset(
    client: TestClient,
    therapist_client: UserClient,
    db: Session,
    robot: Robot,
    robot_token: str,
) -> None:
    session = make_session(db, robot=robot, status="running")
    with linked_robot(client, robot_token, serve=True, state="running",
                      session_id=str(session.id)) as controller:  # fmt: skip
        controller.session_id = str(session.id)
        response = therapist_client.post(f"/api/v1/robots/{robot.id}/estop")
        assert response.status_code == 200, response.text
        assert response.json()["sessions"] == [session.id]
        assert status_of(db, session.id) == "aborted"
        reset = therapist_client.post(f"/api/v1/robots/{robot.id}/reset")
        assert reset.status_code == 200, reset.text
        assert reset.json()["robot_state"] == "idle"
    assert therapist_client.post("/api/v1/robots/999999/estop").status_code == 404
    assert audit_outcomes(db, "robot.estop") == ["ok", "denied"]


def test_commands_need_the_csrf_header_with_a_cookie(
    therapist_client: UserClient, db: Session, robot: Robot
) -> None:
    session = make_session(db, robot=robot)
    response = therapist_client.post(
        f"/api/v1/sessions/{session.id}/start", headers={"X-CSRF-Token": ""}
    )
    assert response.status_code == 403
    assert "CSRF" in response.json()["detail"]


def test_link_status_of_the_robots(
    client: TestClient,
    researcher_client: UserClient,
    db: Session,
    robot: Robot,
    robot_token: str,
) -> None:
    other = make_robot(db, name="zz-offline")
    with linked_robot(client, robot_token, view_port=9001, software_version="9.9"):
        one = researcher_client.get(f"/api/v1/robots/{robot.id}/link")
        assert one.status_code == 200
        assert one.json() | {"connected_at": None, "status": None} == {
            "robot_id": robot.id, "name": robot.name, "online": True, "state": "ready",
            "session_id": None, "software_version": "9.9", "connected_at": None,
            "view_available": True, "status": None,
        }  # fmt: skip
        assert one.json()["status"]["state"] == "ready"
        listing = researcher_client.get("/api/v1/link/robots").json()
        assert listing["count"] == 2
        assert [(item["name"], item["online"]) for item in listing["items"]] == [
            (robot.name, True), (other.name, False)
        ]  # fmt: skip
    assert researcher_client.get("/api/v1/robots/999999/link").status_code == 404


# --- live parameter changes -------------------------------------------------------------------


def test_a_live_parameter_change_is_relayed_applied_and_stored_once_as_applied(
    client: TestClient, therapist_client: UserClient, db: Session, robot: Robot, robot_token: str
) -> None:
    session = make_session(db, robot=robot)
    with linked_robot(client, robot_token, serve=True) as controller:
        assert therapist_client.post(f"/api/v1/sessions/{session.id}/start").status_code == 200
        response = therapist_client.post(
            f"/api/v1/sessions/{session.id}/parameters", json={"params": {"f_i_n": 12.5}}
        )
        assert response.status_code == 201, response.text
        body = response.json()
        relayed = [message for message in controller.received if isinstance(message, SetParams)]
        assert len(relayed) == 1
        assert relayed[0].params.f_i_n == 12.5
        assert (relayed[0].source, relayed[0].changed_by) == ("web", therapist_client.user.username)
        assert body["tick"] == controller.tick
        assert (body["source"], body["changed_by_id"]) == ("web", therapist_client.user.id)
        assert (body["before"]["f_i_n"], body["after"]["f_i_n"]) == (10.0, 12.5)
        listed = therapist_client.get(f"/api/v1/sessions/{session.id}/parameter-changes").json()
        assert [item["id"] for item in listed["items"]] == [body["id"]]
        detail = therapist_client.get(f"/api/v1/sessions/{session.id}").json()
        assert detail["params_current"]["f_i_n"] == 12.5

        controller.behaviour = "refuse"
        refused = therapist_client.post(
            f"/api/v1/sessions/{session.id}/parameters", json={"params": {"f_i_n": 13.0}}
        )
        assert refused.status_code == 409
        assert "set_params refused by test" in refused.json()["detail"]
    offline = therapist_client.post(
        f"/api/v1/sessions/{session.id}/parameters", json={"params": {"f_i_n": 13.0}}
    )
    assert offline.status_code == 409
    assert "offline" in offline.json()["detail"]
    count = db.scalar(sa.select(sa.func.count()).where(ParameterChange.session_id == session.id))
    assert count == 1


def test_a_planned_sessions_parameters_change_without_the_robot(
    therapist_client: UserClient, db: Session, robot: Robot
) -> None:
    session = make_session(db, robot=robot)
    response = therapist_client.post(
        f"/api/v1/sessions/{session.id}/parameters", json={"params": {"v_lm_mm_s": 60.0}}
    )
    assert response.status_code == 201, response.text
    assert response.json()["after"]["v_lm_mm_s"] == 60.0


def test_an_estop_raced_by_a_reset_is_answered_with_the_robots_actual_state(
    client: TestClient, therapist_client: UserClient, db: Session, robot: Robot, robot_token: str
) -> None:
    """The controller carried the stop out, but another client's reset moved the robot on
    before any "estop" state was reported: the stop is confirmed by its request id in the
    next status, and the answer is where the robot is now — never a 504 (issue 9, part 6)."""
    session = make_session(db, robot=robot, status="running")
    with linked_robot(client, robot_token, state="running",
                      session_id=str(session.id)) as controller:  # fmt: skip
        controller.behaviour = "silent"

        def stopped_then_reset(message: object) -> None:
            if isinstance(message, EStop) and message.request_id is not None:
                done = status("ready").model_copy(update={"executed": [message.request_id]})
                controller.send(done)

        controller.on_command = stopped_then_reset
        controller.serve()
        response = therapist_client.post(f"/api/v1/sessions/{session.id}/estop")
        assert response.status_code == 200, response.text
        assert response.json()["robot_state"] == "ready"
        assert response.json()["session"]["status"] == "aborted"
    assert audit_outcomes(db, "session.estop") == ["ok"]
