from __future__ import annotations

import datetime as dt

import pytest
import sqlalchemy as sa
from sqlalchemy.orm import Session

from backend.models import AuditEvent, Subject, SubjectIdentity, TrainingSession
from tests.backend.conftest import UserClient
from tests.factories import make_session, make_subject

SUBJECTS = "/api/v1/subjects"
IDENTITY = {"full_name": "Ada Lovelace", "date_of_birth": "1958-12-10", "contact": "+44 20 1234"}
IDENTITY_ROW = {**IDENTITY, "date_of_birth": dt.date(1958, 12, 10)}


def _audit(db: Session, action: str, subject_id: int | None = None) -> list[AuditEvent]:
    db.expire_all()
    query = sa.select(AuditEvent).where(AuditEvent.action == action)
    if subject_id is not None:
        query = query.where(AuditEvent.object_id == str(subject_id))
    return list(db.scalars(query.order_by(AuditEvent.id)))


def test_therapist_creates_a_subject_with_identity_kept_apart(
    therapist_client: UserClient, db: Session
) -> None:
    body = {
        "code": "P-001",
        "sex": "male",
        "birth_year": 1950,
        "height_mm": 1750,
        "affected_side": "right",
        "diagnosis": "stroke",
        "identity": IDENTITY,
    }
    response = therapist_client.post(SUBJECTS, json=body)
    assert response.status_code == 201, response.text
    created = response.json()
    assert created["code"] == "P-001" and created["affected_side"] == "right"
    assert "Ada" not in response.text and "identity" not in created
    identity = db.get(SubjectIdentity, created["id"])
    assert identity is not None and identity.full_name == "Ada Lovelace"
    [event] = _audit(db, "subject.create", created["id"])
    assert event.actor_id == therapist_client.user.id
    assert event.detail == {"identity": True, "care_team": [therapist_client.user.id]}
    assert "Ada" not in str(event.detail)


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"code": "Ada Lovelace"}, "code"),
        ({"code": ""}, "code"),
        ({"code": "P-1", "height_mm": 12}, "height_mm"),
        ({"code": "P-1", "weight_kg": "heavy"}, "weight_kg"),
        ({"code": "P-1", "birth_year": 2999}, "birth_year"),
        ({"code": "P-1", "sex": "x"}, "sex"),
        ({"code": "P-1", "ssn": "123"}, "ssn"),
        ({"code": "P-1", "identity": {"full_name": ""}}, "identity.full_name"),
        (
            {"code": "P-1", "identity": {"full_name": "A", "date_of_birth": "2999-01-01"}},
            "identity.date_of_birth",
        ),
    ],
)
def test_bad_subject_input_names_the_field(
    therapist_client: UserClient, body: dict[str, object], field: str
) -> None:
    response = therapist_client.post(SUBJECTS, json=body)
    assert response.status_code == 422, response.text
    assert response.json()["detail"].startswith(f"{field}: ")


def test_codes_are_unique(therapist_client: UserClient, db: Session) -> None:
    make_subject(db, code="P-002")
    response = therapist_client.post(SUBJECTS, json={"code": "P-002"})
    assert response.status_code == 409 and "taken" in response.json()["detail"]


def test_a_researcher_reads_pseudonymous_data_only(
    researcher_client: UserClient, therapist_client: UserClient, db: Session
) -> None:
    subject = make_subject(
        db, code="P-003", notes="lives with daughter Jane", identity=IDENTITY_ROW
    )
    listed = researcher_client.get(SUBJECTS)
    read = researcher_client.get(f"{SUBJECTS}/{subject.id}")
    for response in (listed, read):
        assert response.status_code == 200
        for secret in ("Ada", "Lovelace", "1958-12-10", "+44", "Jane"):
            assert secret not in response.text
    assert read.json()["notes"] is None and read.json()["code"] == "P-003"
    assert therapist_client.get(f"{SUBJECTS}/{subject.id}").json()["notes"] == (
        "lives with daughter Jane"
    )
    response = researcher_client.get(f"{SUBJECTS}/{subject.id}/identity")
    assert response.status_code == 403
    assert "Ada" not in response.text
    denied = db.scalars(
        sa.select(AuditEvent).where(
            AuditEvent.outcome == "denied", AuditEvent.actor_id == researcher_client.user.id
        )
    ).all()
    assert len(denied) == 1 and denied[0].detail is not None
    assert denied[0].detail["path"] == f"/api/v1/subjects/{subject.id}/identity"


