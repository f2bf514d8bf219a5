"""FHIR R4 bundles, validated by the third-party ``fhir.resources`` models (R4B) and parsed back."""

from __future__ import annotations

import datetime as dt
import io
import json
import zipfile
from pathlib import Path
from typing import Any

import pytest
from fhir.resources.R4B.bundle import Bundle
from fhir.resources.R4B.questionnaire import Questionnaire as FhirQuestionnaire
from sqlalchemy.orm import Session

from backend.models import AuditEvent, Questionnaire
from helrr.cli import main
from tests.backend.conftest import UserClient
from tests.backend.test_cohort import cli_env  # noqa: F401 - the command's environment
from tests.factories import make_robot, make_session, make_subject

SUMMARY: dict[str, Any] = {
    "final_state": "stopped", "reason": "completed", "duration_s": 600.0, "cycles": 80,
    "distance_mm": 50000.0, "mean_speed_mm_s": 83.3, "rms_error_mm": 0.9, "mav_n": 24.0,
    "rms_n": 25.1, "var_n2": 630.0, "var_mean_removed_n2": 40.0, "zc": 160, "n_samples": 300000,
    "first_tick": 0, "last_tick": 299999, "telemetry_chunks": 3000, "events": 4,
    "dropped_samples": 0,
}  # fmt: skip


def _stored(db: Session) -> tuple[int, int]:
    robot = make_robot(db, name="helrr-1", device={"name": "helrr-sim", "version": 3},
                       software_version="0.1.0")  # fmt: skip
    identity = {"full_name": "Erika Mustermann", "date_of_birth": dt.date(1960, 5, 1)}
    subject = make_subject(db, code="S-014", identity=identity)
    start = dt.datetime(2026, 12, 1, 9, 0, tzinfo=dt.UTC)
    done = make_session(db, subject=subject, robot=robot, status="completed", summary=SUMMARY,
                        started_at=start, ended_at=start + dt.timedelta(minutes=11))  # fmt: skip
    db.add(Questionnaire(session_id=done.id, feeling="excitement", score=3,
                         comment="liked the faster pace"))  # fmt: skip
    make_session(db, subject=subject, robot=robot, status="planned")
    db.commit()
    return subject.id, done.id


def _resources(bundle: dict[str, Any]) -> dict[str, list[dict[str, Any]]]:
    out: dict[str, list[dict[str, Any]]] = {}
    for entry in bundle["entry"]:
        out.setdefault(entry["resource"]["resourceType"], []).append(entry["resource"])
    return out


def _validated(body: str) -> dict[str, Any]:
    parsed = Bundle.model_validate_json(body)  # every resource inside is validated too
    again = Bundle.model_validate_json(parsed.model_dump_json())  # our JSON round-trips
    assert again.model_dump() == parsed.model_dump()
    data: dict[str, Any] = json.loads(body)
    assert data["resourceType"] == "Bundle" and data["type"] == "collection"
    return data


def test_session_bundle_is_valid_fhir_with_every_result(
    therapist_client: UserClient, db: Session
) -> None:
    _, session_id = _stored(db)
    response = therapist_client.get(f"/api/v1/sessions/{session_id}/fhir")
    assert response.status_code == 200, response.text
    assert response.headers["content-type"].startswith("application/fhir+json")
    resources = _resources(_validated(response.text))
    assert sorted(resources) == ["Device", "Observation", "Patient", "Practitioner", "Procedure",
                                 "QuestionnaireResponse"]  # fmt: skip
    patient = resources["Patient"][0]
    assert patient["identifier"][0]["value"] == "S-014"
    assert patient["identifier"][0]["system"] == "urn:helrr-studio:local/subject-code"
    assert "name" not in patient and patient["birthDate"] == "1960"  # pseudonymous by default
    procedure = resources["Procedure"][0]
    assert procedure["status"] == "completed"
    assert procedure["performedPeriod"] == {"start": "2026-12-01T09:00:00+00:00",
                                            "end": "2026-12-01T09:11:00+00:00"}  # fmt: skip
    device_id = resources["Device"][0]["id"]
    assert procedure["focalDevice"][0]["manipulated"]["reference"] == f"Device/{device_id}"
    values = {
        o["code"]["coding"][0]["code"]: o.get("valueQuantity") for o in resources["Observation"]
    }
    assert values["cycles"]["value"] == 80 and values["cycles"]["code"] == "{cycle}"
    assert values["cadence"]["value"] == pytest.approx(8.0)
    assert values["cadence"]["code"] == "{cycle}/min"
    assert values["active-time"] == {
        "value": 600.0, "unit": "s", "system": "http://unitsofmeasure.org", "code": "s"
    }
    assert values["tracking-error-rms"]["code"] == "mm"
    assert "mean-power" not in values  # the summary has none: nothing is made up
    features = next(o for o in resources["Observation"] if "component" in o)
    units = {
        c["code"]["coding"][0]["code"]: c["valueQuantity"]["code"] for c in features["component"]
    }
    assert units == {"mcf-mav": "N", "mcf-rms": "N", "mcf-var": "N2", "mcf-zc": "{count}"}
    answer = resources["QuestionnaireResponse"][0]
    assert answer["item"][0]["answer"][0]["valueCoding"]["code"] == "3"
    assert answer["item"][1]["answer"][0]["valueString"] == "liked the faster pace"
    device = resources["Device"][0]
    assert {n["name"] for n in device["deviceName"]} == {"helrr-1", "helrr-sim"}
    assert {v["value"] for v in device["version"]} == {"3", "0.1.0"}


