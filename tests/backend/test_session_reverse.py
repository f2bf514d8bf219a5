"""Program events and the reversal through the backend (issue 13 part 2): segment and direction
events from the link are stored once and listed by GET /sessions/{id}/events; POST
/sessions/{id}/reverse relays the reversal with its requester and answers once the controller
reports the new direction; 409 for CPM, a session that is not running, and the controller's
refusal (the approach)."""

from __future__ import annotations

import sqlalchemy as sa
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session

from backend.models import AuditEvent, ProgramEvent, Robot
from controller.link.messages import Reverse
from tests.backend.conftest import UserClient
from tests.backend.link_support import direction_event, linked_robot, segment_event
from tests.factories import make_session


def _actions(db: Session, action: str) -> list[str]:
    db.expire_all()
    return list(db.scalars(sa.select(AuditEvent.outcome).where(AuditEvent.action == action)))


def test_reverse_is_relayed_with_its_requester_and_stored_as_a_direction_event(
    client: TestClient, therapist_client: UserClient, db: Session, robot: Robot, robot_token: str
) -> None:
    session = make_session(db, robot=robot)
    base = f"/api/v1/sessions/{session.id}"
    with linked_robot(client, robot_token, serve=True) as controller:
        assert therapist_client.post(f"{base}/start").status_code == 200
        response = therapist_client.post(f"{base}/reverse")
        assert response.status_code == 200, response.text
        body = response.json()
        assert (body["command"], body["robot_state"]) == ("reverse", "running")
        assert body["session"]["status"] == "running"
        sent = [m for m in controller.received if isinstance(m, Reverse)]
        assert len(sent) == 1
        assert (sent[0].request_id, sent[0].session_id, sent[0].by) == (
            body["request_id"], str(session.id), therapist_client.user.username,
        )  # fmt: skip
        events = therapist_client.get(f"{base}/events").json()
    assert events["count"] == 1
    (event,) = events["items"]
    assert event == {
        "type": "direction", "tick": controller.tick, "time_s": controller.tick * 0.002,
        "direction": "cw", "by": therapist_client.user.username, "cause": "therapist",
    }  # fmt: skip
    assert _actions(db, "session.reverse") == ["ok"]


def test_reverse_is_409_for_cpm_a_session_not_running_and_the_controllers_refusal(
    client: TestClient, therapist_client: UserClient, db: Session, robot: Robot, robot_token: str
) -> None:
    planned = make_session(db, robot=robot)
    cpm = make_session(db, robot=robot, mode="cpm", direction=None, status="running",
                       trajectory={"kind": "line"})  # fmt: skip
    with linked_robot(client, robot_token, serve=True) as controller:
        response = therapist_client.post(f"/api/v1/sessions/{planned.id}/reverse")
        assert response.status_code == 409
        assert "reverse needs a session that is running" in response.json()["detail"]
        response = therapist_client.post(f"/api/v1/sessions/{cpm.id}/reverse")
        assert response.status_code == 409
        assert "only a MOTomed session changes direction" in response.json()["detail"]
        assert therapist_client.post(f"/api/v1/sessions/{planned.id}/start").status_code == 200
        controller.behaviour = "refuse"
        response = therapist_client.post(f"/api/v1/sessions/{planned.id}/reverse")
        assert response.status_code == 409
        assert response.json()["detail"].endswith("refused the command: reverse refused by test")
    assert not [m for m in controller.received if isinstance(m, Reverse) and m.session_id
                == str(cpm.id)]  # fmt: skip
    assert _actions(db, "session.reverse") == ["denied", "denied", "denied"]


def test_researchers_cannot_reverse(
    researcher_client: UserClient, db: Session, robot: Robot
) -> None:
    session = make_session(db, robot=robot, status="running")
    response = researcher_client.post(f"/api/v1/sessions/{session.id}/reverse")
    assert response.status_code == 403


def test_segment_and_direction_events_are_stored_once_in_tick_order(
    client: TestClient, therapist_client: UserClient, db: Session, robot: Robot, robot_token: str
) -> None:
    session = make_session(db, robot=robot, status="running")
    with linked_robot(client, robot_token) as controller:
        seq = 0
        sent = [
            segment_event(session.id, seq, 0, 0, "passive", label="warm up"),
            segment_event(session.id, seq + 1, 30_000, 1, "active_assisted"),
            direction_event(session.id, seq + 2, 31_000, "cw", cause="spasm"),
        ]
        for event in [*sent, sent[1]]:  # the last one resent after a reconnect
            controller.send(event)
        controller.sync()
    listed = therapist_client.get(f"/api/v1/sessions/{session.id}/events").json()
    assert [(e["type"], e["tick"]) for e in listed["items"]] == [
        ("segment", 0), ("segment", 30_000), ("direction", 31_000),
    ]  # fmt: skip
    assert listed["items"][0] == {
        "type": "segment", "tick": 0, "time_s": 0.0, "index": 0, "training": "passive",
        "direction": "ccw", "label": "warm up",
    }  # fmt: skip
    assert listed["items"][2]["cause"] == "spasm" and listed["items"][2]["by"] is None
    db.expire_all()
    assert db.scalar(sa.select(sa.func.count()).select_from(ProgramEvent)) == 3


def test_the_robots_http_events_take_segment_and_direction_events(
    client: TestClient, therapist_client: UserClient, db: Session, robot: Robot, robot_token: str
) -> None:
    session = make_session(db, robot=robot, status="running")
    url = f"/api/v1/robot/sessions/{session.id}/events"
    headers = {"Authorization": f"Bearer {robot_token}"}
    segment = {"type": "segment", "tick": 500, "time_s": 1.0, "index": 0, "training": "active",
               "direction": "cw", "label": "push"}  # fmt: skip
    direction = {"type": "direction", "tick": 900, "time_s": 1.8, "direction": "ccw",
                 "cause": "therapist", "by": "therapist1"}  # fmt: skip
    response = client.post(url, json={"events": [segment, direction, segment]}, headers=headers)
    assert response.status_code == 200, response.text
    assert (response.json()["stored"], response.json()["duplicates"]) == (2, 1)
    listed = therapist_client.get(f"/api/v1/sessions/{session.id}/events").json()["items"]
    assert listed == [
        {**segment},
        {"type": "direction", "tick": 900, "time_s": 1.8, "direction": "ccw", "by": "therapist1",
         "cause": "therapist"},
    ]  # fmt: skip
    bad = client.post(url, json={"events": [{**segment, "training": "sprint"}]}, headers=headers)
    assert bad.status_code == 422
    assert bad.json()["detail"].startswith("events.0.segment.training")