def test_a_researcher_cannot_change_subjects(researcher_client: UserClient, db: Session) -> None:
    subject = make_subject(db)
    for method, url, body in (
        ("POST", SUBJECTS, {"code": "R-1"}),
        ("PATCH", f"{SUBJECTS}/{subject.id}", {"notes": "x"}),
        ("PUT", f"{SUBJECTS}/{subject.id}/identity", {"full_name": "X"}),
        ("DELETE", f"{SUBJECTS}/{subject.id}", None),
    ):
        assert researcher_client.request(method, url, json=body).status_code == 403, method


def test_identity_read_and_write_by_clinical_staff_are_audited(
    therapist_client: UserClient, admin_client: UserClient, db: Session
) -> None:
    subject = make_subject(db)
    url = f"{SUBJECTS}/{subject.id}/identity"
    response = therapist_client.get(url)
    assert response.status_code == 404 and "no identifying details" in response.json()["detail"]
    response = therapist_client.put(url, json=IDENTITY)
    assert response.status_code == 200 and response.json()["full_name"] == "Ada Lovelace"
    response = admin_client.put(url, json={**IDENTITY, "contact": None})
    assert response.status_code == 200 and response.json()["contact"] is None
    assert admin_client.get(url).json() == {
        "subject_id": subject.id,
        "full_name": "Ada Lovelace",
        "date_of_birth": "1958-12-10",
        "contact": None,
    }
    writes = _audit(db, "subject.identity.update", subject.id)
    assert [e.detail for e in writes] == [
        {"fields": ["contact", "date_of_birth", "full_name"]},
        {"fields": ["contact"]},
    ]
    reads = _audit(db, "subject.identity.read", subject.id)
    assert [e.actor_id for e in reads] == [therapist_client.user.id, admin_client.user.id]
    assert all("Ada" not in str(e.detail) for e in writes + reads)


def test_update_changes_given_fields_and_audits_their_names(
    therapist_client: UserClient, db: Session
) -> None:
    subject = make_subject(db, code="P-004", notes="old note")
    url = f"{SUBJECTS}/{subject.id}"
    # A null code would clear nothing: 422 naming it, and nothing changes.
    refused = therapist_client.patch(url, json={"weight_kg": 70.5, "code": None})
    assert refused.status_code == 422 and refused.json()["errors"][0]["loc"] == ["body", "code"]
    response = therapist_client.patch(
        url, json={"weight_kg": 70.5, "notes": None, "affected_side": "both"}
    )
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["weight_kg"] == 70.5 and body["notes"] is None
    assert body["code"] == "P-004" and body["affected_side"] == "both"
    [event] = _audit(db, "subject.update", subject.id)
    assert event.detail == {"fields": ["affected_side", "notes", "weight_kg"]}
    assert therapist_client.patch(url, json={"height": 1}).status_code == 422
    other = make_subject(db, code="P-005")
    response = therapist_client.patch(f"{SUBJECTS}/{other.id}", json={"code": "P-004"})
    assert response.status_code == 409


def test_every_read_and_list_is_audited(researcher_client: UserClient, db: Session) -> None:
    first, second = make_subject(db, code="A-1"), make_subject(db, code="A-2")
    researcher_client.get(f"{SUBJECTS}/{first.id}")
    researcher_client.get(f"{SUBJECTS}/{second.id}")
    researcher_client.get(SUBJECTS, params={"search": "a-"})
    reads = _audit(db, "subject.read")
    assert [e.object_id for e in reads] == [str(first.id), str(second.id)]
    [listing] = _audit(db, "subject.list")
    assert listing.detail == {"ids": [first.id, second.id], "count": 2, "search": True, "full": []}
    assert listing.actor == researcher_client.user.username


