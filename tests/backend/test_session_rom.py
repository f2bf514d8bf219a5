"""Planning against the patient's range of motion (backend/session_leg.py, the sessions route):
the leg model completed from the subject and the robot's seat, stored with the plan, and a path
or an approach whose hip or knee angles leave the limits refused with 422 naming the joint, the
angle and where on the path."""

from __future__ import annotations

from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session

from backend.models import Robot, TrainingSession
from backend.schemas.sessions import session_spec
from controller.device import load_default_device
from controller.leg import solve
from controller.session import LegSpec
from tests.backend.conftest import UserClient
from tests.backend.link_support import linked_robot
from tests.backend.test_session_approach import REST_MM, SESSIONS, form_defaults, report_pedal
from tests.factories import make_robot, make_subject

SEAT = load_default_device().seat


def plan(
    client: TestClient, therapist_client: UserClient, robot: Robot, robot_token: str,
    body: dict[str, Any], *, pedal: tuple[float, float, float] = REST_MM,
) -> Any:  # fmt: skip
    with linked_robot(client, robot_token) as controller:
        report_pedal(controller, pedal)
        return therapist_client.post(SESSIONS, json=body)


@pytest.mark.parametrize("mode", ["motomed", "cpm"])
def test_the_default_plan_of_a_default_subject_passes_and_stores_the_leg(  # noqa: PLR0917
    client: TestClient, therapist_client: UserClient, db: Session, robot: Robot,
    robot_token: str, mode: str,
) -> None:  # fmt: skip
    subject = make_subject(db)  # 1680 mm, thigh 430, calf 400 (Table 2's first subject's legs)
    response = plan(client, therapist_client, robot, robot_token,
                    form_defaults(subject.id, robot.id, mode))  # fmt: skip
    assert response.status_code == 201, response.text
    leg = response.json()["leg"]
    assert SEAT is not None
    assert leg["hip_source"] == "seat"
    assert leg["hip_mm"] == pytest.approx([SEAT.hip_y_mm, SEAT.surface_z_mm + 0.05 * 1680.0])
    assert leg["ankle_offset_mm"] == pytest.approx([0.0, 0.039 * 1680.0])
    assert (leg["thigh_mm"], leg["calf_mm"]) == (430.0, 400.0)
    assert leg["rom"] == {
        "hip_flexion_deg": 120.0, "hip_extension_deg": 30.0, "knee_flexion_deg": 135.0,
        "knee_extension_deg": 0.0, "margin_deg": 5.0,
    }  # fmt: skip
    # The controller's spec rebuilt from the row carries the same leg to the robot.
    row = db.get(TrainingSession, response.json()["id"])
    assert row is not None
    assert session_spec(row).leg == LegSpec.model_validate(leg)


def test_a_path_past_the_subjects_knee_limit_is_refused_naming_joint_angle_and_place(
    client: TestClient, therapist_client: UserClient, db: Session, robot: Robot, robot_token: str
) -> None:
    subject = make_subject(db, rom_knee_flexion_deg=100.0)
    response = plan(client, therapist_client, robot, robot_token,
                    form_defaults(subject.id, robot.id, "motomed"))  # fmt: skip
    assert response.status_code == 422, response.text
    detail = response.json()["detail"]
    assert detail.startswith("trajectory: knee flexion ")
    assert "° beyond the limit 100° at " in detail and "% of the path, pedal at (0.0, " in detail
    # The angle named is the leg model's at the point named.
    y, z = (float(c) for c in detail.split("pedal at (0.0, ")[1].split(") mm", 1)[0].split(", "))
    angle = float(detail.split("knee flexion ")[1].split("°", 1)[0])
    assert SEAT is not None
    hip = (SEAT.hip_y_mm, SEAT.surface_z_mm + 0.05 * 1680.0)
    leg = LegSpec(thigh_mm=430.0, calf_mm=400.0, hip_mm=hip, ankle_offset_mm=(0.0, 65.52))
    assert solve(y, z, leg.model())[1] == pytest.approx(angle, abs=0.05)
    assert response.json()["errors"][0]["loc"] == ["trajectory"]


def test_the_sessions_own_limits_and_a_measured_hip_are_used(
    client: TestClient, therapist_client: UserClient, db: Session, robot: Robot, robot_token: str
) -> None:
    subject = make_subject(db)
    tight = form_defaults(subject.id, robot.id, "cpm", leg={"rom": {"hip_flexion_deg": 60.0}})
    response = plan(client, therapist_client, robot, robot_token, tight)
    assert response.status_code == 422
    assert response.json()["detail"].startswith("trajectory: hip flexion ")
    assert "beyond the limit 60°" in response.json()["detail"]
    measured = form_defaults(subject.id, robot.id, "cpm", leg={"hip_mm": [-1000.0, 900.0]})
    response = plan(client, therapist_client, robot, robot_token, measured)
    assert response.status_code == 201, response.text
    assert response.json()["leg"]["hip_mm"] == [-1000.0, 900.0]
    assert response.json()["leg"]["hip_source"] == "measured"


