"""The robot's event reports (state, applied parameters, safety) and the event lists."""

from __future__ import annotations

import json
from typing import Any

import sqlalchemy as sa
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session

from backend.models import ParameterChange, Robot, SafetyEvent, TrainingSession
from controller.fpvc import DEFAULT_PARAMS
from tests.backend.conftest import UserClient
from tests.factories import make_robot, make_session


def _events_url(session_id: int) -> str:
    return f"/api/v1/robot/sessions/{session_id}/events"


def _post(client: TestClient, session_id: int, *events: dict[str, Any]) -> Any:
    return client.post(_events_url(session_id), json={"events": list(events)})


def _state(status: str, tick: int) -> dict[str, Any]:
    return {"type": "state", "tick": tick, "time_s": tick * 0.002, "status": status}


def _safety(kind: str, tick: int, **extra: Any) -> dict[str, Any]:
    return {"type": "safety", "tick": tick, "time_s": tick * 0.002, "kind": kind, **extra}


def _session(db: Session, session_id: int) -> TrainingSession:
    db.expire_all()
    row = db.get(TrainingSession, session_id)
    assert row is not None
    return row


def test_state_events_drive_the_session_status(
    robot_client: TestClient, robot: Robot, db: Session
) -> None:
    row = make_session(db, robot=robot)
    response = _post(robot_client, row.id, _state("running", 0), _state("paused", 500))
    assert response.status_code == 200, response.text
    assert response.json() == {"session_id": row.id, "stored": 2, "duplicates": 0,
                               "ignored": 0, "status": "paused"}  # fmt: skip
    again = _post(robot_client, row.id, _state("paused", 500))
    assert again.json()["duplicates"] == 1
    done = _post(robot_client, row.id, _state("running", 900), _state("completed", 3000))
    assert done.json()["status"] == "completed"
    stored = _session(db, row.id)
    assert stored.started_at is not None and stored.ended_at is not None


def test_a_refused_transition_stores_nothing_of_the_batch(
    robot_client: TestClient, robot: Robot, db: Session
) -> None:
    row = make_session(db, robot=robot)
    response = _post(robot_client, row.id, _safety("spasm", 10), _state("paused", 20))
    assert response.status_code == 409
    assert "planned to paused" in response.json()["detail"]
    assert _session(db, row.id).status == "planned"
    assert db.scalar(sa.select(sa.func.count()).select_from(SafetyEvent)) == 0


def test_the_first_end_stands(robot_client: TestClient, robot: Robot, db: Session) -> None:
    row = make_session(db, robot=robot, status="aborted")
    response = _post(robot_client, row.id, _state("completed", 100), _safety("stop", 100))
    assert response.status_code == 200
    assert (response.json()["ignored"], response.json()["stored"]) == (1, 1)
    assert _session(db, row.id).status == "aborted"


def test_safety_events_are_stored_once_and_listed(
    robot_client: TestClient, therapist_client: UserClient, robot: Robot, db: Session
) -> None:
    row = make_session(db, robot=robot, status="running")
    batch = [
        _safety("mcf_limit", 700, value=182.5, threshold=180.0, message="|MCF| above limit"),
        _safety("non_finite", 40, value=float("nan"), message="pedal_x_mm"),
        _safety("spasm", 300, value=131.0, threshold=120.0),
    ]
    # json= refuses NaN; Python's json writes it as the token NaN, which the route reads.
    body = json.dumps({"events": batch})
    response = robot_client.post(
        _events_url(row.id), content=body, headers={"Content-Type": "application/json"}
    )
    assert response.status_code == 200, response.text
    assert response.json()["stored"] == 3
    resent = robot_client.post(
        _events_url(row.id), content=body, headers={"Content-Type": "application/json"}
    )
    assert (resent.json()["stored"], resent.json()["duplicates"]) == (0, 3)
    listed = therapist_client.get(f"/api/v1/sessions/{row.id}/safety-events")
    assert listed.status_code == 200
    items = listed.json()["items"]
    assert listed.json()["count"] == 3
    assert [item["kind"] for item in items] == ["non_finite", "spasm", "mcf_limit"]
    assert items[0]["value"] is None
    assert items[0]["message"] == "pedal_x_mm (value nan)"
    assert (items[2]["value"], items[2]["threshold"]) == (182.5, 180.0)
    # Each carries its plain words; the code and figures stay as recorded.
    assert items[2]["text"]["title"] == "Force too high"
    assert "Reset the robot" in items[2]["text"]["todo"]
    assert items[0]["text"]["title"] == "Invalid sensor value"
    page = therapist_client.get(
        f"/api/v1/sessions/{row.id}/safety-events", params={"limit": 1, "offset": 1}
    ).json()
    assert [item["kind"] for item in page["items"]] == ["spasm"]
    assert page["count"] == 3


def test_applied_parameters_update_the_session(
    robot_client: TestClient, researcher_client: UserClient, robot: Robot, db: Session
) -> None:
    row = make_session(db, robot=robot, status="running")
    before = DEFAULT_PARAMS.model_dump()
    after = {**before, "f_i_n": 15.0}
    event = {"type": "parameters", "tick": 2500, "time_s": 5.0, "before": before, "after": after}
    response = _post(robot_client, row.id, event)
    assert response.status_code == 200, response.text
    assert _post(robot_client, row.id, event).json()["duplicates"] == 1
    assert _session(db, row.id).params_current["f_i_n"] == 15.0
    changes = researcher_client.get(f"/api/v1/sessions/{row.id}/parameter-changes").json()
    assert changes["count"] == 1
    change = changes["items"][0]
    assert (change["source"], change["tick"], change["changed_by_id"]) == ("controller", 2500,
                                                                          None)  # fmt: skip
    assert db.scalar(sa.select(sa.func.count()).select_from(ParameterChange)) == 1


def test_bad_events_are_422_naming_the_field(
    robot_client: TestClient, robot: Robot, db: Session
) -> None:
    row = make_session(db, robot=robot, status="running")
    cases: list[tuple[dict[str, Any], str]] = [
        ({"events": []}, "events"),
        ({"events": [{"type": "weather", "tick": 1, "time_s": 0.0}]}, "events.0"),
        ({"events": [_state("planned", 3)]}, "events.0.state.status"),
        ({"events": [_safety("Bad Kind!", 3)]}, "events.0.safety.kind"),
        ({"events": [{**_state("paused", 3), "tick": -1}]}, "events.0.state.tick"),
        ({"events": [{"type": "parameters", "tick": 1, "time_s": 0.0,
                      "before": {}, "after": {"f_i_n": -4}}]},
         "events.0.parameters.after.f_i_n"),
    ]  # fmt: skip
    for body, field in cases:
        response = robot_client.post(_events_url(row.id), json=body)
        assert response.status_code == 422, (field, response.text)
        assert response.json()["detail"].startswith(field), (field, response.text)


def test_events_only_for_the_robots_own_sessions(
    robot_client: TestClient, therapist_client: UserClient, robot: Robot, db: Session
) -> None:
    theirs = make_session(db, robot=make_robot(db), status="running")
    assert _post(robot_client, theirs.id, _state("paused", 1)).status_code == 403
    mine = make_session(db, robot=robot, status="running")
    assert _post(therapist_client, mine.id, _state("paused", 1)).status_code == 403
    assert _session(db, mine.id).status == "running"
