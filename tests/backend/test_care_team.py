"""Care teams: identity, free text, planning and running are for admins and the subject's care
team; other therapists get the pseudonymous record (like researchers); every refusal and every
look is audited; the team is managed by admins and its members."""

from __future__ import annotations

import datetime as dt
from collections.abc import Callable

import sqlalchemy as sa
from sqlalchemy.orm import Session

from backend.audit import verify_audit_chain
from backend.db import make_engine, make_session_factory, upgrade_database
from backend.models import AuditEvent, CareTeamMember, Questionnaire
from tests.backend.conftest import UserClient
from tests.factories import make_session, make_subject, make_user

SUBJECTS = "/api/v1/subjects"
IDENTITY = {"full_name": "Ada Lovelace", "contact": "ada@example.org"}


def _events(db: Session, action: str) -> list[AuditEvent]:
    db.expire_all()
    return list(
        db.scalars(sa.select(AuditEvent).where(AuditEvent.action == action).order_by(AuditEvent.id))
    )


def _team(db: Session, subject_id: int) -> set[int]:
    db.expire_all()
    rows = db.scalars(
        sa.select(CareTeamMember.user_id).where(CareTeamMember.subject_id == subject_id)
    )
    return set(rows)


def test_the_creator_joins_the_care_team_and_another_therapist_sees_the_pseudonym_only(
    user_client_factory: Callable[..., UserClient], db: Session
) -> None:
    creator, other = user_client_factory("therapist"), user_client_factory("therapist")
    body = {"code": "S-014", "notes": "lives with her daughter", "identity": IDENTITY}
    created = creator.post(SUBJECTS, json=body).json()
    assert created["access"] == "full" and created["notes"] == "lives with her daughter"
    assert _team(db, created["id"]) == {creator.user.id}
    subject_url = f"{SUBJECTS}/{created['id']}"

    seen = other.get(subject_url).json()
    assert seen["access"] == "pseudonymous" and seen["notes"] is None
    assert seen["code"] == "S-014" and seen["diagnosis"] is None
    [listed] = other.get(SUBJECTS).json()["items"]
    assert listed["access"] == "pseudonymous" and listed["notes"] is None
    assert creator.get(subject_url).json()["notes"] == "lives with her daughter"

    refused = other.get(f"{subject_url}/identity")
    assert refused.status_code == 403
    assert "not on the care team of subject S-014" in refused.json()["detail"]
    assert "Ada" not in refused.text
    assert other.put(f"{subject_url}/identity", json=IDENTITY).status_code == 403
    assert other.patch(subject_url, json={"notes": "x"}).status_code == 403
    assert creator.get(f"{subject_url}/identity").json()["full_name"] == "Ada Lovelace"

    denied = [e for e in _events(db, "subject.identity.read") if e.outcome == "denied"]
    assert [(e.actor_id, e.subject_id) for e in denied] == [(other.user.id, created["id"])]
    assert [e.outcome for e in _events(db, "subject.identity.update")] == ["denied"]
    assert [e.outcome for e in _events(db, "subject.update")] == ["denied"]
    looks = _events(db, "subject.read")
    assert [(e.actor_id, e.detail) for e in looks] == [
        (other.user.id, {"access": "pseudonymous"}),
        (creator.user.id, {"access": "full"}),
    ]


