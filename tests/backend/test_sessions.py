"""Sessions: planning (validated by the controller's SessionSpec and the robot's caps), the
filtered paginated list, reads, status transitions, live parameter changes, audit events."""

from __future__ import annotations

import datetime as dt
from typing import Any

import sqlalchemy as sa
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session

from backend.models import AuditEvent, ParameterChange, Robot, TrainingSession
from controller.device import load_default_device
from tests.backend.conftest import UserClient
from tests.factories import make_robot, make_session, make_subject

SESSIONS = "/api/v1/sessions"


def _plan(subject_id: int, **overrides: Any) -> dict[str, Any]:
    body: dict[str, Any] = {"subject_id": subject_id, "mode": "motomed", "duration_s": 600.0}
    body.update(overrides)
    return body


def _with_device(db: Session, robot: Robot) -> Robot:
    robot.device = load_default_device().to_dict()
    db.commit()
    return robot


def _audit_actions(db: Session, object_id: int) -> list[str]:
    db.expire_all()
    return list(
        db.scalars(
            sa.select(AuditEvent.action)
            .where(AuditEvent.object_type == "session", AuditEvent.object_id == str(object_id))
            .order_by(AuditEvent.id)
        )
    )


def test_therapist_plans_a_motomed_session(therapist_client: UserClient, db: Session) -> None:
    subject = make_subject(db)
    robot = _with_device(db, make_robot(db))
    body = _plan(
        subject.id,
        robot_id=robot.id,
        direction="cw",
        params={"f_i_n": 12.0},
        program={"warmup_s": 30.0},
        cycle_target=40,
    )
    response = therapist_client.post(SESSIONS, json=body)
    assert response.status_code == 201, response.text
    created = response.json()
    assert created["status"] == "planned"
    assert created["subject_code"] == subject.code
    assert created["robot_name"] == robot.name
    assert created["therapist_id"] == therapist_client.user.id
    assert created["direction"] == "cw"
    assert created["trajectory"] == {
        "kind": "circle",
        "center_mm": [0.0, -670.0, 470.0],
        "radius_mm": 100.0,
    }
    assert created["params_at_start"]["f_i_n"] == 12.0
    assert created["params_at_start"] == created["params_current"]
    assert created["program"]["warmup_s"] == 30.0
    assert created["program"]["safety"]["spasm_threshold_n"] == 120.0
    assert created["program"]["period_s"] == 0.002
    assert (created["duration_target_s"], created["cycle_target"]) == (600.0, 40)
    assert created["started_at"] is None and created["has_summary"] is False
    assert _audit_actions(db, created["id"]) == ["session.create"]


def test_cpm_session_stores_no_direction(therapist_client: UserClient, db: Session) -> None:
    subject = make_subject(db)
    response = therapist_client.post(SESSIONS, json=_plan(subject.id, mode="cpm"))
    assert response.status_code == 201, response.text
    assert response.json()["direction"] is None
    assert response.json()["trajectory"]["kind"] == "line"


BAD_PLANS: list[tuple[dict[str, Any], str]] = [
    ({"duration_s": None}, "duration_s"),
    ({"params": {"f_i_n": -1.0}}, "params.f_i_n"),
    ({"params": {"bogus": 1.0}}, "params.bogus"),
    ({"trajectory": {"kind": "line"}}, "trajectory.kind"),
    ({"trajectory": {"kind": "circle", "length_mm": 200.0}}, "length_mm"),
    ({"period_s": 0.003}, "period_s"),
    ({"session_id": "mine"}, "session_id"),
    ({"colour": "red"}, "colour"),
    ({"mode": "bicycle"}, "mode"),
    ({"subject_id": 0}, "subject_id"),
]


def test_bad_plan_is_422_naming_the_field(therapist_client: UserClient, db: Session) -> None:
    # One app for all cases: each case is one request, and an app per case costs ~0.3 s.
    subject = make_subject(db)
    for overrides, field in BAD_PLANS:
        response = therapist_client.post(SESSIONS, json={**_plan(subject.id), **overrides})
        assert response.status_code == 422, (overrides, response.text)
        assert field in response.json()["detail"], (overrides, response.text)
    db.expire_all()
    assert db.scalar(sa.select(sa.func.count()).select_from(TrainingSession)) == 0


