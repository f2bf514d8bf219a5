"""A segmented program through the backend: stored in the ``program`` column, shown as
``segments``, ``duration_target_s`` their total, rebuilt by ``session_spec``; bad segments are
422 naming the field (issue 13 part 2)."""

from __future__ import annotations

from typing import Any

from fastapi.testclient import TestClient
from sqlalchemy.orm import Session

from backend.models import Robot, TrainingSession
from backend.schemas.sessions import session_spec
from controller.device import load_default_device
from controller.link.messages import Start
from tests.backend.conftest import UserClient
from tests.backend.link_support import linked_robot
from tests.factories import make_robot, make_subject

SESSIONS = "/api/v1/sessions"
SEGMENTS: list[dict[str, Any]] = [
    {"training": "passive", "duration_s": 60.0, "speed_mm_s": 40.0, "label": "loosen up"},
    {"training": "active_assisted", "duration_s": 120.0, "min_speed_mm_s": 25.0},
    {"training": "active", "duration_s": 300.0, "direction": "cw", "params": {"f_i_n": 8.0}},
]


def _plan(subject_id: int, **overrides: Any) -> dict[str, Any]:
    body: dict[str, Any] = {"subject_id": subject_id, "mode": "motomed", "segments": SEGMENTS}
    body.update(overrides)
    return body


def test_a_segmented_plan_is_stored_shown_and_rebuilt(
    therapist_client: UserClient, db: Session
) -> None:
    subject = make_subject(db)
    response = therapist_client.post(
        SESSIONS, json=_plan(subject.id, safety={"spasm_response": "release"})
    )
    assert response.status_code == 201, response.text
    created = response.json()
    assert [s["training"] for s in created["segments"]] == [
        "passive", "active_assisted", "active",
    ]  # fmt: skip
    assert created["segments"][0]["label"] == "loosen up"
    assert created["segments"][2]["params"]["f_i_n"] == 8.0
    assert created["duration_target_s"] == 480.0 and created["cycle_target"] is None
    assert created["program"]["safety"]["spasm_response"] == "release"
    again = therapist_client.get(f"{SESSIONS}/{created['id']}").json()
    assert again["segments"] == created["segments"]

    db.expire_all()
    row = db.get(TrainingSession, created["id"])
    assert row is not None
    spec = session_spec(row)
    assert spec.duration_s is None
    assert spec.total_duration_s() == 480.0
    assert spec.segments[1].min_speed_mm_s == 25.0
    assert spec.segments[2].direction == "cw"
    assert spec.safety.spasm_response == "release"


def test_a_classic_plan_shows_no_segments(therapist_client: UserClient, db: Session) -> None:
    subject = make_subject(db)
    body = {"subject_id": subject.id, "mode": "motomed", "duration_s": 600.0}
    created = therapist_client.post(SESSIONS, json=body).json()
    assert created["segments"] == [] and created["duration_target_s"] == 600.0
    assert "segments" not in created["program"]


BAD: list[tuple[dict[str, Any], str]] = [
    ({"duration_s": 60.0}, "duration_s"),
    ({"cycle_target": 5}, "cycle_target"),
    ({"program": {"warmup_s": 10.0}}, "program.warmup_s"),
    ({"segments": [{"training": "active", "duration_s": "60"}]}, "segments.0.duration_s"),
    ({"segments": [{"training": "passive", "duration_s": 60.0, "min_speed_mm_s": 9.0}]},
     "min_speed_mm_s"),
    ({"mode": "cpm", "segments": [{"training": "active", "duration_s": 5.0, "direction": "cw"}]},
     "segments.0.direction"),
]  # fmt: skip


def test_bad_segments_are_422_naming_the_field(therapist_client: UserClient, db: Session) -> None:
    subject = make_subject(db)
    for overrides, field in BAD:
        response = therapist_client.post(SESSIONS, json=_plan(subject.id, **overrides))
        assert response.status_code == 422, (overrides, response.text)
        assert field in response.json()["detail"], (overrides, response.text)


def test_segment_speeds_beyond_the_robots_cap_are_422(
    therapist_client: UserClient, db: Session
) -> None:
    subject = make_subject(db)
    robot = make_robot(db)
    robot.device = load_default_device().to_dict()
    db.commit()
    fast = [SEGMENTS[0], {"training": "passive", "duration_s": 30.0, "speed_mm_s": 200.0}]
    response = therapist_client.post(
        SESSIONS, json=_plan(subject.id, robot_id=robot.id, segments=fast)
    )
    assert response.status_code == 422, response.text
    assert response.json()["detail"].startswith("segments.1.speed_mm_s:")


def test_a_segmented_session_starts_with_its_segments_on_the_robot(
    client: TestClient, therapist_client: UserClient, db: Session, robot: Robot, robot_token: str
) -> None:
    subject = make_subject(db)
    robot.device = load_default_device().to_dict()
    db.commit()
    planned = therapist_client.post(SESSIONS, json=_plan(subject.id, robot_id=robot.id))
    assert planned.status_code == 201, planned.text
    session_id = planned.json()["id"]
    with linked_robot(client, robot_token, serve=True) as controller:
        started = therapist_client.post(f"{SESSIONS}/{session_id}/start")
        assert started.status_code == 200, started.text
    (start,) = [m for m in controller.received if isinstance(m, Start)]
    assert start.spec.duration_s is None and start.spec.total_duration_s() == 480.0
    assert [s.training for s in start.spec.segments] == ["passive", "active_assisted", "active"]
    assert start.spec.segments[0].speed_mm_s == 40.0
