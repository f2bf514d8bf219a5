"""The post-session questionnaire: feeling ↔ score, when it may be answered, who may answer."""

from __future__ import annotations

import sqlalchemy as sa
from sqlalchemy.orm import Session

from backend.models import AuditEvent, Questionnaire
from tests.backend.conftest import UserClient
from tests.factories import make_session


def _url(session_id: int) -> str:
    return f"/api/v1/sessions/{session_id}/questionnaire"


def test_answer_read_and_replace(therapist_client: UserClient, db: Session) -> None:
    row = make_session(db, status="completed")
    assert therapist_client.get(_url(row.id)).status_code == 404
    first = therapist_client.put(_url(row.id), json={"feeling": "excitement", "comment": "fun"})
    assert first.status_code == 201, first.text
    assert (first.json()["feeling"], first.json()["score"]) == ("excitement", 3)
    assert first.json()["answered_by_id"] == therapist_client.user.id
    read = therapist_client.get(_url(row.id)).json()
    assert read == first.json()
    replaced = therapist_client.put(_url(row.id), json={"score": 4})
    assert replaced.status_code == 200
    assert (replaced.json()["feeling"], replaced.json()["score"]) == ("stress", 4)
    assert replaced.json()["comment"] is None
    db.expire_all()
    assert db.scalar(sa.select(sa.func.count()).select_from(Questionnaire)) == 1
    actions = db.scalars(
        sa.select(AuditEvent.action).where(AuditEvent.action.like("questionnaire.%"))
    ).all()
    assert sorted(actions) == sorted(
        ["questionnaire.read", "questionnaire.answer", "questionnaire.read",
         "questionnaire.replace"]
    )  # fmt: skip
    assert therapist_client.get(f"/api/v1/sessions/{row.id}").json()["has_questionnaire"]


def test_every_feeling_has_its_score(therapist_client: UserClient, db: Session) -> None:
    row = make_session(db, status="aborted")
    for score, feeling in enumerate(
        ["boredom", "relaxation", "excitement", "stress", "frustration"], start=1
    ):
        both = therapist_client.put(_url(row.id), json={"feeling": feeling, "score": score})
        assert both.status_code in (200, 201), both.text
        by_score = therapist_client.put(_url(row.id), json={"score": score}).json()
        assert by_score["feeling"] == feeling


def test_bad_answers_are_422_naming_the_field(therapist_client: UserClient, db: Session) -> None:
    row = make_session(db, status="completed")
    cases = [
        ({"feeling": "boredom", "score": 3}, "score", "does not match feeling 'boredom'"),
        ({}, "score", "give the feeling or the score"),
        ({"feeling": "joy"}, "feeling", "Input should be"),
        ({"score": 6}, "score", "less than or equal to 5"),
        ({"score": 0}, "score", "greater than or equal to 1"),
        ({"score": 2, "mood": "ok"}, "mood", "Extra inputs"),
        ({"score": 2, "comment": "x" * 2001}, "comment", "at most 2000"),
    ]
    for body, field, message in cases:
        response = therapist_client.put(_url(row.id), json=body)
        assert response.status_code == 422, (body, response.text)
        detail = response.json()["detail"]
        assert detail.startswith(f"{field}:"), (body, detail)
        assert message in detail, (body, detail)
    db.expire_all()
    assert db.scalar(sa.select(sa.func.count()).select_from(Questionnaire)) == 0


def test_only_completed_or_aborted_sessions_are_rated(
    therapist_client: UserClient, db: Session
) -> None:
    for status in ("planned", "running", "paused", "fault"):
        row = make_session(db, status=status)
        response = therapist_client.put(_url(row.id), json={"score": 2})
        assert response.status_code == 409, status
        assert status in response.json()["detail"]
    assert therapist_client.put(_url(999_999), json={"score": 2}).status_code == 404


def test_researchers_read_but_do_not_answer(
    researcher_client: UserClient, therapist_client: UserClient, db: Session
) -> None:
    row = make_session(db, status="completed")
    assert researcher_client.put(_url(row.id), json={"score": 1}).status_code == 403
    therapist_client.put(_url(row.id), json={"score": 1})
    assert researcher_client.get(_url(row.id)).json()["feeling"] == "boredom"
