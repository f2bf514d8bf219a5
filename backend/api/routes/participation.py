"""Participation models: train versions, read them with their predictions, recommendations.

- ``POST /subjects/{id}/participation`` (admin, therapist): train a new version of the
  subject's model in the background (202); ``GET`` it: status, progress, the evaluation of
  PSO-BP and every baseline, the model chosen, and the predicted against the answered score of
  every completed session (the paper's Fig. 11).
- ``POST`` / ``GET /participation/pooled``: the same for one model over every subject.
- ``GET /subjects/{id}/recommendation?mode=&target=``: FPVC parameters for the subject's next
  session aiming at a score (default 3, excitement), with the predicted score and its
  uncertainty — a suggestion, labelled as one.

Every read and training request is audited. The training jobs run in the router's
:class:`~backend.participation_service.ParticipationService` (started with the app).
"""

from __future__ import annotations

import logging
import math
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Annotated

import sqlalchemy as sa
from fastapi import APIRouter, Depends, FastAPI, Query, status
from fastapi.concurrency import run_in_threadpool
from starlette.requests import HTTPConnection

from backend.api.deps import ClinicalUser, ClockDep, CurrentUser, IdPath, SessionDep
from backend.audit import record_audit
from backend.errors import Conflict, NotFound
from backend.models import (
    ParticipationModel,
    ParticipationPrediction,
    Questionnaire,
    SessionMode,
    Subject,
    TrainingSession,
)
from backend.participation_service import (
    ParticipationService,
    TrainingError,
    latest_version,
    mark_stale,
    recommend_for_subject,
    start_training,
)
from backend.schemas.participation import (
    ParticipationModelPublic,
    ParticipationPredictionPublic,
    ParticipationPublic,
    ParticipationTrainIn,
    RecommendationPublic,
)

logger = logging.getLogger(__name__)


@asynccontextmanager
async def lifespan(app: FastAPI) -> AsyncIterator[None]:
    """Start the training service with the app; on shutdown, wait for a running job."""
    url = app.state.engine.url.render_as_string(hide_password=False)
    service = ParticipationService(url)
    app.state.participation = service
    try:
        yield
    finally:
        await run_in_threadpool(service.shutdown)


router = APIRouter(tags=["participation"], lifespan=lifespan)


def get_service(connection: HTTPConnection) -> ParticipationService:
    service: ParticipationService = connection.app.state.participation
    return service


ServiceDep = Annotated[ParticipationService, Depends(get_service)]


def _subject(db: SessionDep, subject_id: int) -> Subject:
    subject = db.get(Subject, subject_id)
    if subject is None:
        raise NotFound(f"no subject with id {subject_id}")
    return subject


def _predictions(db: SessionDep, model: ParticipationModel) -> list[ParticipationPredictionPublic]:
    rows = db.execute(
        sa.select(ParticipationPrediction, TrainingSession, Questionnaire.score)
        .join(TrainingSession, TrainingSession.id == ParticipationPrediction.session_id)
        .outerjoin(Questionnaire, Questionnaire.session_id == TrainingSession.id)
        .where(ParticipationPrediction.model_id == model.id)
        .order_by(TrainingSession.subject_id, TrainingSession.id)
    )
    out = []
    for prediction, session, score in rows:
        out.append(
            ParticipationPredictionPublic(
                session_id=session.id,
                subject_id=session.subject_id,
                mode=session.mode,
                started_at=session.started_at,
                predicted_score=prediction.predicted_score,
                predicted_rounded=math.floor(prediction.predicted_score + 0.5),
                actual_score=score,
                in_training=prediction.in_training,
            )
        )
    return out


def _view(db: SessionDep, clock: ClockDep, subject_id: int | None) -> ParticipationPublic:
    model = latest_version(db, subject_id)
    if model is not None:
        mark_stale(db, model, clock())
    return ParticipationPublic(
        scope="pooled" if subject_id is None else "subject",
        subject_id=subject_id,
        model=None if model is None else ParticipationModelPublic.model_validate(model),
        predictions=[] if model is None else _predictions(db, model),
    )


