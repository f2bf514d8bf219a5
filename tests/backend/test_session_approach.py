"""The approach when a session is planned: from where the robot's latest status says the pedal
stands to the path's start, checked against the robot's reach and strokes, stored with the plan,
refused (422 naming ``trajectory``) when the start cannot be reached safely."""

from __future__ import annotations

import math
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session

from backend.models import Robot, TrainingSession
from controller.approach import start_point
from controller.kinematics import Vec3
from controller.link.messages import Status
from controller.session import SessionSpec
from controller.trajectory import DEFAULT_CIRCLE
from tests.backend.conftest import UserClient
from tests.backend.link_support import FakeController, linked_robot
from tests.factories import make_session, make_subject

SESSIONS = "/api/v1/sessions"
REST_MM: Vec3 = DEFAULT_CIRCLE.point_at(0.0)
"""Where ``helrr controller`` places the simulated pedal at start-up."""
LOW_LINE_START_MM: Vec3 = (0.0, -750.0, -390.0)
"""P₀ of a CPM line the robot can run whose straight way from the rest position leaves
actuator 1's stroke (tests/controller/test_approach.py)."""


def report_pedal(controller: FakeController, pedal: Vec3) -> None:
    controller.send(
        Status(
            state="ready", tick=0, time_s=0.0, pedal_mm=pedal, error_mm=0.0, speed_mm_s=0.0,
            mcf_n=0.0, cycles=0, overruns=0, dropped_samples=0,
        )
    )  # fmt: skip
    controller.sync()


def form_defaults(subject_id: int, robot_id: int, mode: str, **extra: Any) -> dict[str, Any]:
    """The plan page's defaults (SessionSetup.tsx): the spec's own and a 600-s active phase."""
    return {"subject_id": subject_id, "robot_id": robot_id, "mode": mode, "duration_s": 600.0,
            **extra}  # fmt: skip


@pytest.mark.parametrize("mode", ["motomed", "cpm"])
def test_a_default_plan_stores_its_approach_from_the_robots_rest(  # noqa: PLR0917 - fixtures
    client: TestClient,
    therapist_client: UserClient,
    db: Session,
    robot: Robot,
    robot_token: str,
    mode: str,
) -> None:
    subject = make_subject(db)
    with linked_robot(client, robot_token) as controller:
        report_pedal(controller, REST_MM)
        response = therapist_client.post(SESSIONS, json=form_defaults(subject.id, robot.id, mode))
    assert response.status_code == 201, response.text
    created = response.json()
    target = start_point(
        SessionSpec.model_validate({"session_id": "x", "mode": mode, "duration_s": 1.0})
        .trajectory.build()
    )
    approach = created["approach"]
    assert approach["from_mm"] == pytest.approx(REST_MM)
    assert approach["to_mm"] == pytest.approx(target)
    assert approach["length_mm"] == pytest.approx(math.dist(REST_MM, target))
    assert approach["speed_mm_s"] == 30.0
    length = approach["length_mm"]
    assert approach["duration_s"] == pytest.approx(length / 30.0 + 30.0 / 50.0)
    assert approach["planned_at"] is not None
    # Stored with the plan, read back the same, and the spec still rebuilds from the row.
    assert created["program"]["approach"] == approach
    assert created["program"]["approach_speed_mm_s"] == 30.0
    read = therapist_client.get(f"{SESSIONS}/{created['id']}").json()
    assert read["approach"] == approach
    row = db.get(TrainingSession, created["id"])
    assert row is not None and row.program["approach"] == approach


