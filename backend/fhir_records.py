"""The database side of the FHIR export: the rows :mod:`backend.fhir` builds its bundles from."""

from __future__ import annotations

import datetime as dt
from collections.abc import Sequence
from typing import Any

import sqlalchemy as sa
from sqlalchemy.orm import Session

from backend.fhir import SessionParts, session_bundle, subject_bundle
from backend.models import (
    Questionnaire,
    Robot,
    Subject,
    SubjectIdentity,
    TrainingSession,
    User,
)

__all__ = ["load_parts", "session_fhir", "subject_fhir", "subject_sessions"]


def load_parts(db: Session, rows: Sequence[TrainingSession]) -> list[SessionParts]:
    """Each session with its therapist, robot and questionnaire answer (three queries)."""
    user_ids = {row.therapist_id for row in rows}
    robot_ids = {row.robot_id for row in rows if row.robot_id is not None}
    users = {u.id: u for u in db.scalars(sa.select(User).where(User.id.in_(user_ids)))}
    robots = {r.id: r for r in db.scalars(sa.select(Robot).where(Robot.id.in_(robot_ids)))}
    answers = {
        a.session_id: a
        for a in db.scalars(
            sa.select(Questionnaire).where(Questionnaire.session_id.in_([r.id for r in rows]))
        )
    }
    return [
        SessionParts(
            session=row,
            therapist=users.get(row.therapist_id),
            robot=robots.get(row.robot_id) if row.robot_id is not None else None,
            answer=answers.get(row.id),
        )
        for row in rows
    ]


def subject_sessions(db: Session, subject: Subject) -> list[TrainingSession]:
    """A subject's sessions in id order."""
    return list(
        db.scalars(
            sa.select(TrainingSession)
            .where(TrainingSession.subject_id == subject.id)
            .order_by(TrainingSession.id)
        )
    )


def _identity(db: Session, subject: Subject, with_identity: bool) -> SubjectIdentity | None:
    return db.get(SubjectIdentity, subject.id) if with_identity else None


def session_fhir(
    db: Session, row: TrainingSession, *, system: str, with_identity: bool, free_text: bool,
    now: dt.datetime,
) -> dict[str, Any]:  # fmt: skip
    """The FHIR ``Bundle`` of one stored session."""
    subject = db.get(Subject, row.subject_id)
    assert subject is not None  # a foreign key with ON DELETE RESTRICT
    return session_bundle(
        system, subject, load_parts(db, [row])[0],
        identity=_identity(db, subject, with_identity), free_text=free_text, now=now,
    )  # fmt: skip


def subject_fhir(
    db: Session, subject: Subject, *, system: str, with_identity: bool, free_text: bool,
    now: dt.datetime,
) -> dict[str, Any]:  # fmt: skip
    """The FHIR ``Bundle`` of a subject and all of its sessions."""
    return subject_bundle(
        system, subject, load_parts(db, subject_sessions(db, subject)),
        identity=_identity(db, subject, with_identity), free_text=free_text, now=now,
    )  # fmt: skip