def _train(
    db: SessionDep,
    user: ClinicalUser,
    service: ServiceDep,
    subject: Subject | None,
    body: ParticipationTrainIn | None,
) -> ParticipationModelPublic:
    include = True if body is None else body.include_synthetic
    row = start_training(db, subject=subject, user=user, include_synthetic=include)
    record_audit(
        db,
        actor=user,
        action="participation.train",
        object_type="subject" if subject is not None else "participation",
        object_id=subject.id if subject is not None else "pooled",
        detail={"model_id": row.id, "version": row.version, "include_synthetic": include},
    )
    db.commit()
    service.submit(row.id)
    return ParticipationModelPublic.model_validate(row)


@router.post(
    "/subjects/{subject_id}/participation",
    response_model=ParticipationModelPublic,
    status_code=status.HTTP_202_ACCEPTED,
)
def train_subject_model(
    subject_id: IdPath,
    user: ClinicalUser,
    db: SessionDep,
    service: ServiceDep,
    body: ParticipationTrainIn | None = None,
) -> ParticipationModelPublic:
    """Train a new version of the subject's participation model in the background (admin,
    therapist); poll ``GET`` for its progress."""
    subject = _subject(db, subject_id)
    if subject.erased_at is not None:
        raise Conflict(f"subject {subject.code} has been erased")
    return _train(db, user, service, subject, body)


@router.get("/subjects/{subject_id}/participation", response_model=ParticipationPublic)
def read_subject_model(
    subject_id: IdPath, user: CurrentUser, db: SessionDep, clock: ClockDep
) -> ParticipationPublic:
    """The subject's newest version (None if never trained) and its predicted against actual
    scores of every completed session."""
    subject = _subject(db, subject_id)
    view = _view(db, clock, subject.id)
    record_audit(db, actor=user, action="participation.read", object_type="subject",
                 object_id=subject.id)  # fmt: skip
    db.commit()
    return view


@router.post(
    "/participation/pooled",
    response_model=ParticipationModelPublic,
    status_code=status.HTTP_202_ACCEPTED,
)
def train_pooled_model(
    user: ClinicalUser,
    db: SessionDep,
    service: ServiceDep,
    body: ParticipationTrainIn | None = None,
) -> ParticipationModelPublic:
    """Train a new version of the pooled model (every subject's sessions) in the background."""
    return _train(db, user, service, None, body)


@router.get("/participation/pooled", response_model=ParticipationPublic)
def read_pooled_model(user: CurrentUser, db: SessionDep, clock: ClockDep) -> ParticipationPublic:
    """The pooled model's newest version and its predictions."""
    view = _view(db, clock, None)
    record_audit(db, actor=user, action="participation.read", object_type="participation",
                 object_id="pooled")  # fmt: skip
    db.commit()
    return view


@router.get("/subjects/{subject_id}/recommendation", response_model=RecommendationPublic)
def read_recommendation(
    subject_id: IdPath,
    user: CurrentUser,
    db: SessionDep,
    mode: Annotated[SessionMode, Query(description="mode of the next session")],
    target: Annotated[
        float, Query(ge=1.0, le=5.0, description="score to aim at (3: excitement)")
    ] = 3.0,
) -> RecommendationPublic:
    """FPVC parameters for the subject's next session that the subject's chosen model expects
    to score closest to ``target``. 409 when no version is trained yet."""
    subject = _subject(db, subject_id)
    try:
        result, version = recommend_for_subject(db, subject, mode=mode, target=target)
    except TrainingError as exc:
        raise Conflict(str(exc)) from exc
    record_audit(
        db,
        actor=user,
        action="participation.recommend",
        object_type="subject",
        object_id=subject.id,
        detail={"mode": mode, "target": target, "model_id": version.id},
    )
    db.commit()
    return RecommendationPublic(
        subject_id=subject.id,
        mode=mode,
        target=result.target,
        params=result.params.model_dump(mode="json"),
        predicted_score=result.predicted_score,
        score_sd=result.score_sd,
        p_target=result.p_target,
        current_predicted_score=result.current_predicted_score,
        model=result.model,
        model_version=version.version,
        n_sessions=result.n_sessions,
        searched={k: list(v) for k, v in result.searched.items()},
        expected_features=dict(result.expected_features),
    )
