"""A subject's progress over weeks (``GET /subjects/{id}/progress``; ``backend.progress``)."""

from __future__ import annotations

import datetime as dt

from pydantic import Field

from backend.models import Feeling, SessionMode, SessionStatus
from backend.schemas.common import ResponseModel


class ProgressFigures(ResponseModel):
    """What a set of trained sessions adds up to (one session, a week, the whole range);
    null where no session of the set has the figure."""

    sessions: int = Field(description="sessions counted")
    active_min: float | None = Field(
        description="active minutes: running time of the active phase, pauses excluded, min"
    )
    cycles: int | None = Field(description="cycles completed")
    work_j: float | None = Field(description="mechanical work over the active phase, J")
    mean_power_w: float | None = Field(
        description="mean mechanical power (force × pedal speed): the work over the active "
        "time it was done in, W"
    )
    cadence_rpm: float | None = Field(
        description="cadence: cycles per minute of active phase, rpm (cycles/min)"
    )
    rms_error_mm: float | None = Field(
        description="tracking error: RMS distance from the path, mm (mean over the sessions)"
    )
    mav_n: float | None = Field(description="MCF mean absolute value (MAV), N (session mean)")
    rms_n: float | None = Field(description="MCF root mean square (RMS), N (session mean)")
    var_n2: float | None = Field(description="MCF variance (VAR), N² (session mean)")
    zc: float | None = Field(description="MCF zero crossings (ZC), count (session mean)")
    hip_min_deg: float | None = Field(
        description="least hip flexion reached, ° (negative: extension; null without a leg model)"
    )
    hip_max_deg: float | None = Field(description="most hip flexion reached, °")
    knee_min_deg: float | None = Field(description="least knee flexion reached, °")
    knee_max_deg: float | None = Field(description="most knee flexion reached, °")
    score: float | None = Field(description="questionnaire score, 1–5 (session mean)")
    borg_cr10: float | None = Field(description="exertion, Borg CR10 0–10 (session mean)")
    pain_nrs: float | None = Field(description="pain, 0–10 rating (session mean)")


class TrainedRule(ResponseModel):
    """Which sessions count as training (``backend.progress_rules.trained_verdict``)."""

    min_active_s: float = Field(description="active running time needed, s")
    min_cycles: int = Field(description="completed cycles needed")


class SessionProgress(ResponseModel):
    """One ended session, classified."""

    session_id: int
    started_at: dt.datetime = Field(description="when it started (planned, if it never did)")
    week: str = Field(description="its ISO 8601 week in UTC, e.g. 2026-W51")
    mode: SessionMode
    status: SessionStatus
    synthetic: bool
    trained: bool = Field(description="whether it counts in the weekly figures and trends")
    reason: str | None = Field(
        description="why it does not count, in plain words (null when it trained)"
    )
    wall_s: float | None = Field(description="start to close, pauses included, s")
    figures: ProgressFigures
    feeling: Feeling | None = Field(description="the questionnaire's feeling (null: unanswered)")


class WeekProgress(ResponseModel):
    """One ISO week's trained sessions."""

    week: str = Field(description="ISO 8601 week, e.g. 2026-W51")
    week_start: dt.date = Field(description="its Monday")
    untrained_sessions: int = Field(description="sessions of the week that did not train")
    figures: ProgressFigures


class ProgressPublic(ResponseModel):
    """The subject's ended sessions in the range, by week, oldest first."""

    subject_id: int
    subject_code: str
    rule: TrainedRule
    weeks: list[WeekProgress] = Field(description="the weeks with an ended session, oldest first")
    total: ProgressFigures = Field(description="every trained session of the range")
    untrained_sessions: int = Field(description="ended sessions of the range that did not train")
    sessions: list[SessionProgress] = Field(description="every ended session, oldest first")