def test_an_off_team_therapist_cannot_plan_or_run_but_may_halt(
    user_client_factory: Callable[..., UserClient], db: Session
) -> None:
    member, outsider = user_client_factory("therapist"), user_client_factory("therapist")
    subject = make_subject(db, care_team=[member.user])
    session = make_session(db, subject=subject, therapist=member.user, status="running")
    plan = {"subject_id": subject.id, "mode": "motomed", "duration_s": 600}

    refused = outsider.post("/api/v1/sessions", json=plan)
    assert refused.status_code == 403 and "plan a session for" in refused.json()["detail"]
    assert member.post("/api/v1/sessions", json=plan).status_code == 201
    change = {"params": {"f_i_n": 12.0}}
    assert (
        outsider.post(f"/api/v1/sessions/{session.id}/parameters", json=change).status_code == 403
    )
    resume = outsider.post(f"/api/v1/sessions/{session.id}/resume")
    assert resume.status_code == 403 and "resume sessions of" in resume.json()["detail"]
    # Halting never waits for a permission: refused for the robot's state, not for the team.
    assert (
        outsider.patch(f"/api/v1/sessions/{session.id}", json={"status": "paused"}).status_code
        == 200
    )
    assert outsider.post(f"/api/v1/sessions/{session.id}/stop").status_code != 403
    assert (
        outsider.patch(f"/api/v1/sessions/{session.id}", json={"status": "running"}).status_code
        == 403
    )

    denied = {(e.action, e.object_type) for e in _events(db, "session.create")
              if e.outcome == "denied"}  # fmt: skip
    assert denied == {("session.create", "subject")}
    assert [e.outcome for e in _events(db, "session.parameters")] == ["denied"]
    assert "denied" in [e.outcome for e in _events(db, "session.resume")]


def test_free_text_of_questionnaires_and_exports_is_for_the_care_team(
    user_client_factory: Callable[..., UserClient], db: Session
) -> None:
    member, outsider = user_client_factory("therapist"), user_client_factory("therapist")
    subject = make_subject(db, care_team=[member.user], notes="prefers mornings")
    session = make_session(db, subject=subject, therapist=member.user, status="completed")
    db.add(Questionnaire(session_id=session.id, feeling="relaxation", score=2, comment="tired"))
    db.commit()
    url = f"/api/v1/sessions/{session.id}"

    assert member.get(f"{url}/questionnaire").json()["comment"] == "tired"
    assert outsider.get(f"{url}/questionnaire").json()["comment"] is None
    answer = {"feeling": "boredom", "score": 1}
    assert outsider.put(f"{url}/questionnaire", json=answer).status_code == 403
    inside = member.get(f"{url}/export.json").json()
    outside = outsider.get(f"{url}/export.json").json()
    assert inside["subject"]["notes"] == "prefers mornings"
    assert "notes" not in outside["subject"] and "comment" not in outside["questionnaire"]


def test_admins_and_members_manage_the_team_outsiders_cannot(
    user_client_factory: Callable[..., UserClient], admin_client: UserClient, db: Session
) -> None:
    member, newcomer = user_client_factory("therapist"), user_client_factory("therapist")
    researcher = make_user(db, role="researcher")
    subject = make_subject(db, care_team=[member.user])
    team_url = f"{SUBJECTS}/{subject.id}/care-team"

    seen = newcomer.get(team_url).json()
    assert seen["can_manage"] is False and seen["candidates"] == []
    assert [m["user_id"] for m in seen["members"]] == [member.user.id]
    assert newcomer.put(f"{team_url}/{newcomer.user.id}").status_code == 403
    assert _team(db, subject.id) == {member.user.id}

    managed = member.get(team_url).json()
    assert managed["can_manage"] is True
    assert newcomer.user.id in [c["user_id"] for c in managed["candidates"]]
    added = member.put(f"{team_url}/{newcomer.user.id}")
    assert added.status_code == 200
    [joined] = [m for m in added.json()["members"] if m["user_id"] == newcomer.user.id]
    assert joined["added_by"] == member.user.username
    assert newcomer.get(f"{SUBJECTS}/{subject.id}").json()["access"] == "full"

    refused = admin_client.put(f"{team_url}/{researcher.id}")
    assert refused.status_code == 409 and "not an active therapist" in refused.text
    assert admin_client.put(f"{team_url}/{2**31 - 1}").status_code == 404
    assert admin_client.delete(f"{team_url}/{member.user.id}").status_code == 200
    assert _team(db, subject.id) == {newcomer.user.id}
    assert member.get(f"{SUBJECTS}/{subject.id}").json()["access"] == "pseudonymous"
    assert admin_client.delete(f"{team_url}/{member.user.id}").status_code == 404

    changes = [(e.action, e.outcome, (e.detail or {}).get("user_id"))
               for e in _events(db, "care_team.add") + _events(db, "care_team.remove")]  # fmt: skip
    assert changes == [
        ("care_team.add", "denied", None),
        ("care_team.add", "ok", newcomer.user.id),
        ("care_team.remove", "ok", member.user.id),
    ]


