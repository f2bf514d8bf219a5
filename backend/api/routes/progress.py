"""``GET /subjects/{id}/progress``: the subject's ended sessions summarised per ISO week in
clinical terms, with the weekly figures drawn from the sessions that trained and the others
listed with the reason (``backend.progress``).

Who may read it: every signed-in role, as the subject's sessions (pseudonymous: figures and
the questionnaire's numbers, never a comment). Audited ``subject.progress.read``.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from backend.api.deps import CurrentUser, IdPath, QueryTime, SessionDep, query_time_bound
from backend.api.routes.subjects import get_subject
from backend.audit import record_audit
from backend.errors import InvalidInput
from backend.progress import subject_progress
from backend.schemas.progress import ProgressPublic

router = APIRouter(prefix="/subjects", tags=["subjects"])


@router.get("/{subject_id}/progress", response_model=ProgressPublic)
def read_progress(
    *,
    subject_id: IdPath,
    user: CurrentUser,
    db: SessionDep,
    date_from: Annotated[
        QueryTime | None,
        Query(
            alias="from",
            description="sessions started at or after; a date means its start, a time "
            "without zone is UTC",
        ),
    ] = None,
    date_to: Annotated[
        QueryTime | None,
        Query(alias="to", description="sessions started before; a date includes that whole day"),
    ] = None,
) -> ProgressPublic:
    """Weekly active minutes, cycles, mean power and work, range of motion reached, ratings,
    MCF features, cadence and tracking error of the sessions that trained."""
    subject = get_subject(db=db, subject_id=subject_id)
    start = None if date_from is None else query_time_bound(date_from, end=False)
    stop = None if date_to is None else query_time_bound(date_to, end=True)
    if start is not None and stop is not None and stop <= start:
        raise InvalidInput("to", "must be after from")
    record_audit(
        db,
        actor=user,
        action="subject.progress.read",
        object_type="subject",
        object_id=subject.id,
        detail={"from": None if start is None else start.isoformat(),
                "to": None if stop is None else stop.isoformat()},
    )  # fmt: skip
    db.commit()
    return subject_progress(db, subject, start=start, stop=stop)
