"""The audit log: append-only for the application (triggers), hash-chained (tampering is found
by ``helrr audit verify``), safe under concurrent writers, readable by admins through the API
(filters, paging, CSV) — and the data-protection officer's query."""

from __future__ import annotations

import csv
import datetime as dt
import io
import threading
from collections.abc import Callable

import pytest
import sqlalchemy as sa
from sqlalchemy.orm import Session

from backend.audit import SYSTEM_ACTOR, record_audit, verify_audit_chain
from backend.db import make_engine, make_session_factory
from backend.models import AuditChainHead, AuditEvent
from helrr.cli import main
from tests.backend.conftest import UserClient
from tests.factories import make_session, make_subject

AUDIT = "/api/v1/audit"


def _write(db: Session, n: int, action: str = "test.event") -> None:
    for i in range(n):
        record_audit(db, actor=SYSTEM_ACTOR, action=action, object_type="test", object_id=i,
                     detail={"i": i, "x": 0.1 * i})  # fmt: skip
        db.commit()


def _bypass_triggers(connection: sa.Connection) -> list[tuple[str, str]]:
    """What only the database's owner can do: switch the append-only triggers off."""
    if connection.dialect.name == "postgresql":
        connection.execute(sa.text("SET LOCAL session_replication_role = replica"))
        return []
    triggers = [(name, sql) for name, sql in connection.execute(
        sa.text("SELECT name, sql FROM sqlite_master WHERE type = 'trigger'"))]  # fmt: skip
    for name, _sql in triggers:
        connection.execute(sa.text(f'DROP TRIGGER "{name}"'))
    return triggers


def _tamper(db_url: str, statement: str) -> None:
    engine = make_engine(db_url, poolclass=sa.pool.NullPool)
    try:
        with engine.begin() as connection:
            triggers = _bypass_triggers(connection)
            connection.execute(sa.text(statement))
            for _name, sql in triggers:
                connection.execute(sa.text(sql))
    finally:
        engine.dispose()


@pytest.mark.parametrize(
    "statement",
    [
        "UPDATE audit_events SET actor = 'mallory'",
        "DELETE FROM audit_events",
        "UPDATE audit_chain_head SET n_events = 0",
        "DELETE FROM audit_chain_head",
    ],
)
def test_the_application_cannot_update_or_delete_audit_rows(
    db: Session, db_url: str, statement: str
) -> None:
    _write(db, 2)
    engine = make_engine(db_url, poolclass=sa.pool.NullPool)
    try:
        with pytest.raises(sa.exc.DBAPIError, match="append-only"), engine.begin() as connection:
            connection.execute(sa.text(statement))
    finally:
        engine.dispose()
    db.expire_all()
    assert db.scalar(sa.select(sa.func.count()).select_from(AuditEvent)) == 2
    assert verify_audit_chain(db).ok


