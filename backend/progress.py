"""A subject's progress over weeks, in clinical terms, from its ended sessions (the service of
``GET /subjects/{id}/progress``; no HTTP here).

Where each figure comes from:

- active minutes, cycles, the MCF features (MAV, RMS, VAR, ZC), the tracking error: the
  controller's end-of-session summary, as stored;
- mechanical work and mean power, and the hip and knee angles reached: the session's
  telemetry, read once into a :class:`~backend.models.SessionDigest` (work and power by
  ``backend.session_summary.MechanicsTally``, the same tally as ``GET /sessions/{id}/mechanics``;
  the angles by ``backend.progress_rules.angles_deg`` with the leg model stored with the plan,
  over every sample but the approach's, as the report's gait curves take them). A digest is
  computed again only when more telemetry arrived since;
- the feeling score, the Borg CR10 exertion and the pain rating: the questionnaire.

Each session is classified by ``backend.progress_rules.trained_verdict``; the weekly figures
and the trend lines are drawn from the sessions that trained only, and the others are listed
with the reason.
"""

from __future__ import annotations

import datetime as dt
import math
from collections import defaultdict
from typing import Any, Final

import numpy as np
import sqlalchemy as sa
from pydantic import ValidationError
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from backend.models import Questionnaire, SessionDigest, Subject, TrainingSession
from backend.progress_rules import (
    MIN_TRAINED_ACTIVE_S,
    MIN_TRAINED_CYCLES,
    SessionFigures,
    angles_deg,
    combine,
    iso_week,
    trained_verdict,
)
from backend.schemas.progress import (
    ProgressFigures,
    ProgressPublic,
    SessionProgress,
    TrainedRule,
    WeekProgress,
)
from backend.session_summary import MechanicsTally
from backend.telemetry.reads import iter_samples
from controller.leg import LegModel
from controller.session import LegSpec

ENDED_STATUSES: Final = ("completed", "aborted", "fault")

APPROACH_PHASE: Final = 3
"""The telemetry ``phase`` code of the approach to the path's start (not training: left out of
the range reached, as in the report's gait curves)."""

DIGEST_COLUMNS: Final = (
    "tick", "t_s", "pedal_x_mm", "pedal_y_mm", "pedal_z_mm", "mcf_filtered_n", "phase",
)  # fmt: skip


def session_leg(row: TrainingSession) -> LegModel | None:
    """The leg model stored with the session's plan, or None (planned without one)."""
    stored = (row.program or {}).get("leg")
    if stored is None:
        return None
    try:
        return LegSpec.model_validate(stored).model()
    except ValidationError:
        return None  # a plan stored by an older version that no longer validates: no angles


def compute_digest(db: Session, row: TrainingSession) -> SessionDigest:
    """Read the session's telemetry once: work and power over the active phase, angles reached."""
    tally = MechanicsTally()
    leg = session_leg(row)
    hip: list[float] = []
    knee: list[float] = []
    n_samples = 0
    for block in iter_samples(db=db, session_id=row.id, columns=DIGEST_COLUMNS):
        tally.add(block)
        n_samples += len(block["tick"])
        if leg is None:
            continue
        y, z = np.asarray(block["pedal_y_mm"]), np.asarray(block["pedal_z_mm"])
        keep = (np.asarray(block["phase"]) != APPROACH_PHASE) & np.isfinite(y) & np.isfinite(z)
        if keep.any():
            hips, knees = angles_deg(y[keep], z[keep], leg)
            hip += [float(hips.min()), float(hips.max())]
            knee += [float(knees.min()), float(knees.max())]
    result = tally.result()
    return SessionDigest(
        session_id=row.id,
        n_samples=n_samples,
        work_j=float(result["work_j"] or 0.0),
        mean_power_w=result["mean_power_w"],
        mechanics_active_s=float(result["active_s"] or 0.0),
        hip_min_deg=min(hip) if hip else None,
        hip_max_deg=max(hip) if hip else None,
        knee_min_deg=min(knee) if knee else None,
        knee_max_deg=max(knee) if knee else None,
    )


def digests_of(db: Session, rows: list[TrainingSession]) -> dict[int, SessionDigest]:
    """The sessions' digests, computing (and committing) those missing or stale.

    Each new digest is committed on its own, so a request that stops half-way keeps what it
    computed; when another request stored the same digest first, its row is kept.
    """
    ids = [row.id for row in rows]
    stored = {
        digest.session_id: digest
        for digest in db.scalars(sa.select(SessionDigest).where(SessionDigest.session_id.in_(ids)))
    }
    for row in rows:
        digest = stored.get(row.id)
        if digest is not None and digest.n_samples == row.n_samples:
            continue
        fresh = compute_digest(db, row)
        if digest is None:
            db.add(fresh)
        else:
            for name in ("n_samples", "work_j", "mean_power_w", "mechanics_active_s",
                         "hip_min_deg", "hip_max_deg", "knee_min_deg", "knee_max_deg"):  # fmt: skip
                setattr(digest, name, getattr(fresh, name))
            digest.computed_at = dt.datetime.now(dt.UTC)
            fresh = digest
        try:
            db.commit()
        except IntegrityError:
            db.rollback()  # computed by a concurrent request meanwhile: the same figures
            fresh = db.get(SessionDigest, row.id) or fresh
        stored[row.id] = fresh
    return stored


