"""The participation model in the backend: session records from the database.

:func:`session_records` turns stored sessions into ``participation.dataset.SessionRecord``:
the features of the summary the controller sent (Eq. 21 on the filtered MCF of the active
phase), the parameters the session started with, the mode, the subject's code, and the
questionnaire score if it was answered. Only completed sessions with features count: a faulted
or aborted session's features are those of a fragment. Nothing else of a questionnaire is
read (for synthetic sessions nothing of the virtual patient's reasoning is stored at all).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Any

import sqlalchemy as sa
from sqlalchemy.orm import Session

from backend.models import Questionnaire, SessionStatus, Subject, TrainingSession
from participation.dataset import SessionRecord

__all__ = ["session_records"]

logger = logging.getLogger(__name__)

_FEATURE_KEYS = ("mav_n", "rms_n", "var_n2", "zc")


def _record(row: TrainingSession, code: str, score: int | None) -> SessionRecord | None:
    summary: dict[str, Any] = row.summary or {}
    values = [summary.get(key) for key in _FEATURE_KEYS]
    if any(v is None for v in values) or not all(
        isinstance(v, int | float) and v > 0 for v in values[:3]
    ):
        return None
    params = row.params_at_start
    try:
        return SessionRecord(
            session_id=row.id,
            subject=code,
            mode=row.mode,
            mav_n=float(summary["mav_n"]),
            rms_n=float(summary["rms_n"]),
            var_n2=float(summary["var_n2"]),
            zc=int(summary["zc"]),
            k_l_mm_per_n_s=float(params["k_l_mm_per_n_s"]),
            f_i_n=float(params["f_i_n"]),
            v_lm_mm_s=float(params["v_lm_mm_s"]),
            score=score,
            active_s=summary.get("active_s", summary.get("duration_s")),
        )
    except (KeyError, TypeError, ValueError) as exc:
        logger.warning("session %s: unusable summary or parameters (%s): skipped", row.id, exc)
        return None


def session_records(
    db: Session,
    *,
    subject_ids: Sequence[int] | None = None,
    synthetic: bool | None = None,
    statuses: Sequence[SessionStatus] = ("completed",),
) -> list[SessionRecord]:
    """Records of the stored sessions with features, answered or not, by subject then id.

    Args:
        db: the database session.
        subject_ids: only these subjects (None: all).
        synthetic: only synthetic (True) or only real (False) sessions; None: both.
        statuses: session statuses that count (default: completed only).
    """
    query = (
        sa.select(TrainingSession, Subject.code, Questionnaire.score)
        .join(Subject, Subject.id == TrainingSession.subject_id)
        .outerjoin(Questionnaire, Questionnaire.session_id == TrainingSession.id)
        .where(TrainingSession.status.in_(list(statuses)), TrainingSession.summary.is_not(None))
        .order_by(TrainingSession.subject_id, TrainingSession.id)
    )
    if subject_ids is not None:
        query = query.where(TrainingSession.subject_id.in_(list(subject_ids)))
    if synthetic is not None:
        query = query.where(TrainingSession.synthetic.is_(synthetic))
    records = []
    for row, code, score in db.execute(query):
        record = _record(row, code, score)
        if record is not None:
            records.append(record)
    return records