def test_verify_finds_the_first_changed_row_and_the_cli_exits_non_zero(
    db: Session, db_url: str, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("DATABASE_URL", db_url)
    _write(db, 5)
    assert main(["audit", "verify"]) == 0
    assert capsys.readouterr().out.strip() == "audit log intact: 5 events, hash chain verified"

    ids = list(db.scalars(sa.select(AuditEvent.id).order_by(AuditEvent.id)))
    _tamper(db_url, f"UPDATE audit_events SET object_id = '99' WHERE id = {ids[2]}")
    result = verify_audit_chain(db)
    assert (result.ok, result.broken_id) == (False, ids[2])
    assert main(["audit", "verify"]) == 1
    [line] = capsys.readouterr().err.strip().splitlines()
    assert line.startswith(f"audit log broken at event {ids[2]}: its content does not match")


def test_verify_finds_a_removed_row_and_a_removed_tail(db: Session, db_url: str) -> None:
    _write(db, 5)
    ids = list(db.scalars(sa.select(AuditEvent.id).order_by(AuditEvent.id)))
    _tamper(db_url, f"DELETE FROM audit_events WHERE id = {ids[-1]}")
    db.expire_all()
    tail = verify_audit_chain(db)
    assert not tail.ok and "were removed" in tail.reason
    _tamper(db_url, f"DELETE FROM audit_events WHERE id = {ids[1]}")
    db.expire_all()
    middle = verify_audit_chain(db)
    assert middle.broken_id == ids[2] and "prev_hash" in middle.reason


def test_concurrent_writers_keep_one_unbroken_chain(db: Session, db_url: str) -> None:
    engine = make_engine(db_url)
    factory = make_session_factory(engine)
    errors: list[BaseException] = []
    start = threading.Barrier(4)

    def writer(k: int) -> None:
        try:
            start.wait()
            with factory() as session:
                _write(session, 15, action=f"test.writer{k}")
        except BaseException as exc:  # reported by the assertion below
            errors.append(exc)

    threads = [threading.Thread(target=writer, args=(k,)) for k in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    engine.dispose()
    assert errors == []
    db.expire_all()
    result = verify_audit_chain(db)
    assert result.ok, result.message
    assert result.n_rows == 60
    head = db.get(AuditChainHead, 1)
    assert head is not None and head.n_events == 60


def test_admins_filter_page_and_export_who_looked_at_a_subject(
    admin_client: UserClient, user_client_factory: Callable[..., UserClient], db: Session
) -> None:
    looker, other = user_client_factory("therapist"), user_client_factory("therapist")
    subject = make_subject(db, code="S-014", care_team=[looker.user])
    elsewhere = make_subject(db, code="S-015", care_team=[other.user])
    session = make_session(db, subject=subject, therapist=looker.user)
    looker.get(f"/api/v1/subjects/{subject.id}")
    looker.get(f"/api/v1/subjects/{subject.id}/identity")
    looker.get(f"/api/v1/sessions/{session.id}")
    other.get(f"/api/v1/subjects/{subject.id}/identity")  # refused: not on the team
    other.get(f"/api/v1/subjects/{elsewhere.id}")

    today = dt.datetime.now(dt.UTC).date()
    month = {"from": today.replace(day=1).isoformat(), "to": today.isoformat()}
    answer = admin_client.get(AUDIT, params={"subject_code": "S-014", **month})
    assert answer.status_code == 200, answer.text
    body = answer.json()
    looks = [(e["actor"], e["action"], e["outcome"]) for e in body["items"]]
    assert looks == [
        (other.user.username, "subject.identity.read", "denied"),
        (looker.user.username, "session.read", "ok"),
        (looker.user.username, "subject.identity.read", "ok"),
        (looker.user.username, "subject.read", "ok"),
    ]
    assert body["count"] == 4 and all(e["subject_code"] == "S-014" for e in body["items"])

    paged = admin_client.get(AUDIT, params={"subject_id": subject.id, "limit": 2, "offset": 2})
    assert [e["action"] for e in paged.json()["items"]] == ["subject.identity.read",
                                                            "subject.read"]  # fmt: skip
    by_user = admin_client.get(AUDIT, params={"user_id": other.user.id, "action": "subject."})
    assert {e["subject_id"] for e in by_user.json()["items"]} == {subject.id, elsewhere.id}
    denied = admin_client.get(AUDIT, params={"outcome": "denied", "actor": other.user.username})
    assert [e["action"] for e in denied.json()["items"]] == ["subject.identity.read"]
    future = admin_client.get(AUDIT, params={"from": (today + dt.timedelta(days=2)).isoformat()})
    assert future.json() == {"items": [], "count": 0}

    unknown = admin_client.get(AUDIT, params={"subject_code": "S-999"})
    assert unknown.status_code == 404 and "subject_code" in unknown.text
    backwards = admin_client.get(AUDIT, params={"from": "2026-12-02", "to": "2026-11-01"})
    assert backwards.status_code == 422

    exported = admin_client.get(f"{AUDIT}/export.csv", params={"subject_code": "S-014"})
    assert exported.status_code == 200
    assert exported.headers["content-type"].startswith("text/csv")
    rows = list(csv.DictReader(io.StringIO(exported.text)))
    assert [r["action"] for r in rows] == [e[1] for e in looks]
    assert rows[0]["actor"] == other.user.username and rows[0]["subject_code"] == "S-014"
    assert len(rows[0]["row_hash"]) == 64

    verified = admin_client.get(f"{AUDIT}/verify").json()
    assert verified["ok"] is True and verified["broken_id"] is None
    db.expire_all()
    reads = [e.action for e in db.scalars(
        sa.select(AuditEvent).where(AuditEvent.actor_id == admin_client.user.id))]  # fmt: skip
    assert reads.count("audit.read") == 5 and reads.count("audit.export") == 1


def test_only_admins_read_the_audit_log(
    therapist_client: UserClient, researcher_client: UserClient
) -> None:
    for client in (therapist_client, researcher_client):
        for path in (AUDIT, f"{AUDIT}/export.csv", f"{AUDIT}/verify"):
            assert client.get(path).status_code == 403
