"""Participation models: training requests, versions, predictions and recommendations."""

from __future__ import annotations

import datetime as dt
from typing import Any, Literal

from pydantic import Field

from backend.models import ParticipationScope, ParticipationStatus, SessionMode
from backend.schemas.common import RequestModel, ResponseModel


class ParticipationTrainIn(RequestModel):
    """Train a new version. ``include_synthetic``: learn from simulated sessions too."""

    include_synthetic: bool = Field(
        default=True, description="also learn from synthetic (virtual patient) sessions"
    )


class ParticipationModelPublic(ResponseModel):
    """One version: its state while training (``progress`` 0–1, ``message``), then the
    cross-validated evaluation of every candidate and the model chosen (lowest MAE)."""

    id: int
    scope: ParticipationScope
    subject_id: int | None
    version: int
    status: ParticipationStatus
    progress: float
    message: str
    include_synthetic: bool
    chosen_model: str | None
    n_sessions: int
    evaluation: dict[str, Any] | None
    created_at: dt.datetime
    updated_at: dt.datetime
    finished_at: dt.datetime | None


class ParticipationPredictionPublic(ResponseModel):
    """A completed session's predicted score beside the questionnaire's (None: not answered).
    ``in_training``: the session was among those the model learnt from (not a test of it)."""

    session_id: int
    subject_id: int
    mode: SessionMode
    started_at: dt.datetime | None
    predicted_score: float
    predicted_rounded: int
    actual_score: int | None
    in_training: bool


class ParticipationPublic(ResponseModel):
    """A scope's newest version (None: never trained) and its predictions."""

    scope: ParticipationScope
    subject_id: int | None
    model: ParticipationModelPublic | None
    predictions: list[ParticipationPredictionPublic]


class RecommendationPublic(ResponseModel):
    """Suggested FPVC parameters for the subject's next session — a suggestion for the
    therapist, not a command — with the predicted score and its uncertainty (sd, points)."""

    subject_id: int
    mode: SessionMode
    target: float
    params: dict[str, Any]
    predicted_score: float
    score_sd: float
    p_target: float
    current_predicted_score: float
    model: str
    model_version: int
    n_sessions: int
    searched: dict[str, list[float]]
    expected_features: dict[str, float]
    suggestion: Literal[True] = True