def test_unknown_subject_or_robot_is_named(therapist_client: UserClient, db: Session) -> None:
    response = therapist_client.post(SESSIONS, json=_plan(999_999))
    assert response.status_code == 404
    assert response.json()["detail"].startswith("subject_id:")
    subject = make_subject(db)
    response = therapist_client.post(SESSIONS, json=_plan(subject.id, robot_id=999_999))
    assert response.status_code == 404
    assert response.json()["detail"].startswith("robot_id:")


def test_plan_beyond_the_robots_hard_cap_is_refused(
    therapist_client: UserClient, db: Session
) -> None:
    subject = make_subject(db)
    robot = _with_device(db, make_robot(db))
    body = _plan(subject.id, robot_id=robot.id, params={"v_max_mm_s": 200.0})
    response = therapist_client.post(SESSIONS, json=body)
    assert response.status_code == 422
    detail = response.json()["detail"]
    assert detail.startswith("params.v_max_mm_s:")
    assert "max_pedal_speed_mm_s = 160" in detail
    # The same plan on a robot that has not reported its device is only checked by the spec.
    unreported = make_robot(db)
    response = therapist_client.post(SESSIONS, json={**body, "robot_id": unreported.id})
    assert response.status_code == 201


def test_plan_outside_the_robots_reach_is_refused(
    therapist_client: UserClient, db: Session
) -> None:
    subject = make_subject(db)
    robot = _with_device(db, make_robot(db))
    far = {"kind": "circle", "center_mm": [0.0, -200.0, 1500.0], "radius_mm": 100.0}
    response = therapist_client.post(
        SESSIONS, json=_plan(subject.id, robot_id=robot.id, trajectory=far)
    )
    assert response.status_code == 422
    assert response.json()["detail"].startswith("trajectory:")


def test_erased_subject_takes_no_new_session(therapist_client: UserClient, db: Session) -> None:
    subject = make_subject(db, erased_at=dt.datetime.now(dt.UTC))
    response = therapist_client.post(SESSIONS, json=_plan(subject.id))
    assert response.status_code == 409


def test_researcher_reads_but_cannot_plan(researcher_client: UserClient, db: Session) -> None:
    subject = make_subject(db)
    assert researcher_client.post(SESSIONS, json=_plan(subject.id)).status_code == 403
    row = make_session(db, subject=subject)
    response = researcher_client.get(f"{SESSIONS}/{row.id}")
    assert response.status_code == 200
    assert response.json()["subject_code"] == subject.code
    assert "full_name" not in response.text


def test_unauthenticated_and_robot_tokens_are_refused(
    client: TestClient, robot_client: TestClient, db: Session
) -> None:
    assert client.get(SESSIONS).status_code == 401
    assert robot_client.get(SESSIONS).status_code == 403


def test_read_one_and_404(therapist_client: UserClient, db: Session) -> None:
    row = make_session(db)
    response = therapist_client.get(f"{SESSIONS}/{row.id}")
    assert response.status_code == 200
    assert response.json()["id"] == row.id
    assert "session.read" in _audit_actions(db, row.id)
    missing = therapist_client.get(f"{SESSIONS}/999999")
    assert missing.status_code == 404
    assert "999999" in missing.json()["detail"]
    assert therapist_client.get(f"{SESSIONS}/0").status_code == 422


def _at(days_ago: float) -> dt.datetime:
    return dt.datetime(2024, 6, 30, 12, 0, tzinfo=dt.UTC) - dt.timedelta(days=days_ago)


