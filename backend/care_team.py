"""Care teams: which therapists treat a subject.

Access to a subject, by who asks:
- an **admin**: everything;
- a **therapist on the subject's care team**: everything about that subject — identifying
  details, free text (subject notes, questionnaire comments), planning and running its sessions,
  changing its record and its team;
- **any other therapist**, like a researcher: the pseudonymous record only (no identity, no free
  text), no planning or running. Stopping, pausing or emergency-stopping a session stays open to
  every clinician: halting a robot reveals nothing and must never wait for a permission.

Membership is given by an admin or by a therapist already on the team; the subject's creator
joins it. Only active therapists can be members. Every refusal is audited by the caller
(:func:`require_care_team` does it itself).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from typing import Literal

import sqlalchemy as sa
from sqlalchemy.orm import Session

from backend.audit import record_denied
from backend.errors import Forbidden
from backend.models import CareTeamMember, Subject, TrainingSession, User

logger = logging.getLogger(__name__)

Access = Literal["full", "pseudonymous"]


class NotOnCareTeam(Forbidden):
    """The therapist is not on the subject's care team (HTTP 403)."""


def is_member(db: Session, *, user_id: int, subject_id: int) -> bool:
    """Whether the user is on the subject's care team."""
    return (
        db.scalar(
            sa.select(CareTeamMember.user_id).where(
                CareTeamMember.subject_id == subject_id, CareTeamMember.user_id == user_id
            )
        )
        is not None
    )


def access_of(db: Session, *, user: User, subject_id: int) -> Access:
    """``"full"`` for admins and the subject's care team, ``"pseudonymous"`` for everyone else."""
    if user.role == "admin":
        return "full"
    if user.role == "therapist" and is_member(db, user_id=user.id, subject_id=subject_id):
        return "full"
    return "pseudonymous"


def access_by_subject(db: Session, *, user: User, subject_ids: Iterable[int]) -> dict[int, Access]:
    """:func:`access_of` for many subjects in one query."""
    ids = list(subject_ids)
    if user.role == "admin":
        return dict.fromkeys(ids, "full")
    full: set[int] = set()
    if user.role == "therapist" and ids:
        full = set(
            db.scalars(
                sa.select(CareTeamMember.subject_id).where(
                    CareTeamMember.user_id == user.id, CareTeamMember.subject_id.in_(ids)
                )
            )
        )
    return {subject_id: "full" if subject_id in full else "pseudonymous" for subject_id in ids}


def check_care_team(db: Session, *, user: User, subject: Subject, doing: str) -> None:
    """Raise :class:`NotOnCareTeam` unless ``user`` has full access to ``subject``.

    Args:
        doing: what was refused, for the message (e.g. ``"plan a session for"``).
    """
    if access_of(db, user=user, subject_id=subject.id) == "full":
        return
    raise NotOnCareTeam(
        f"you are not on the care team of subject {subject.code}, so you cannot {doing} it; "
        "an admin or a member of its care team can add you"
    )


def require_care_team(
    db: Session, *, user: User, subject: Subject, action: str, doing: str
) -> None:
    """:func:`check_care_team`, auditing a refusal as ``action`` (outcome ``denied``)."""
    try:
        check_care_team(db, user=user, subject=subject, doing=doing)
    except NotOnCareTeam:
        record_denied(
            db, actor=user, action=action, object_type="subject", object_id=subject.id,
            detail={"reason": "not on the care team"},
        )  # fmt: skip
        raise


def require_session_care_team(
    db: Session, *, user: User, session: TrainingSession, action: str, doing: str
) -> None:
    """:func:`require_care_team` for the subject of ``session``, auditing a refusal on the
    session."""
    subject = db.get(Subject, session.subject_id)
    assert subject is not None  # training_sessions.subject_id is a RESTRICT foreign key
    try:
        check_care_team(db, user=user, subject=subject, doing=doing)
    except NotOnCareTeam:
        record_denied(
            db, actor=user, action=action, object_type="session", object_id=session.id,
            detail={"reason": "not on the care team", "subject_id": subject.id},
        )  # fmt: skip
        raise


def add_member(db: Session, *, subject_id: int, user_id: int, added_by: User | None) -> bool:
    """Put a user on the team (flushed, not committed); False when already a member."""
    if is_member(db, user_id=user_id, subject_id=subject_id):
        return False
    db.add(
        CareTeamMember(
            subject_id=subject_id,
            user_id=user_id,
            added_by_id=None if added_by is None else added_by.id,
        )
    )
    db.flush()
    return True