def test_the_migration_gives_existing_subjects_the_therapists_who_treated_them(
    empty_db_url: str,
) -> None:
    """Rule for subjects from before care teams: whoever created the subject or planned one of
    its sessions, if an active therapist; others get an empty team (admins only). The existing
    audit rows are chained."""
    upgrade_database(empty_db_url, "0002")
    engine = make_engine(empty_db_url)
    now = dt.datetime.now(dt.UTC)
    users = sa.table("users", *(sa.column(c) for c in (
        "id", "username", "display_name", "password_hash", "role", "active", "failed_logins",
        "created_at")))  # fmt: skip
    try:
        with engine.begin() as connection:
            for uid, role, active in ((1, "therapist", True), (2, "therapist", True),
                                      (3, "therapist", False), (4, "admin", True),
                                      (5, "therapist", True)):  # fmt: skip
                connection.execute(users.insert().values(
                    id=uid, username=f"u{uid}", display_name="", password_hash="x", role=role,
                    active=active, failed_logins=0, created_at=now))  # fmt: skip
            subjects = sa.table("subjects", *(sa.column(c) for c in (
                "id", "code", "affected_side", "created_at", "updated_at")))  # fmt: skip
            for sid in (1, 2, 3):
                connection.execute(subjects.insert().values(
                    id=sid, code=f"S-{sid}", affected_side="none", created_at=now,
                    updated_at=now))  # fmt: skip
            sessions = sa.table("training_sessions", *(sa.column(c) for c in (
                "id", "subject_id", "therapist_id", "mode", "trajectory", "program",
                "params_at_start", "params_current", "status", "synthetic", "created_at",
                "n_samples")))  # fmt: skip
            for sid, subject_id, therapist_id in ((1, 1, 1), (2, 1, 3), (3, 2, 4)):
                connection.execute(sessions.insert().values(
                    id=sid, subject_id=subject_id, therapist_id=therapist_id, mode="motomed",
                    trajectory="{}", program="{}", params_at_start="{}", params_current="{}",
                    status="completed", synthetic=False, created_at=now, n_samples=0))  # fmt: skip
            events = sa.table("audit_events", *(sa.column(c) for c in (
                "id", "at", "actor_id", "actor", "action", "object_type", "object_id",
                "outcome")))  # fmt: skip
            for eid, actor_id, action, object_type, object_id in (
                (1, 2, "subject.create", "subject", "1"), (2, 5, "subject.read", "subject", "2"),
                (3, 1, "session.read", "session", "3"),
            ):  # fmt: skip
                connection.execute(events.insert().values(
                    id=eid, at=now, actor_id=actor_id, actor=f"u{actor_id}", action=action,
                    object_type=object_type, object_id=object_id, outcome="ok"))  # fmt: skip
        upgrade_database(empty_db_url)
        with make_session_factory(engine)() as db:
            teams = {(row.subject_id, row.user_id) for row in db.scalars(sa.select(CareTeamMember))}
            # 1: planned by 1, created by 2 (3 is inactive); 2: only an admin and a reader; 3: none
            assert teams == {(1, 1), (1, 2)}
            subject_ids = dict(db.execute(sa.select(AuditEvent.id, AuditEvent.subject_id)).all())
            assert subject_ids == {1: 1, 2: 2, 3: 2}
            result = verify_audit_chain(db)
            assert result.ok and result.n_rows == 3
    finally:
        engine.dispose()
