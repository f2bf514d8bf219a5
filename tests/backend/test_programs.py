"""Program templates (``/programs``): validation naming the field, names unique per scope,
access by role and care team, the audit trail; the subject's spasm response reaching a plan;
"repeat the last session" (``/subjects/{id}/last-plan``)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import sqlalchemy as sa
from sqlalchemy.orm import Session

from backend.models import AuditEvent, ProgramTemplate
from tests.backend.conftest import UserClient
from tests.factories import make_session, make_subject

PROGRAMS = "/api/v1/programs"
SESSIONS = "/api/v1/sessions"

TWO_SEGMENTS: list[dict[str, Any]] = [
    {"training": "passive", "duration_s": 120.0, "speed_mm_s": 50.0, "label": "Loosen up"},
    {"training": "active_assisted", "duration_s": 300.0, "min_speed_mm_s": 25.0,
     "direction": "cw"},
]  # fmt: skip


def _template(**overrides: Any) -> dict[str, Any]:
    body: dict[str, Any] = {"name": "Stroke week 1", "mode": "motomed", "segments": TWO_SEGMENTS}
    body.update(overrides)
    return body


def _actions(db: Session, template_id: int) -> list[str]:
    db.expire_all()
    return list(
        db.scalars(
            sa.select(AuditEvent.action)
            .where(
                AuditEvent.object_type == "program_template",
                AuditEvent.object_id == str(template_id),
            )
            .order_by(AuditEvent.id)
        )
    )


def test_a_clinic_template_is_created_read_changed_and_deleted_with_an_audit_trail(
    therapist_client: UserClient, db: Session
) -> None:
    response = therapist_client.post(PROGRAMS, json=_template(notes="for the first week"))
    assert response.status_code == 201, response.text
    created = response.json()
    assert created["scope"] == "clinic" and created["subject_id"] is None
    assert [s["training"] for s in created["segments"]] == ["passive", "active_assisted"]
    assert created["segments"][1]["direction"] == "cw"
    assert created["total_duration_s"] == 420.0
    assert created["created_by_id"] == therapist_client.user.id
    template_id = created["id"]

    read = therapist_client.get(f"{PROGRAMS}/{template_id}").json()
    assert read["segments"] == created["segments"] and read["notes"] == "for the first week"

    changed = therapist_client.patch(
        f"{PROGRAMS}/{template_id}",
        json={"name": "Stroke week 2", "segments": TWO_SEGMENTS[:1], "notes": None},
    )
    assert changed.status_code == 200, changed.text
    assert changed.json()["name"] == "Stroke week 2"
    assert changed.json()["total_duration_s"] == 120.0 and changed.json()["notes"] is None

    assert therapist_client.delete(f"{PROGRAMS}/{template_id}").status_code == 204
    assert therapist_client.get(f"{PROGRAMS}/{template_id}").status_code == 404
    assert _actions(db, template_id) == ["program.create", "program.update", "program.delete"]
    db.expire_all()
    assert db.scalar(sa.select(sa.func.count()).select_from(ProgramTemplate)) == 0


BAD_TEMPLATES: list[tuple[dict[str, Any], str]] = [
    ({"segments": [TWO_SEGMENTS[0], {"training": "active", "duration_s": 0}]},
     "segments.1.duration_s"),
    ({"segments": [{"training": "active", "duration_s": 4 * 3600.0 + 1}]},
     "segments.0.duration_s"),
    ({"segments": [{"training": "sprint", "duration_s": 60.0}]}, "segments.0.training"),
    ({"segments": [{"training": "active", "duration_s": "60"}]}, "segments.0.duration_s"),
    ({"segments": [{"training": "active", "duration_s": 60.0, "speed_mm_s": 40.0}]},
     "segments.0"),
    ({"segments": [{"training": "passive", "duration_s": 60.0, "label": "x" * 61}]},
     "segments.0.label"),
    ({"segments": [{"training": "active", "duration_s": 60.0, "params": {"f_i_n": -1}}]},
     "segments.0.params.f_i_n"),
    ({"mode": "cpm", "segments": TWO_SEGMENTS}, "segments.1.direction"),
    ({"segments": []}, "segments"),
    ({"segments": [TWO_SEGMENTS[0]] * 51}, "segments"),
    ({"name": ""}, "name"),
    ({"name": "x" * 81}, "name"),
    ({"mode": "bicycle"}, "mode"),
    ({"subject_id": 0}, "subject_id"),
    ({"colour": "red"}, "colour"),
]  # fmt: skip


def test_a_bad_template_is_422_naming_the_field(therapist_client: UserClient, db: Session) -> None:
    for overrides, field in BAD_TEMPLATES:
        response = therapist_client.post(PROGRAMS, json=_template(**overrides))
        assert response.status_code == 422, (overrides, response.text)
        assert response.json()["detail"].startswith(field), (field, response.text)
    created = therapist_client.post(PROGRAMS, json=_template()).json()
    response = therapist_client.patch(f"{PROGRAMS}/{created['id']}", json={"mode": "cpm"})
    assert response.status_code == 422
    assert response.json()["detail"].startswith("segments.1.direction"), response.text
    response = therapist_client.patch(f"{PROGRAMS}/{created['id']}", json={})
    assert response.status_code == 422 and "nothing to change" in response.text
    db.expire_all()
    assert db.scalar(sa.select(sa.func.count()).select_from(ProgramTemplate)) == 1


def test_names_are_unique_per_scope(therapist_client: UserClient, db: Session) -> None:
    first, second = make_subject(db), make_subject(db)
    assert therapist_client.post(PROGRAMS, json=_template()).status_code == 201
    taken = therapist_client.post(PROGRAMS, json=_template())
    assert taken.status_code == 409 and taken.json()["detail"].startswith("name:")
    # The same name for a subject, and for another subject, is another scope.
    for subject in (first, second):
        response = therapist_client.post(PROGRAMS, json=_template(subject_id=subject.id))
        assert response.status_code == 201, response.text
    taken = therapist_client.post(PROGRAMS, json=_template(subject_id=first.id))
    assert taken.status_code == 409 and taken.json()["detail"].startswith("name:")
    other = therapist_client.post(PROGRAMS, json=_template(name="Other", subject_id=first.id))
    renamed = therapist_client.patch(
        f"{PROGRAMS}/{other.json()['id']}", json={"name": "Stroke week 1"}
    )
    assert renamed.status_code == 409 and renamed.json()["detail"].startswith("name:")


def test_list_by_subject_and_scope(therapist_client: UserClient, db: Session) -> None:
    first, second = make_subject(db), make_subject(db)
    for name, subject_id in (("B clinic", None), ("A first", first.id), ("C second", second.id)):
        response = therapist_client.post(PROGRAMS, json=_template(name=name, subject_id=subject_id))
        assert response.status_code == 201, response.text

    def names(**query: Any) -> list[str]:
        response = therapist_client.get(PROGRAMS, params=query)
        assert response.status_code == 200, response.text
        assert response.json()["count"] == len(response.json()["items"])
        return [item["name"] for item in response.json()["items"]]

    assert names() == ["B clinic", "A first", "C second"]  # the clinic's first
    assert names(subject_id=first.id) == ["B clinic", "A first"]
    assert names(scope="clinic") == ["B clinic"]
    assert names(scope="subject") == ["A first", "C second"]
    assert names(scope="subject", subject_id=second.id) == ["C second"]
    response = therapist_client.get(PROGRAMS, params={"scope": "ward"})
    assert response.status_code == 422 and response.json()["detail"].startswith("scope")


def test_a_subjects_templates_follow_its_care_team(
    user_client_factory: Callable[..., UserClient], db: Session
) -> None:
    member = user_client_factory("therapist")
    subject = make_subject(db, care_team=[member.user])
    outsider = user_client_factory("therapist")
    researcher = user_client_factory("researcher")
    body = _template(subject_id=subject.id, notes="knee pain after 10 min")
    created = member.post(PROGRAMS, json=body)
    assert created.status_code == 201, created.text
    template_id = created.json()["id"]

    refused = outsider.post(PROGRAMS, json={**body, "name": "Mine"})
    assert refused.status_code == 403 and "care team" in refused.json()["detail"]
    assert outsider.patch(f"{PROGRAMS}/{template_id}", json={"name": "X"}).status_code == 403
    assert outsider.delete(f"{PROGRAMS}/{template_id}").status_code == 403
    assert researcher.post(PROGRAMS, json=_template(name="R")).status_code == 403
    # Everyone reads it, as they read sessions; the free text only the care team.
    for client in (outsider, researcher):
        read = client.get(f"{PROGRAMS}/{template_id}")
        assert read.status_code == 200 and read.json()["notes"] is None
        [listed] = client.get(PROGRAMS, params={"subject_id": subject.id}).json()["items"]
        assert listed["notes"] is None
    assert member.get(f"{PROGRAMS}/{template_id}").json()["notes"] == "knee pain after 10 min"
    db.expire_all()
    denied = db.scalars(sa.select(AuditEvent.action).where(AuditEvent.outcome == "denied")).all()
    assert {"program.create", "program.update", "program.delete"} <= set(denied)
    missing = member.post(PROGRAMS, json=_template(subject_id=999_999))
    assert missing.status_code == 404 and missing.json()["detail"].startswith("subject_id:")


def test_a_subjects_spasm_response_reaches_a_plan_unless_the_plan_names_one(
    therapist_client: UserClient, db: Session
) -> None:
    created = therapist_client.post(
        "/api/v1/subjects", json={"code": "SP-1", "spasm_response": "release"}
    )
    assert created.status_code == 201 and created.json()["spasm_response"] == "release"
    subject_id = created.json()["id"]
    plan = {"subject_id": subject_id, "mode": "motomed", "duration_s": 600.0}
    stored = therapist_client.post(SESSIONS, json=plan).json()
    assert stored["program"]["safety"]["spasm_response"] == "release"
    own = therapist_client.post(SESSIONS, json={**plan, "safety": {"spasm_response": "hold"}})
    assert own.json()["program"]["safety"]["spasm_response"] == "hold"
    changed = therapist_client.patch(
        f"/api/v1/subjects/{subject_id}", json={"spasm_response": "reverse"}
    )
    assert changed.json()["spasm_response"] == "reverse"
    bad = therapist_client.patch(f"/api/v1/subjects/{subject_id}", json={"spasm_response": "x"})
    assert bad.status_code == 422 and bad.json()["detail"].startswith("spasm_response")


def test_repeat_the_last_session_gives_its_plan_with_the_current_parameters(
    therapist_client: UserClient, db: Session
) -> None:
    subject = make_subject(db)
    assert therapist_client.get(f"/api/v1/subjects/{subject.id}/last-plan").status_code == 404
    segments = [{"training": "passive", "duration_s": 60.0}, {"training": "active",
                "duration_s": 240.0, "label": "Work"}]  # fmt: skip
    first = therapist_client.post(
        SESSIONS, json={"subject_id": subject.id, "mode": "motomed", "duration_s": 300.0}
    )
    assert first.status_code == 201, first.text
    latest = therapist_client.post(
        SESSIONS,
        json={"subject_id": subject.id, "mode": "motomed", "direction": "cw",
              "program": {"warmup_s": 0.0, "cooldown_s": 0.0}, "segments": segments,
              "params": {"f_i_n": 12.0}},
    )  # fmt: skip
    assert latest.status_code == 201, latest.text
    session_id = latest.json()["id"]
    change = therapist_client.post(
        f"{SESSIONS}/{session_id}/parameters", json={"params": {"f_i_n": 14.0}}
    )
    assert change.status_code in (200, 201), change.text

    response = therapist_client.get(f"/api/v1/subjects/{subject.id}/last-plan")
    assert response.status_code == 200, response.text
    plan = response.json()
    assert plan["subject_id"] == subject.id and plan["direction"] == "cw"
    assert plan["params"]["f_i_n"] == 14.0
    assert [s["training"] for s in plan["segments"]] == ["passive", "active"]
    assert plan["segments"][1]["label"] == "Work" and plan["duration_s"] is None
    # The body plans again as it is.
    again = therapist_client.post(SESSIONS, json=plan)
    assert again.status_code == 201, again.text
    assert again.json()["duration_target_s"] == 300.0


def test_the_last_plan_of_a_classic_session_plans_again(
    therapist_client: UserClient, db: Session
) -> None:
    session = make_session(db, cycle_target=40)
    response = therapist_client.get(f"/api/v1/subjects/{session.subject_id}/last-plan")
    assert response.status_code == 200, response.text
    plan = response.json()
    assert plan["segments"] == [] and plan["duration_s"] == 600.0 and plan["cycle_target"] == 40
    assert plan["trajectory"] == {"kind": "circle", "center_mm": [0.0, -670.0, 470.0],
                                  "radius_mm": 100.0}  # fmt: skip
    again = therapist_client.post(SESSIONS, json=plan)
    assert again.status_code == 201, again.text
