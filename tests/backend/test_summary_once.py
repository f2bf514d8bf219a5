"""A session's summary is written once (HTTP route and robot link alike), and its times are
named apart: wall time (pauses included) and active time (pauses excluded)."""

from __future__ import annotations

from typing import Any

import pytest
import sqlalchemy as sa
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session

from backend.models import AuditEvent, Robot, TrainingSession
from backend.session_summary import differing_fields, with_times
from controller.link.messages import Ack, Error
from tests.backend.link_support import linked_robot, summary, telemetry
from tests.factories import make_session

SUMMARY: dict[str, Any] = {
    "wall_s": 600.0, "active_s": 420.0, "cycles": 30, "distance_mm": 9000.0,
    "mean_speed_mm_s": 21.4, "rms_error_mm": 1.5, "mav_n": 20.0, "rms_n": 22.0, "var_n2": 484.0,
    "var_mean_removed_n2": 80.0, "zc": 4, "dropped_samples": 0,
}  # fmt: skip


def _url(session_id: int) -> str:
    return f"/api/v1/robot/sessions/{session_id}/summary"


def _summary_events(db: Session, session_id: int) -> list[tuple[str, dict[str, Any] | None]]:
    db.expire_all()
    rows = db.scalars(
        sa.select(AuditEvent)
        .where(AuditEvent.action == "session.summary", AuditEvent.object_id == str(session_id))
        .order_by(AuditEvent.id)
    ).all()
    return [(row.outcome, row.detail) for row in rows]


def test_times_are_named_apart_and_duration_s_stays_the_wall_time() -> None:
    assert with_times({"duration_s": 5.0}) == {"duration_s": 5.0, "wall_s": 5.0, "active_s": None}
    assert with_times({"wall_s": 5.0, "active_s": 3.0}) == {
        "duration_s": 5.0, "wall_s": 5.0, "active_s": 3.0
    }  # fmt: skip
    with pytest.raises(ValueError, match="must equal wall_s"):
        with_times({"duration_s": 5.0, "wall_s": 6.0})
    with pytest.raises(ValueError, match="active_s must not exceed wall_s"):
        with_times({"wall_s": 5.0, "active_s": 6.0})
    assert differing_fields({"a": 1.0, "b": 2}, {"a": 1.0, "b": 3, "c": None}) == ["b"]


def test_a_second_differing_summary_is_409_audited_and_changes_nothing(
    robot_client: TestClient, robot: Robot, db: Session
) -> None:
    row = make_session(db, robot=robot, status="completed")
    first = robot_client.post(_url(row.id), json=SUMMARY)
    assert first.status_code == 200, first.text
    # The controller resends until acknowledged: the same summary is accepted again.
    again = robot_client.post(_url(row.id), json=SUMMARY)
    assert again.status_code == 200 and again.json() == first.json()
    rewritten = robot_client.post(_url(row.id), json={**SUMMARY, "wall_s": 9000.0})
    assert rewritten.status_code == 409
    assert rewritten.json()["detail"] == (
        f"session {row.id} already has a summary, which is written once; "
        "this one differs in duration_s, wall_s"
    )
    db.expire_all()
    stored = db.get(TrainingSession, row.id)
    assert stored is not None and stored.summary is not None
    assert (stored.summary["wall_s"], stored.summary["duration_s"]) == (600.0, 600.0)
    assert stored.summary["active_s"] == 420.0
    outcomes = _summary_events(db, row.id)
    assert [outcome for outcome, _ in outcomes] == ["ok", "ok", "denied"]
    assert outcomes[-1][1] == {
        "reason": "summary already stored", "fields": ["duration_s", "wall_s"]
    }  # fmt: skip


def test_summary_times_are_validated_and_the_old_name_still_works(
    robot_client: TestClient, robot: Robot, db: Session
) -> None:
    row = make_session(db, robot=robot, status="completed")
    for body in (
        {**SUMMARY, "duration_s": 500.0},
        {**SUMMARY, "active_s": 601.0},
        {**SUMMARY, "wall_s": "600"},
    ):
        assert robot_client.post(_url(row.id), json=body).status_code == 422, body
    old = {key: value for key, value in SUMMARY.items() if key not in {"wall_s", "active_s"}}
    assert robot_client.post(_url(row.id), json={**old, "duration_s": 12.0}).status_code == 200
    db.expire_all()
    stored = db.get(TrainingSession, row.id)
    assert stored is not None and stored.summary is not None
    assert (stored.summary["duration_s"], stored.summary["wall_s"]) == (12.0, 12.0)
    assert stored.summary["active_s"] is None


def test_the_link_writes_a_summary_once_too(
    client: TestClient, db: Session, robot: Robot, robot_token: str
) -> None:
    session = make_session(db, robot=robot, status="running")
    with linked_robot(client, robot_token) as controller:
        controller.send(telemetry(session.id, 0, 0))
        assert isinstance(controller.receive(), Ack)
        report = summary(session.id, first_tick=0, last_tick=49, n_samples=50, chunks=1)
        for _ in range(2):
            controller.send(report)
            ack = controller.receive()
            assert isinstance(ack, Ack) and ack.stream == "summary", ack
        changed = report.model_copy(
            update={"summary": report.summary.model_copy(update={"mav_n": 99.0})}
        )
        controller.send(changed)
        refusal = controller.receive()
        assert isinstance(refusal, Error), refusal
        assert "already has a summary" in refusal.reason and "mav_n" in refusal.reason
    db.expire_all()
    stored = db.get(TrainingSession, session.id)
    assert stored is not None and stored.summary is not None
    assert stored.summary["mav_n"] == 20.0
    assert stored.summary["wall_s"] == stored.summary["duration_s"] == pytest.approx(0.1)
    assert [outcome for outcome, _ in _summary_events(db, session.id)] == ["ok", "ok", "denied"]