def _number(summary: dict[str, Any], key: str) -> float | None:
    value = summary.get(key)
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value) if math.isfinite(value) else None


def _session_progress(
    row: TrainingSession, digest: SessionDigest | None, answer: Questionnaire | None
) -> tuple[SessionProgress, SessionFigures]:
    summary = row.summary or {}
    trained, reason = trained_verdict(row.status, row.summary)
    active_s = _number(summary, "active_s")
    cycles = _number(summary, "cycles")
    figures = SessionFigures(
        active_s=active_s,
        cycles=None if cycles is None else int(cycles),
        work_j=None if digest is None else digest.work_j,
        mechanics_active_s=None if digest is None else digest.mechanics_active_s,
        rms_error_mm=_number(summary, "rms_error_mm"),
        mav_n=_number(summary, "mav_n"),
        rms_n=_number(summary, "rms_n"),
        var_n2=_number(summary, "var_n2"),
        zc=_number(summary, "zc"),
        hip_min_deg=None if digest is None else digest.hip_min_deg,
        hip_max_deg=None if digest is None else digest.hip_max_deg,
        knee_min_deg=None if digest is None else digest.knee_min_deg,
        knee_max_deg=None if digest is None else digest.knee_max_deg,
        score=None if answer is None else float(answer.score),
        borg_cr10=None if answer is None else answer.borg_cr10,
        pain_nrs=None if answer is None else _float_or_none(answer.pain_nrs),
    )
    when = row.started_at or row.created_at
    week, _monday = iso_week(when.astimezone(dt.UTC).date())
    public = SessionProgress(
        session_id=row.id,
        started_at=when,
        week=week,
        mode=row.mode,
        status=row.status,
        synthetic=row.synthetic,
        trained=trained,
        reason=reason,
        wall_s=_number(summary, "wall_s") or _number(summary, "duration_s"),
        figures=ProgressFigures.model_validate(combine([figures])),
        feeling=None if answer is None else answer.feeling,
    )
    return public, figures


def _float_or_none(value: int | None) -> float | None:
    return None if value is None else float(value)


def subject_progress(
    db: Session, subject: Subject, *, start: dt.datetime | None, stop: dt.datetime | None
) -> ProgressPublic:
    """The subject's ended sessions started in [start, stop), by ISO week (UTC), with the
    weekly and whole-range figures of those that trained."""
    when = sa.func.coalesce(TrainingSession.started_at, TrainingSession.created_at)
    conditions = [
        TrainingSession.subject_id == subject.id,
        TrainingSession.status.in_(ENDED_STATUSES),
    ]
    if start is not None:
        conditions.append(when >= start)
    if stop is not None:
        conditions.append(when < stop)
    rows = list(
        db.scalars(sa.select(TrainingSession).where(*conditions).order_by(when, TrainingSession.id))
    )
    answers = {
        answer.session_id: answer
        for answer in db.scalars(
            sa.select(Questionnaire).where(Questionnaire.session_id.in_([r.id for r in rows]))
        )
    }
    digests = digests_of(db, rows)
    sessions: list[SessionProgress] = []
    by_week: dict[str, list[SessionFigures]] = defaultdict(list)
    untrained: dict[str, int] = defaultdict(int)
    mondays: dict[str, dt.date] = {}
    trained_figures: list[SessionFigures] = []
    for row in rows:
        public, figures = _session_progress(row, digests.get(row.id), answers.get(row.id))
        sessions.append(public)
        mondays[public.week] = iso_week(public.started_at.astimezone(dt.UTC).date())[1]
        if public.trained:
            by_week[public.week].append(figures)
            trained_figures.append(figures)
        else:
            untrained[public.week] += 1
    weeks = [
        WeekProgress(
            week=week,
            week_start=mondays[week],
            untrained_sessions=untrained.get(week, 0),
            figures=ProgressFigures.model_validate(combine(by_week.get(week, []))),
        )
        for week in sorted(mondays)
    ]
    return ProgressPublic(
        subject_id=subject.id,
        subject_code=subject.code,
        rule=TrainedRule(min_active_s=MIN_TRAINED_ACTIVE_S, min_cycles=MIN_TRAINED_CYCLES),
        weeks=weeks,
        total=ProgressFigures.model_validate(combine(trained_figures)),
        untrained_sessions=sum(untrained.values()),
        sessions=sessions,
    )
