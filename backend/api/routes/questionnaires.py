"""The post-session questionnaire: ``PUT``/``GET /sessions/{id}/questionnaire``.

One answer per session, given once the session has ended as completed or aborted (a session
that faulted is not rated: the fault, not the training, would be scored). Answering again
replaces the answer; the feeling and the score must agree (boredom 1, relaxation 2,
excitement 3, stress 4, frustration 5). Beside them, optional: the Borg CR10 exertion
(``borg_cr10``, 0–10 in half steps) and the pain rating (``pain_nrs``, 0–10). Admins and the
subject's care team answer (with or for the subject); every role reads, the free-text comment
only admins and the care team.
"""

from __future__ import annotations

import logging
from typing import Final

import sqlalchemy as sa
from fastapi import APIRouter, Response, status

from backend.api.deps import ClinicalUser, ClockDep, CurrentUser, IdPath, SessionDep
from backend.api.routes.sessions import get_session_or_404
from backend.audit import record_audit
from backend.care_team import access_of, require_session_care_team
from backend.errors import Conflict, NotFound
from backend.models import Questionnaire, SessionStatus
from backend.schemas.questionnaires import QuestionnaireIn, QuestionnairePublic

logger = logging.getLogger(__name__)

router = APIRouter(prefix="/sessions", tags=["questionnaires"])

RATEABLE_STATUSES: Final[frozenset[SessionStatus]] = frozenset({"completed", "aborted"})


@router.put(
    "/{session_id}/questionnaire",
    response_model=QuestionnairePublic,
    responses={201: {"model": QuestionnairePublic, "description": "first answer stored"}},
)
def answer_questionnaire(
    *,
    session_id: IdPath,
    body: QuestionnaireIn,
    user: ClinicalUser,
    db: SessionDep,
    clock: ClockDep,
    response: Response,
) -> QuestionnairePublic:
    """Store (201) or replace (200) the session's questionnaire answer; 409 unless the session
    is completed or aborted; 422 names a feeling/score that disagree."""
    row = get_session_or_404(db, session_id)
    require_session_care_team(db, user=user, session=row, action="questionnaire.answer",
                              doing="answer the questionnaire of sessions of")  # fmt: skip
    if row.status not in RATEABLE_STATUSES:
        raise Conflict(
            f"session {row.id} is {row.status}: the questionnaire is answered after a "
            "completed or aborted session"
        )
    feeling, score = body.resolved
    answer = db.scalar(sa.select(Questionnaire).where(Questionnaire.session_id == row.id))
    created = answer is None
    if answer is None:
        answer = Questionnaire(session_id=row.id, feeling=feeling, score=score)
        db.add(answer)
    answer.feeling = feeling
    answer.score = score
    answer.borg_cr10 = body.borg_cr10
    answer.pain_nrs = body.pain_nrs
    answer.comment = body.comment
    answer.answered_by_id = user.id
    answer.answered_at = clock()
    db.flush()
    record_audit(
        db,
        actor=user,
        action="questionnaire.answer" if created else "questionnaire.replace",
        object_type="session",
        object_id=row.id,
        detail={"score": score, "borg_cr10": body.borg_cr10, "pain_nrs": body.pain_nrs},
    )
    db.commit()
    if created:
        response.status_code = status.HTTP_201_CREATED
    return QuestionnairePublic.model_validate(answer)


@router.get("/{session_id}/questionnaire", response_model=QuestionnairePublic)
def read_questionnaire(
    session_id: IdPath, user: CurrentUser, db: SessionDep
) -> QuestionnairePublic:
    """The session's questionnaire answer; 404 while unanswered."""
    row = get_session_or_404(db, session_id)
    answer = db.scalar(sa.select(Questionnaire).where(Questionnaire.session_id == row.id))
    access = access_of(db, user=user, subject_id=row.subject_id)
    record_audit(
        db, actor=user, action="questionnaire.read", object_type="session", object_id=row.id,
        detail={"answered": answer is not None, "access": access},
    )  # fmt: skip
    db.commit()
    if answer is None:
        raise NotFound(f"session {row.id} has no questionnaire answer yet")
    public = QuestionnairePublic.model_validate(answer)
    # The comment is free text that may identify: the care team's and admins' only.
    return public if access == "full" else public.model_copy(update={"comment": None})
