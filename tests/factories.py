"""Database-level factories for tests: each makes one valid row, committed, with keyword overrides.

    user = make_user(db, role="researcher")
    subject = make_subject(db, identity={"full_name": "Ada Lovelace"}, care_team=[therapist])
    session = make_session(db, subject=subject, status="running")

Passwords are hashed with a deliberately cheap Argon2id (the hash records its own cost, so the
application's hasher verifies it all the same).
"""

from __future__ import annotations

import datetime as dt
import itertools
from typing import Any

import sqlalchemy as sa
from argon2 import PasswordHasher
from sqlalchemy.orm import Session

from backend.models import (
    CareTeamMember,
    Robot,
    Role,
    Subject,
    SubjectIdentity,
    TrainingSession,
    User,
)
from backend.security import hash_password, hash_token, new_token, token_display_prefix

DEFAULT_PASSWORD = "correct horse battery staple"

CHEAP_HASHER = PasswordHasher(time_cost=1, memory_cost=8, parallelism=1)

_counter = itertools.count(1)


def _next() -> int:
    return next(_counter)


def make_user(
    db: Session,
    *,
    username: str | None = None,
    role: Role = "therapist",
    password: str = DEFAULT_PASSWORD,
    **overrides: Any,
) -> User:
    """A user (default: an active therapist with :data:`DEFAULT_PASSWORD`)."""
    n = _next()
    user = User(
        username=username or f"user{n}",
        display_name=overrides.pop("display_name", f"Test User {n}"),
        password_hash=hash_password(CHEAP_HASHER, password),
        role=role,
        **overrides,
    )
    db.add(user)
    db.commit()
    return user


def make_subject(
    db: Session,
    *,
    code: str | None = None,
    identity: dict[str, Any] | None = None,
    care_team: list[User] | None = None,
    **overrides: Any,
) -> Subject:
    """A pseudonymous subject; ``identity`` (full_name, date_of_birth, contact) adds that row.

    ``care_team`` lists the therapists treating it; by default every active therapist that
    exists at that moment (the access every therapist had before care teams), ``[]`` none.
    """
    n = _next()
    values: dict[str, Any] = {
        "sex": "female",
        "birth_year": 1960,
        "height_mm": 1680.0,
        "weight_kg": 64.0,
        "thigh_length_mm": 430.0,
        "calf_length_mm": 400.0,
        "affected_side": "left",
        "diagnosis": "ischaemic stroke, left hemiparesis",
        "notes": None,
    }
    values.update(overrides)
    subject = Subject(code=code or f"S-{n:04d}", **values)
    db.add(subject)
    db.flush()
    if identity is not None:
        db.add(SubjectIdentity(subject_id=subject.id, **identity))
    if care_team is None:
        care_team = list(
            db.scalars(sa.select(User).where(User.role == "therapist", User.active.is_(True)))
        )
    for member in care_team:
        db.add(CareTeamMember(subject_id=subject.id, user_id=member.id))
    db.commit()
    return subject


def join_care_team(db: Session, subject: Subject, *users: User) -> None:
    """Put ``users`` on the subject's care team (those already on it stay)."""
    for user in users:
        if db.get(CareTeamMember, (subject.id, user.id)) is None:
            db.add(CareTeamMember(subject_id=subject.id, user_id=user.id))
    db.commit()


def make_robot(
    db: Session, *, name: str | None = None, token: str | None = None, **overrides: Any
) -> Robot:
    """A registered robot; pass ``token`` (e.g. from ``new_token("robot")``) to know its token."""
    token = token or new_token("robot")
    robot = Robot(
        name=name or f"robot-{_next()}",
        token_hash=hash_token(token),
        token_prefix=token_display_prefix(token),
        **overrides,
    )
    db.add(robot)
    db.commit()
    return robot


# Stored as backend.schemas.sessions stores a planned SessionSpec (session_spec() reads it back).
DEFAULT_TRAJECTORY: dict[str, Any] = {
    "kind": "circle",
    "center_mm": [0.0, -670.0, 470.0],
    "radius_mm": 100.0,
}
DEFAULT_PROGRAM: dict[str, Any] = {
    "warmup_s": 60.0,
    "cooldown_s": 60.0,
    "passive_speed_mm_s": 60.0,
    "period_s": 0.002,
}
DEFAULT_PARAMS: dict[str, Any] = {
    "f_i_n": 10.0,
    "k_l_mm_per_n_s": 7.5,
    "v_lm_mm_s": 70.0,
    "k_n_per_s": 1.0,
    "v_max_mm_s": 150.0,
}


def make_session(
    db: Session,
    *,
    subject: Subject | None = None,
    therapist: User | None = None,
    robot: Robot | None = None,
    **overrides: Any,
) -> TrainingSession:
    """A training session (default: planned MOTomed circle, counter-clockwise, 10 minutes);
    a subject and a therapist are made when not given. A therapist who plans a session for a
    subject is on its care team."""
    therapist = therapist or make_user(db, role="therapist")
    subject = subject or make_subject(db)
    if therapist.role == "therapist":
        join_care_team(db, subject, therapist)
    values: dict[str, Any] = {
        "mode": "motomed",
        "trajectory": dict(DEFAULT_TRAJECTORY),
        "direction": "ccw",
        "program": dict(DEFAULT_PROGRAM),
        "params_at_start": dict(DEFAULT_PARAMS),
        "params_current": dict(DEFAULT_PARAMS),
        "duration_target_s": 600.0,
        "status": "planned",
    }
    values.update(overrides)
    if values["status"] != "planned" and "started_at" not in overrides:
        values["started_at"] = dt.datetime.now(dt.UTC)
    session = TrainingSession(
        subject_id=subject.id,
        therapist_id=therapist.id,
        robot_id=robot.id if robot is not None else None,
        **values,
    )
    db.add(session)
    db.commit()
    return session
