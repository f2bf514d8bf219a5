"""The participation model in the product: versions trained in the background, predictions for
every completed session, recommendations — through the API, on a real database."""

from __future__ import annotations

import datetime as dt
from collections.abc import Iterator

import pytest
import sqlalchemy as sa
from fastapi import FastAPI
from sqlalchemy.orm import Session

from backend.models import AuditEvent, ParticipationModel, Questionnaire, Subject
from backend.participation_service import (
    STALE_AFTER_S,
    ParticipationService,
    latest_version,
    start_training,
    train_version,
)
from backend.schemas.questionnaires import SCORE_FEELINGS
from controller.fpvc import FPVCParams
from participation.evaluate import MODEL_NAMES
from tests.backend.conftest import FakeClock, UserClient
from tests.factories import DEFAULT_TRAJECTORY, make_session, make_subject
from tests.participation.records import sweep_records


def _summary(mav_n: float, rms_n: float, var_n2: float, zc: int) -> dict[str, object]:
    return {"mav_n": mav_n, "rms_n": rms_n, "var_n2": var_n2, "zc": zc, "duration_s": 60.0}


def _store(db: Session, subject: Subject, *, preferred_n: float, seed: int, n: int = 30) -> None:
    """Completed sessions with the features, parameters and answers of the test rule."""
    for record in sweep_records(subject.code, preferred_n=preferred_n, seed=seed)[:n]:
        params = {"f_i_n": record.f_i_n, "k_l_mm_per_n_s": record.k_l_mm_per_n_s,
                  "v_lm_mm_s": record.v_lm_mm_s, "k_n_per_s": 1.0, "v_max_mm_s": 150.0}  # fmt: skip
        trajectory = (
            dict(DEFAULT_TRAJECTORY)
            if record.mode == "motomed"
            else {"kind": "line", "start_mm": [0.0, -810.0, 290.0], "inclination_deg": 10.0,
                  "length_mm": 250.0}
        )  # fmt: skip
        row = make_session(
            db,
            subject=subject,
            status="completed",
            mode=record.mode,
            direction="ccw" if record.mode == "motomed" else None,
            trajectory=trajectory,
            params_at_start=params,
            params_current=params,
            synthetic=True,
            summary=_summary(record.mav_n, record.rms_n, record.var_n2, record.zc),
        )
        assert record.score is not None
        db.add(Questionnaire(session_id=row.id, score=record.score,
                             feeling=SCORE_FEELINGS[record.score]))  # fmt: skip
    db.commit()


@pytest.fixture
def threaded(app: FastAPI, therapist_client: UserClient) -> Iterator[ParticipationService]:
    """The app's training service in a thread instead of a spawned process, with one
    cross-validation repeat instead of five (faster tests)."""
    process_service: ParticipationService = app.state.participation
    service = ParticipationService(
        process_service.database_url, use_process=False, repeats=1, nested_repeats=1
    )
    app.state.participation = service
    yield service
    service.shutdown()


def _train(client: UserClient, service: ParticipationService, subject_id: int) -> dict[str, object]:
    answer = client.post(f"/api/v1/subjects/{subject_id}/participation", json={})
    assert answer.status_code == 202, answer.text
    body = answer.json()
    assert body["status"] == "training" and body["message"] == "queued"
    service.wait(body["id"], timeout_s=120.0)
    return dict(body)


@pytest.mark.slow
def test_train_read_and_predict_every_completed_session(
    therapist_client: UserClient, threaded: ParticipationService, db: Session
) -> None:
    subject = make_subject(db)
    _store(db, subject, preferred_n=25.0, seed=1)
    summary = _summary(30.0, 30.5, 930.0, 15)
    unanswered = make_session(db, subject=subject, status="completed", summary=summary)
    make_session(db, subject=subject, status="fault", summary=_summary(5.0, 5.0, 25.0, 1))
    before = therapist_client.get(f"/api/v1/subjects/{subject.id}/participation").json()
    assert before["model"] is None and before["predictions"] == []

    first = _train(therapist_client, threaded, subject.id)
    assert first["version"] == 1
    view = therapist_client.get(f"/api/v1/subjects/{subject.id}/participation").json()
    model = view["model"]
    assert model["status"] == "ready", model["message"]
    assert model["progress"] == 1.0 and model["n_sessions"] == 30
    assert model["chosen_model"] in MODEL_NAMES
    assert model["message"].startswith(f"chose {model['chosen_model']}")
    rows = model["evaluation"]["rows"]
    assert [r["model"] for r in rows] == list(MODEL_NAMES)
    assert {r["subject"] for r in rows} == {subject.code}
    best = min(rows, key=lambda r: r["mae"]["value"])
    assert best["model"] == model["chosen_model"]
    # The error reported for the choice is the nested estimate, the optimistic one beside it.
    selection = model["evaluation"]["selection"]
    assert selection["chosen"] == model["chosen_model"]
    assert selection["non_nested"]["mae"] == best["mae"]
    assert sum(selection["choices"].values()) == 3 * selection["nested_repeats"]
    assert f"expected MAE {selection['nested']['mae']['value']:.2f}" in model["message"]
    # Every completed session is predicted, the unanswered one too; the faulted one is not.
    predictions = {p["session_id"]: p for p in view["predictions"]}
    assert len(predictions) == 31
    assert predictions[unanswered.id]["actual_score"] is None
    assert predictions[unanswered.id]["in_training"] is False
    answered = [p for p in predictions.values() if p["actual_score"] is not None]
    assert all(p["in_training"] for p in answered)
    assert all(1.0 <= p["predicted_score"] <= 5.0 for p in answered)
    # In-sample predictions of a model that learnt the rule: mostly the right category.
    hits = sum(p["predicted_rounded"] == p["actual_score"] for p in answered)
    assert hits >= 20

    second = _train(therapist_client, threaded, subject.id)
    assert second["version"] == 2
    db.expire_all()
    assert latest_version(db, subject.id, ready=True) is not None
    actions = db.scalars(sa.select(AuditEvent.action).where(
        AuditEvent.action.like("participation.%"))).all()  # fmt: skip
    assert sorted(actions) == ["participation.read"] * 2 + ["participation.train"] * 2