def test_an_approach_past_the_limit_is_refused(
    client: TestClient, therapist_client: UserClient, db: Session, robot: Robot, robot_token: str
) -> None:
    subject = make_subject(db, rom_knee_flexion_deg=118.0)  # the circle itself stays below
    body = form_defaults(subject.id, robot.id, "motomed")
    assert plan(client, therapist_client, robot, robot_token, body).status_code == 201
    # The pedal parked up toward the seat: the knee is folded past 118° at the approach's start.
    response = plan(client, therapist_client, robot, robot_token, body, pedal=(0.0, -720.0, 640.0))
    assert response.status_code == 422, response.text
    detail = response.json()["detail"]
    assert detail.startswith("trajectory: knee flexion ")
    assert "beyond the limit 118° on the approach to the path's start, 0 mm of its " in detail


def test_without_a_robot_a_measured_hip_still_checks_the_path(
    therapist_client: UserClient, db: Session
) -> None:
    subject = make_subject(db, rom_knee_flexion_deg=90.0)
    body = {"subject_id": subject.id, "mode": "motomed", "duration_s": 600.0}
    response = therapist_client.post(SESSIONS, json=body)
    assert response.status_code == 201  # no robot, no seat, no hip: no leg model yet
    assert response.json()["leg"] is None
    response = therapist_client.post(SESSIONS, json={**body, "leg": {"hip_mm": [-1050, 934]}})
    assert response.status_code == 422
    assert response.json()["detail"].startswith("trajectory: knee flexion")


def test_a_subject_without_leg_measurements_is_planned_without_a_leg_model(
    client: TestClient, therapist_client: UserClient, db: Session, robot: Robot, robot_token: str
) -> None:
    subject = make_subject(db, height_mm=None, thigh_length_mm=None, calf_length_mm=None)
    body = form_defaults(subject.id, robot.id, "motomed")
    response = plan(client, therapist_client, robot, robot_token, body)
    assert response.status_code == 201 and response.json()["leg"] is None
    response = plan(client, therapist_client, robot, robot_token,
                    {**body, "leg": {"hip_mm": [-1050.0, 934.0]}})  # fmt: skip
    assert response.status_code == 422
    assert response.json()["detail"].startswith("leg.hip_mm: subject ")
    # Height alone estimates the segments (Winter's ratios).
    only_height = make_subject(db, height_mm=1700.0, thigh_length_mm=None, calf_length_mm=None)
    response = plan(client, therapist_client, robot, robot_token,
                    form_defaults(only_height.id, robot.id, "motomed"))  # fmt: skip
    assert response.status_code == 201, response.text
    assert response.json()["leg"]["thigh_mm"] == pytest.approx(416.5)


def test_subject_rom_limits_are_stored_and_an_empty_range_refuses_the_plan(
    client: TestClient, therapist_client: UserClient, db: Session, robot: Robot, robot_token: str
) -> None:
    subject = make_subject(db)
    url = f"/api/v1/subjects/{subject.id}"
    response = therapist_client.patch(url, json={"rom_knee_flexion_deg": 110.0})
    assert response.status_code == 200, response.text
    assert response.json()["rom_knee_flexion_deg"] == 110.0
    assert response.json()["rom_hip_flexion_deg"] is None
    response = therapist_client.patch(url, json={"rom_knee_flexion_deg": 170.0})
    assert response.status_code == 422 and "rom_knee_flexion_deg" in response.json()["detail"]
    therapist_client.patch(url, json={"rom_knee_flexion_deg": 10.0, "rom_knee_extension_deg": 20.0})
    response = plan(client, therapist_client, robot, robot_token,
                    form_defaults(subject.id, robot.id, "motomed"))  # fmt: skip
    assert response.status_code == 422
    assert response.json()["detail"].startswith("leg.rom: subject ")
    assert "knee_flexion_deg must be above knee_extension_deg" in response.json()["detail"]


def test_a_new_robot_places_a_seat_hip_on_its_own_seat(
    client: TestClient, therapist_client: UserClient, db: Session, robot: Robot, robot_token: str
) -> None:
    subject = make_subject(db)  # 1680 mm: the hip 84 mm above the seat
    created = plan(client, therapist_client, robot, robot_token,
                   form_defaults(subject.id, robot.id, "motomed")).json()  # fmt: skip
    assert created["leg"]["hip_source"] == "seat"
    document = load_default_device().to_dict()
    lower = make_robot(
        db, device={**document, "seat": {"hip_y_mm": -1000.0, "surface_z_mm": 800.0}}
    )
    url = f"{SESSIONS}/{created['id']}"
    moved = therapist_client.patch(url, json={"robot_id": lower.id})
    assert moved.status_code == 200, moved.text
    assert moved.json()["leg"]["hip_mm"] == pytest.approx([-1000.0, 884.0])
    assert moved.json()["leg"]["rom"] == created["leg"]["rom"]
    # A robot without a seat cannot place it: the hip must be measured.
    seatless = make_robot(db, device={k: v for k, v in document.items() if k != "seat"})
    refused = therapist_client.patch(url, json={"robot_id": seatless.id})
    assert refused.status_code == 422
    assert refused.json()["detail"].startswith("leg.hip_mm: the hip came from the previous robot's")
    # A measured hip stays what was measured, whatever the robot.
    body = form_defaults(subject.id, robot.id, "motomed", leg={"hip_mm": [-1040.0, 930.0]})
    measured = plan(client, therapist_client, robot, robot_token, body).json()
    moved = therapist_client.patch(f"{SESSIONS}/{measured['id']}", json={"robot_id": seatless.id})
    assert moved.status_code == 200, moved.text
    assert moved.json()["leg"]["hip_mm"] == [-1040.0, 930.0]