def test_list_filters_and_pagination(therapist_client: UserClient, db: Session) -> None:
    alice, bob = make_subject(db), make_subject(db)
    robot = make_robot(db)
    rows = [
        make_session(db, subject=alice, status="completed", started_at=_at(10), mode="motomed"),
        make_session(
            db,
            subject=alice,
            status="completed",
            started_at=_at(5),
            mode="cpm",
            direction=None,
            robot=robot,
        ),
        make_session(db, subject=bob, status="running", started_at=_at(1)),
        make_session(db, subject=bob, created_at=_at(0)),  # planned: dated by created_at
        make_session(db, subject=bob, status="aborted", started_at=_at(3), synthetic=True),
    ]
    ids = [row.id for row in rows]

    def listed(**params: Any) -> tuple[list[int], int]:
        response = therapist_client.get(SESSIONS, params=params)
        assert response.status_code == 200, response.text
        body = response.json()
        return [item["id"] for item in body["items"]], body["count"]

    assert listed() == ([ids[3], ids[2], ids[4], ids[1], ids[0]], 5)
    assert listed(subject_id=alice.id) == ([ids[1], ids[0]], 2)
    assert listed(mode="cpm") == ([ids[1]], 1)
    assert listed(status="completed") == ([ids[1], ids[0]], 2)
    assert listed(robot_id=robot.id) == ([ids[1]], 1)
    assert listed(synthetic="true") == ([ids[4]], 1)
    assert listed(**{"from": "2024-06-25"}) == ([ids[3], ids[2], ids[4], ids[1]], 4)
    assert listed(**{"to": "2024-06-25"}) == ([ids[1], ids[0]], 2)
    assert listed(**{"from": "2024-06-27T00:00:00Z", "to": "2024-06-29T23:00:00+00:00"}) == (
        [ids[2], ids[4]],
        2,
    )
    assert listed(limit=2) == ([ids[3], ids[2]], 5)
    assert listed(limit=2, offset=2) == ([ids[4], ids[1]], 5)
    assert listed(limit=2, offset=4) == ([ids[0]], 5)


def test_bad_list_query_names_the_field(therapist_client: UserClient) -> None:
    cases: list[tuple[dict[str, Any], str]] = [
        ({"limit": 10_000}, "limit"),
        ({"status": "sleeping"}, "status"),
        ({"from": "yesterday"}, "from"),
        ({"from": "2024-06-02", "to": "2024-06-01"}, "to"),
        ({"subject_id": -3}, "subject_id"),
    ]
    for params, field in cases:
        response = therapist_client.get(SESSIONS, params=params)
        assert response.status_code == 422, (params, response.text)
        assert field in response.json()["detail"], (params, response.text)


def test_status_transitions_set_times_and_refuse_the_rest(
    therapist_client: UserClient, db: Session
) -> None:
    row = make_session(db)
    url = f"{SESSIONS}/{row.id}"
    assert therapist_client.patch(url, json={"status": "paused"}).status_code == 409
    running = therapist_client.patch(url, json={"status": "running"})
    assert running.status_code == 200, running.text
    assert running.json()["started_at"] is not None
    started = running.json()["started_at"]
    assert therapist_client.patch(url, json={"status": "paused"}).json()["status"] == "paused"
    again = therapist_client.patch(url, json={"status": "running"}).json()
    assert again["started_at"] == started
    done = therapist_client.patch(url, json={"status": "completed", "reason": "target met"})
    assert done.json()["status"] == "completed"
    assert done.json()["ended_at"] is not None
    refused = therapist_client.patch(url, json={"status": "running"})
    assert refused.status_code == 409
    assert "completed" in refused.json()["detail"]
    actions = _audit_actions(db, row.id)
    assert actions.count("session.status") == 4
    assert therapist_client.patch(url, json={"status": "planned"}).status_code == 422


def test_robot_changes_only_while_planned(therapist_client: UserClient, db: Session) -> None:
    robot = make_robot(db)
    row = make_session(db)
    url = f"{SESSIONS}/{row.id}"
    assigned = therapist_client.patch(url, json={"robot_id": robot.id})
    assert assigned.status_code == 200
    assert assigned.json()["robot_id"] == robot.id
    assert therapist_client.patch(url, json={"robot_id": None}).json()["robot_id"] is None
    running = make_session(db, status="running")
    refused = therapist_client.patch(f"{SESSIONS}/{running.id}", json={"robot_id": robot.id})
    assert refused.status_code == 409
    assert refused.json()["detail"].startswith("robot_id:")


def test_researcher_cannot_change_status(researcher_client: UserClient, db: Session) -> None:
    row = make_session(db)
    response = researcher_client.patch(f"{SESSIONS}/{row.id}", json={"status": "running"})
    assert response.status_code == 403


def test_summary_before_and_after_it_arrived(therapist_client: UserClient, db: Session) -> None:
    row = make_session(db, status="completed")
    url = f"{SESSIONS}/{row.id}/summary"
    assert therapist_client.get(url).json()["summary"] is None
    row.summary = {"cycles": 40, "mav_n": 31.5}
    db.commit()
    body = therapist_client.get(url).json()
    assert body["summary"] == {"cycles": 40, "mav_n": 31.5}
    assert body["status"] == "completed"