@pytest.mark.slow
def test_recommendation_after_training(
    therapist_client: UserClient, threaded: ParticipationService, db: Session
) -> None:
    subject = make_subject(db)
    _store(db, subject, preferred_n=34.0, seed=2)
    url = f"/api/v1/subjects/{subject.id}/recommendation"
    refused = therapist_client.get(url, params={"mode": "motomed"})
    assert refused.status_code == 409
    assert "no trained participation model" in refused.json()["detail"]
    _train(therapist_client, threaded, subject.id)
    answer = therapist_client.get(url, params={"mode": "cpm", "target": 3})
    assert answer.status_code == 200, answer.text
    body = answer.json()
    assert body["suggestion"] is True and body["mode"] == "cpm" and body["model_version"] == 1
    params = FPVCParams.model_validate(body["params"])
    assert 5.0 <= params.k_l_mm_per_n_s <= 10.0 and 2.0 <= params.f_i_n <= 18.0
    assert body["predicted_score"] == pytest.approx(3.0, abs=0.5)
    assert body["score_sd"] > 0.0 and body["n_sessions"] == 30
    bad = therapist_client.get(url, params={"mode": "walk"})
    assert bad.status_code == 422
    assert therapist_client.get(url, params={"mode": "cpm", "target": 6}).status_code == 422


def test_too_few_answers_fail_with_the_reason(
    therapist_client: UserClient, threaded: ParticipationService, db: Session
) -> None:
    subject = make_subject(db)
    _store(db, subject, preferred_n=25.0, seed=3, n=4)
    _train(therapist_client, threaded, subject.id)
    model = therapist_client.get(f"/api/v1/subjects/{subject.id}/participation").json()["model"]
    assert model["status"] == "failed"
    assert (
        "4 completed sessions with a questionnaire; training needs at least 6" in (model["message"])
    )


def test_pooled_model_over_every_subject(
    therapist_client: UserClient, threaded: ParticipationService, db: Session
) -> None:
    for i, preferred in enumerate((20.0, 30.0)):
        _store(db, make_subject(db), preferred_n=preferred, seed=10 + i, n=12)
    answer = therapist_client.post("/api/v1/participation/pooled")
    assert answer.status_code == 202
    threaded.wait(answer.json()["id"], timeout_s=120.0)
    view = therapist_client.get("/api/v1/participation/pooled").json()
    assert view["scope"] == "pooled" and view["subject_id"] is None
    assert view["model"]["status"] == "ready" and view["model"]["n_sessions"] == 24
    assert {r["subject"] for r in view["model"]["evaluation"]["rows"]} == {"pooled"}
    assert len(view["predictions"]) == 24
    assert len({p["subject_id"] for p in view["predictions"]}) == 2


def test_who_may_do_what(
    researcher_client: UserClient, therapist_client: UserClient, db: Session
) -> None:
    subject = make_subject(db)
    assert researcher_client.get(f"/api/v1/subjects/{subject.id}/participation").status_code == 200
    assert researcher_client.post(f"/api/v1/subjects/{subject.id}/participation").status_code == 403
    assert researcher_client.post("/api/v1/participation/pooled").status_code == 403
    assert therapist_client.get("/api/v1/subjects/999999/participation").status_code == 404
    subject.erased_at = dt.datetime.now(dt.UTC)
    db.commit()
    erased = therapist_client.post(f"/api/v1/subjects/{subject.id}/participation")
    assert erased.status_code == 409


def test_a_version_that_stopped_training_reads_as_failed(
    therapist_client: UserClient, db: Session, clock: FakeClock
) -> None:
    subject = make_subject(db)
    row = start_training(db, subject=subject, user=None)
    db.commit()
    url = f"/api/v1/subjects/{subject.id}/participation"
    assert therapist_client.get(url).json()["model"]["status"] == "training"
    clock.advance(STALE_AFTER_S + 60.0)
    model = therapist_client.get(url).json()["model"]
    assert model["status"] == "failed" and "interrupted" in model["message"]
    db.expire_all()
    assert db.get(ParticipationModel, row.id).status == "failed"  # type: ignore[union-attr]


@pytest.mark.slow
def test_training_runs_in_a_worker_process(
    therapist_client: UserClient, app: FastAPI, db: Session
) -> None:
    service: ParticipationService = app.state.participation
    assert service.use_process
    subject = make_subject(db)
    _store(db, subject, preferred_n=25.0, seed=4, n=12)
    body = _train(therapist_client, service, subject.id)
    db.expire_all()
    row = db.get(ParticipationModel, int(body["id"]))  # type: ignore[call-overload]
    assert row is not None and row.status == "ready", row.message if row else None


def test_train_version_direct_call_is_the_worker_job(db_url: str, db: Session) -> None:
    subject = make_subject(db)
    _store(db, subject, preferred_n=25.0, seed=5, n=12)
    row = start_training(db, subject=subject, user=None, include_synthetic=False)
    db.commit()
    train_version(db_url, row.id, repeats=1)
    db.expire_all()
    refreshed = db.get(ParticipationModel, row.id)
    assert refreshed is not None
    # The sessions are synthetic and this version excludes them: nothing to learn from.
    assert refreshed.status == "failed" and "0 completed sessions" in refreshed.message
