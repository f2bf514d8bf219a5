"""The Borg CR10 exertion and the 0-10 pain rating asked beside the five-feeling questionnaire:
validated, stored, exported in the JSON record and as LOINC-coded FHIR Observations."""

from __future__ import annotations

from typing import Any

import pytest
from fhir.resources.R4B.bundle import Bundle
from sqlalchemy.orm import Session

from backend.models import Questionnaire
from tests.backend.conftest import UserClient
from tests.factories import make_session


def _url(session_id: int) -> str:
    return f"/api/v1/sessions/{session_id}/questionnaire"


def test_stored_read_and_exported(therapist_client: UserClient, db: Session) -> None:
    row = make_session(db, therapist=therapist_client.user, status="completed")
    answer = {"feeling": "relaxation", "borg_cr10": 3.5, "pain_nrs": 2}
    stored = therapist_client.put(_url(row.id), json=answer)
    assert stored.status_code == 201, stored.text
    assert (stored.json()["borg_cr10"], stored.json()["pain_nrs"]) == (3.5, 2)
    db.expire_all()
    kept = db.query(Questionnaire).filter_by(session_id=row.id).one()
    assert (kept.borg_cr10, kept.pain_nrs) == (3.5, 2)
    record = therapist_client.get(f"/api/v1/sessions/{row.id}/export.json").json()
    assert record["questionnaire"]["borg_cr10"] == 3.5
    assert record["questionnaire"]["pain_nrs"] == 2

    bundle = therapist_client.get(f"/api/v1/sessions/{row.id}/fhir")
    assert bundle.status_code == 200
    Bundle.model_validate_json(bundle.text)  # valid FHIR R4B
    codes = {
        e["resource"]["code"]["coding"][0]["code"]: e["resource"]["valueQuantity"]["value"]
        for e in bundle.json()["entry"]
        if e["resource"]["resourceType"] == "Observation"
        and e["resource"]["code"]["coding"][0]["system"] == "http://loinc.org"
    }
    assert codes == {"82289-0": 3.5, "72514-3": 2.0}


def test_not_asked_stays_null_and_is_not_exported(
    therapist_client: UserClient, db: Session
) -> None:
    row = make_session(db, therapist=therapist_client.user, status="completed")
    stored = therapist_client.put(_url(row.id), json={"score": 2})
    assert (stored.json()["borg_cr10"], stored.json()["pain_nrs"]) == (None, None)
    entries: list[dict[str, Any]] = therapist_client.get(f"/api/v1/sessions/{row.id}/fhir").json()[
        "entry"
    ]
    assert not any("loinc" in str(e["resource"].get("code", "")) for e in entries)


@pytest.mark.parametrize(
    ("body", "field"),
    [({"borg_cr10": 10.5}, "borg_cr10"), ({"borg_cr10": -0.5}, "borg_cr10"),
     ({"borg_cr10": 2.3}, "borg_cr10"), ({"borg_cr10": "3"}, "borg_cr10"),
     ({"pain_nrs": 11}, "pain_nrs"), ({"pain_nrs": 2.5}, "pain_nrs"),
     ({"pain_nrs": True}, "pain_nrs")],
)  # fmt: skip
def test_out_of_scale_ratings_are_422_naming_the_field(
    therapist_client: UserClient, db: Session, body: dict[str, Any], field: str
) -> None:
    row = make_session(db, therapist=therapist_client.user, status="completed")
    response = therapist_client.put(_url(row.id), json={"score": 3, **body})
    assert response.status_code == 422, response.text
    assert field in response.text