def _change(client: TestClient, session_id: int, **body: Any) -> Any:
    return client.post(f"{SESSIONS}/{session_id}/parameters", json=body)


def test_parameter_change_is_recorded_with_before_after_and_author(
    therapist_client: UserClient, db: Session
) -> None:
    row = make_session(db, status="running", last_tick=12_345)
    response = _change(therapist_client, row.id, params={"f_i_n": 14.0, "k_n_per_s": 1.5})
    assert response.status_code == 201, response.text
    change = response.json()
    assert change["before"]["f_i_n"] == 10.0
    assert (change["after"]["f_i_n"], change["after"]["k_n_per_s"]) == (14.0, 1.5)
    assert change["after"]["v_lm_mm_s"] == 70.0
    assert change["source"] == "web"
    assert change["changed_by_id"] == therapist_client.user.id
    assert change["tick"] == 12_345
    assert change["time_s"] >= 0.0
    db.expire_all()
    stored = db.get(TrainingSession, row.id)
    assert stored is not None
    assert stored.params_current["f_i_n"] == 14.0
    assert stored.params_at_start["f_i_n"] == 10.0
    assert "session.parameters" in _audit_actions(db, row.id)
    listed = therapist_client.get(f"{SESSIONS}/{row.id}/parameter-changes").json()
    assert listed["count"] == 1
    assert listed["items"][0]["id"] == change["id"]


def test_parameter_change_of_a_planned_session_moves_its_start(
    therapist_client: UserClient, db: Session
) -> None:
    row = make_session(db)
    response = _change(therapist_client, row.id, preset="paper-literal", params={"f_i_n": 8.0})
    assert response.status_code == 201, response.text
    after = response.json()["after"]
    assert (after["k_l_mm_per_n_s"], after["v_lm_mm_s"], after["f_i_n"]) == (0.75, 7.0, 8.0)
    session = therapist_client.get(f"{SESSIONS}/{row.id}").json()
    assert session["params_at_start"] == session["params_current"] == after


def test_bad_parameter_change_is_422_naming_the_field(
    therapist_client: UserClient, db: Session
) -> None:
    row = make_session(db, status="running")
    cases: list[tuple[dict[str, Any], str]] = [
        ({"params": {"f_i_n": 500.0}}, "params.f_i_n"),
        ({"params": {"k_l_mm_per_n_s": "fast"}}, "params.k_l_mm_per_n_s"),
        ({"params": {"gain": 1.0}}, "params.gain"),
        ({"preset": "turbo"}, "preset"),
        ({"params": {}, "extra": 1}, "extra"),
    ]
    for body, field in cases:
        response = _change(therapist_client, row.id, **body)
        assert response.status_code == 422, (body, response.text)
        assert response.json()["detail"].startswith(field), (body, response.text)
    db.expire_all()
    assert db.scalar(sa.select(sa.func.count()).select_from(ParameterChange)) == 0
    assert db.get(TrainingSession, row.id).params_current["f_i_n"] == 10.0  # type: ignore[union-attr]


def test_parameter_change_beyond_the_robots_cap_and_after_the_end(
    therapist_client: UserClient, db: Session
) -> None:
    robot = _with_device(db, make_robot(db))
    row = make_session(db, status="running", robot=robot)
    response = _change(therapist_client, row.id, params={"v_max_mm_s": 250.0})
    assert response.status_code == 422
    assert response.json()["detail"].startswith("params.v_max_mm_s:")
    ended = make_session(db, status="completed")
    assert _change(therapist_client, ended.id, params={"f_i_n": 11.0}).status_code == 409


def test_token_changes_are_marked_api_and_researchers_cannot_change(
    admin_client: UserClient, researcher_client: UserClient, db: Session
) -> None:
    row = make_session(db, status="paused")
    created = admin_client.post("/api/v1/auth/tokens", json={"name": "script"})
    assert created.status_code == 201, created.text
    token = created.json()["token"]
    with TestClient(admin_client.app, headers={"Authorization": f"Bearer {token}"}) as script:
        response = _change(script, row.id, params={"f_i_n": 9.0})
    assert response.status_code == 201, response.text
    assert response.json()["source"] == "api"
    assert _change(researcher_client, row.id, params={"f_i_n": 9.5}).status_code == 403