def test_search_by_code_or_diagnosis_with_pagination(
    researcher_client: UserClient, db: Session
) -> None:
    make_subject(db, code="ST-01", diagnosis="Ischaemic stroke")
    make_subject(db, code="ST-02", diagnosis="haemorrhagic stroke")
    make_subject(db, code="SCI-01", diagnosis="spinal cord injury")
    make_subject(db, code="X_1", diagnosis="100% recovered")

    def codes(**params: object) -> list[str]:
        response = researcher_client.get(SUBJECTS, params=params)
        assert response.status_code == 200
        return [item["code"] for item in response.json()["items"]]

    assert codes(search="STROKE") == ["ST-01", "ST-02"]
    assert codes(search="sci") == ["SCI-01"]
    assert codes(search="st-") == ["ST-01", "ST-02"]
    assert codes(search="%") == ["X_1"]  # a literal percent sign, not a wildcard
    assert codes(search="_") == ["X_1"]
    assert codes(limit=2) == ["SCI-01", "ST-01"]
    assert codes(limit=2, offset=2) == ["ST-02", "X_1"]
    page = researcher_client.get(SUBJECTS, params={"limit": 1}).json()
    assert page["count"] == 4 and len(page["items"]) == 1
    response = researcher_client.get(SUBJECTS, params={"limit": 100_000})
    assert response.status_code == 422 and response.json()["detail"].startswith("limit")


def test_erasure_removes_identifying_details_and_keeps_sessions(
    admin_client: UserClient, therapist_client: UserClient, db: Session
) -> None:
    subject = make_subject(
        db, code="P-006", notes="daughter Jane", diagnosis="stroke", identity=IDENTITY_ROW
    )
    session = make_session(db, subject=subject, status="completed")
    url = f"{SUBJECTS}/{subject.id}"

    assert therapist_client.delete(url).status_code == 403
    response = admin_client.delete(url)
    assert response.status_code == 200, response.text
    erased = response.json()
    assert erased["code"].startswith("erased-") and erased["code"] != "P-006"
    assert erased["notes"] is None and erased["diagnosis"] is None
    assert erased["birth_year"] is None and erased["erased_at"] is not None
    assert erased["height_mm"] == subject.height_mm and erased["sex"] == subject.sex

    db.expire_all()
    assert db.get(SubjectIdentity, subject.id) is None
    kept = db.get(TrainingSession, session.id)
    assert kept is not None and kept.subject_id == subject.id
    stored = db.get(Subject, subject.id)
    assert stored is not None and stored.code == erased["code"]
    [event] = _audit(db, "subject.erase", subject.id)
    assert event.detail is not None and event.detail["identity_deleted"] is True
    assert "P-006" not in str(event.detail) and "Ada" not in str(event.detail)

    response = therapist_client.get(f"{url}/identity")
    assert response.status_code == 404 and "erased" in response.json()["detail"]
    assert therapist_client.patch(url, json={"notes": "x"}).status_code == 409
    assert therapist_client.put(f"{url}/identity", json=IDENTITY).status_code == 409
    assert therapist_client.get(SUBJECTS).json()["count"] == 0
    listed = therapist_client.get(SUBJECTS, params={"include_erased": True}).json()
    assert [item["id"] for item in listed["items"]] == [subject.id]
    # Erasing twice changes nothing more (the pseudonym stays).
    assert admin_client.delete(url).json()["code"] == erased["code"]
    assert len(_audit(db, "subject.erase", subject.id)) == 1


def test_missing_subject_is_404(therapist_client: UserClient) -> None:
    for method, path in (("GET", ""), ("PATCH", ""), ("GET", "/identity")):
        response = therapist_client.request(method, f"{SUBJECTS}/424242{path}", json={"notes": "x"})
        assert response.status_code == 404 and response.json() == {"detail": "no subject 424242"}