def test_a_start_the_pedal_cannot_reach_safely_is_refused_naming_the_trajectory(
    client: TestClient, therapist_client: UserClient, db: Session, robot: Robot, robot_token: str
) -> None:
    # A line 1.3 m below a seated patient's hip: no leg reaches it (the leg model refuses it,
    # tests/backend/test_session_rom.py); this test is about the robot's strokes, so its
    # subject has no leg measurements.
    subject = make_subject(db, height_mm=None, thigh_length_mm=None, calf_length_mm=None)
    body = form_defaults(
        subject.id, robot.id, "cpm", trajectory={"kind": "line", "start_mm": LOW_LINE_START_MM}
    )
    with linked_robot(client, robot_token) as controller:
        report_pedal(controller, REST_MM)
        response = therapist_client.post(SESSIONS, json=body)
        assert response.status_code == 422, response.text
        detail = response.json()["detail"]
        assert detail.startswith("trajectory: start cannot be reached: approach from")
        assert "leaves the actuators' strokes" in detail and "actuator 1 needs" in detail
        assert robot.name in detail
        # From a pedal nearer the line's start the same plan is accepted.
        report_pedal(controller, (0.0, -760.0, -300.0))
        response = therapist_client.post(SESSIONS, json=body)
        assert response.status_code == 201, response.text


def test_the_approach_speed_is_the_therapists_within_its_bound(
    client: TestClient, therapist_client: UserClient, db: Session, robot: Robot, robot_token: str
) -> None:
    subject = make_subject(db)
    with linked_robot(client, robot_token) as controller:
        report_pedal(controller, REST_MM)
        slow = form_defaults(subject.id, robot.id, "cpm", program={"approach_speed_mm_s": 15.0})
        response = therapist_client.post(SESSIONS, json=slow)
        assert response.status_code == 201, response.text
        assert response.json()["approach"]["speed_mm_s"] == 15.0
        fast = form_defaults(subject.id, robot.id, "cpm", program={"approach_speed_mm_s": 90.0})
        response = therapist_client.post(SESSIONS, json=fast)
        assert response.status_code == 422
        assert "approach_speed_mm_s" in response.json()["detail"]


def test_without_the_pedals_position_the_plan_has_no_approach_yet(
    therapist_client: UserClient, db: Session, robot: Robot
) -> None:
    # The robot is offline: the controller plans the approach when the session starts.
    subject = make_subject(db)
    response = therapist_client.post(SESSIONS, json=form_defaults(subject.id, robot.id, "cpm"))
    assert response.status_code == 201, response.text
    assert response.json()["approach"] is None
    assert "approach" not in response.json()["program"]


def test_start_checks_the_approach_from_where_the_pedal_stands_then(
    client: TestClient, therapist_client: UserClient, db: Session, robot: Robot, robot_token: str
) -> None:
    session = make_session(
        db, robot=robot, mode="cpm",
        trajectory={"kind": "line", "start_mm": list(LOW_LINE_START_MM), "inclination_deg": 10.0,
                    "length_mm": 250.0},
    )  # fmt: skip
    with linked_robot(client, robot_token) as controller:
        report_pedal(controller, REST_MM)
        controller.serve()  # answers commands from here on (it reads the socket itself)
        response = therapist_client.post(f"{SESSIONS}/{session.id}/start")
        assert response.status_code == 422, response.text
        assert response.json()["detail"].startswith("trajectory: start cannot be reached")
        assert not any(m.type == "start" for m in controller.received)


def test_a_new_robot_replans_the_approach_from_its_own_pedal(
    client: TestClient, therapist_client: UserClient, db: Session, robot: Robot, robot_token: str
) -> None:
    subject = make_subject(db)
    with linked_robot(client, robot_token) as controller:
        report_pedal(controller, REST_MM)
        created = therapist_client.post(
            SESSIONS, json=form_defaults(subject.id, robot.id, "motomed")
        ).json()
        assert created["approach"]["from_mm"] == pytest.approx(REST_MM)
        report_pedal(controller, (0.0, -700.0, 500.0))
        moved = therapist_client.patch(
            f"{SESSIONS}/{created['id']}", json={"robot_id": robot.id}
        )
    assert moved.status_code == 200, moved.text
    assert moved.json()["approach"]["from_mm"] == pytest.approx((0.0, -700.0, 500.0))
    unassigned = therapist_client.patch(f"{SESSIONS}/{created['id']}", json={"robot_id": None})
    assert unassigned.json()["approach"] is None