def test_identity_only_when_asked_by_a_clinical_role(
    therapist_client: UserClient, researcher_client: UserClient, db: Session
) -> None:
    subject_id, session_id = _stored(db)
    named = therapist_client.get(f"/api/v1/subjects/{subject_id}/fhir?identity=true")
    assert named.status_code == 200
    patient = _resources(_validated(named.text))["Patient"][0]
    assert patient["name"] == [{"text": "Erika Mustermann"}]
    assert patient["birthDate"] == "1960-05-01"
    refused = researcher_client.get(f"/api/v1/sessions/{session_id}/fhir?identity=true")
    assert refused.status_code == 403 and "identifying details" in refused.json()["detail"]
    plain = researcher_client.get(f"/api/v1/sessions/{session_id}/fhir")
    resources = _resources(_validated(plain.text))
    assert "name" not in resources["Patient"][0]
    assert len(resources["QuestionnaireResponse"][0]["item"]) == 1  # no free text
    actions = [(a.outcome, a.detail) for a in db.query(AuditEvent).order_by(AuditEvent.id)
               if a.action == "export.fhir"]  # fmt: skip
    assert actions == [
        ("ok", {"identity": True}),
        ("denied", {"reason": "not on the care team"}),
        ("ok", {"identity": False}),
    ]


def test_subject_bundle_holds_every_session_once(therapist_client: UserClient, db: Session) -> None:
    subject_id, _ = _stored(db)
    data = _validated(therapist_client.get(f"/api/v1/subjects/{subject_id}/fhir").text)
    resources = _resources(data)
    assert len(resources["Patient"]) == 1 and len(resources["Device"]) == 1
    assert [p["status"] for p in resources["Procedure"]] == ["completed", "preparation"]
    urls = [e["fullUrl"] for e in data["entry"]]
    assert len(urls) == len(set(urls))
    assert therapist_client.get("/api/v1/subjects/999999/fhir").status_code == 404


def test_the_questionnaire_is_served_and_valid(therapist_client: UserClient) -> None:
    response = therapist_client.get("/api/v1/fhir/Questionnaire/helrr-participation")
    assert response.status_code == 200
    questionnaire = FhirQuestionnaire.model_validate_json(response.text)
    options = questionnaire.item[0].answerOption
    assert [(o.valueCoding.code, o.valueCoding.display) for o in options] == [
        ("1", "boredom"), ("2", "relaxation"), ("3", "excitement"), ("4", "stress"),
        ("5", "frustration"),
    ]  # fmt: skip


def test_the_subject_zip_carries_the_fhir_bundle(
    therapist_client: UserClient, db: Session
) -> None:
    subject_id, _ = _stored(db)
    response = therapist_client.get(f"/api/v1/subjects/{subject_id}/export.zip")
    assert response.status_code == 200
    with zipfile.ZipFile(io.BytesIO(response.content)) as archive:
        body = archive.read("subject-S-014/fhir-bundle.json").decode()
    resources = _resources(_validated(body))
    assert len(resources["Procedure"]) == 2 and "name" not in resources["Patient"][0]


@pytest.mark.usefixtures("cli_env")
def test_cli_export_fhir(db: Session, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _stored(db)
    out = tmp_path / "out" / "s014.json"
    assert main(["export", "fhir", "--subject", "S-014", "--out", str(out), "--identity"]) == 0
    assert "wrote" in capsys.readouterr().out
    patient = _resources(_validated(out.read_text(encoding="utf-8")))["Patient"][0]
    assert patient["name"] == [{"text": "Erika Mustermann"}]
    assert main(["export", "fhir", "--subject", "NOPE", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--subject: no subject with code 'NOPE'" in err
    assert main(["export", "fhir", "--subject", "S-014", "--out", str(tmp_path)]) == 2
    assert "is a folder" in capsys.readouterr().err
