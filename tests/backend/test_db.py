from __future__ import annotations

import datetime as dt
from pathlib import Path

import pytest
import sqlalchemy as sa
from sqlalchemy.exc import IntegrityError, StatementError
from sqlalchemy.orm import Session

from backend.db import make_engine
from backend.models import (
    ApiToken,
    ParameterChange,
    Subject,
    TelemetryChunk,
    TrainingSession,
    User,
)
from tests.factories import make_session, make_subject, make_user


def test_sqlite_connections_use_wal_full_sync_and_foreign_keys(tmp_path: Path) -> None:
    engine = make_engine(f"sqlite:///{tmp_path / 'sub' / 'x.db'}")
    try:
        with engine.connect() as connection:
            assert connection.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
            assert connection.exec_driver_sql("PRAGMA synchronous").scalar() == 2  # FULL
            assert connection.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
    finally:
        engine.dispose()


def test_foreign_keys_are_enforced(db: Session) -> None:
    db.add(ApiToken(user_id=999_999, name="t", token_hash="0" * 64, prefix="hlu_0000"))
    with pytest.raises(IntegrityError):
        db.commit()


def test_deleting_a_session_cascades_to_its_records(db: Session) -> None:
    session = make_session(db)
    db.add(
        TelemetryChunk(
            session_id=session.id,
            seq=0,
            first_tick=0,
            n_samples=1,
            codec="zlib-columnar-v1",
            data=b"\x00",
            checksum="0" * 64,
        )
    )
    db.add(
        ParameterChange(
            session_id=session.id, tick=1, time_s=0.002, before={}, after={}, source="web"
        )
    )
    db.commit()
    db.delete(session)
    db.commit()
    assert db.scalar(sa.select(sa.func.count()).select_from(TelemetryChunk)) == 0
    assert db.scalar(sa.select(sa.func.count()).select_from(ParameterChange)) == 0


def test_a_subject_with_sessions_cannot_be_deleted(db: Session) -> None:
    session = make_session(db)
    with pytest.raises(IntegrityError):
        db.execute(sa.delete(Subject).where(Subject.id == session.subject_id))
        db.commit()


def test_enum_columns_refuse_unknown_values(db: Session) -> None:
    user = make_user(db)
    with pytest.raises(StatementError):
        db.execute(sa.update(User).where(User.id == user.id).values(role="superuser"))


def test_a_check_constraint_guards_the_questionnaire_score(db: Session) -> None:
    session = make_session(db)
    with pytest.raises(IntegrityError):
        db.execute(
            sa.text(
                "INSERT INTO questionnaires (session_id, feeling, score, answered_at) "
                "VALUES (:sid, 'stress', 9, :at)"
            ),
            {"sid": session.id, "at": dt.datetime.now(dt.UTC)},
        )


def test_timestamps_come_back_aware_in_utc(db: Session) -> None:
    local = dt.datetime(2025, 3, 1, 12, 0, tzinfo=dt.timezone(dt.timedelta(hours=2)))
    user = make_user(db, locked_until=local)
    db.expire_all()
    stored = db.get(User, user.id)
    assert stored is not None and stored.locked_until is not None
    assert stored.locked_until.tzinfo is not None
    assert stored.locked_until.utcoffset() == dt.timedelta(0)
    assert stored.locked_until == local


def test_naive_timestamps_are_refused(db: Session) -> None:
    subject = make_subject(db)
    subject.erased_at = dt.datetime(2025, 1, 1)
    with pytest.raises(StatementError, match="naive datetime"):
        db.commit()


def test_big_ticks_fit(db: Session) -> None:
    session = make_session(db, first_tick=0, last_tick=2**40)
    db.expire_all()
    stored = db.get(TrainingSession, session.id)
    assert stored is not None and stored.last_tick == 2**40
