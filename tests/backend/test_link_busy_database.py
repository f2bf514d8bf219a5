"""A database that cannot take telemetry (SQLite's write lock held by another process, as the API
or a backup may) makes the robots' acks wait, never drops a link mid-session; new robots
without a session are turned away at their hello (1013, try again later) while it is behind."""

from __future__ import annotations

import os
import sqlite3
import time
from collections.abc import Callable

import pytest
import sqlalchemy as sa
from fastapi import FastAPI
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session
from starlette.websockets import WebSocketDisconnect

from backend import db as backend_db
from backend.link import ingest
from backend.link.hub import LinkHub
from backend.models import Robot, TelemetryChunk
from backend.security import new_token
from backend.settings import Settings
from controller.link.messages import Ack, Error, encode, parse_backend_message
from tests.backend.conftest import make_test_settings
from tests.backend.link_support import LINK_URL, hello, linked_robot, telemetry
from tests.factories import make_robot, make_session


@pytest.fixture(autouse=True)
def short_busy_timeout(monkeypatch: pytest.MonkeyPatch) -> None:
    # Connections give up on a held lock after 50 ms (instead of 5 s), and new robots are
    # refused once telemetry has waited 0.3 s: the same paths, reached quickly.
    monkeypatch.setattr(backend_db, "SQLITE_BUSY_TIMEOUT_MS", 50)
    monkeypatch.setattr(ingest, "ADMIT_BACKLOG_S", 0.3)


@pytest.fixture
def settings(tmp_path: os.PathLike[str], db_url: str) -> Settings:
    if not db_url.startswith("sqlite"):
        pytest.skip("SQLite's single write lock is the subject")
    return make_test_settings(os.path.join(tmp_path, "data"), db_url, link_grace_s=60.0)


def wait_for(condition: Callable[[], bool], what: str, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not within {timeout_s:g} s")
        time.sleep(0.02)


def test_a_locked_database_queues_telemetry_and_refuses_new_robots_at_connect(
    app: FastAPI, client: TestClient, db: Session, robot: Robot, robot_token: str
) -> None:
    hub: LinkHub = app.state.link_hub
    session = make_session(db, robot=robot, status="running")
    newcomer_token = new_token("robot")
    make_robot(db, token=newcomer_token)
    path = sa.make_url(app.state.settings.database_url).database
    assert path is not None
    with linked_robot(client, robot_token) as controller:
        controller.send(telemetry(session.id, 0, 0))
        assert controller.receive() == Ack(session_id=str(session.id), stream="telemetry", seq=0)
        locker = sqlite3.connect(path, isolation_level=None, timeout=30)
        locker.execute("BEGIN IMMEDIATE")  # the write lock, as another process would hold it
        try:
            controller.send(telemetry(session.id, 1, 50))
            wait_for(lambda: hub.ingest.busy_retries >= 3, "the writer retries the locked db")
            wait_for(lambda: not hub.ingest.admits_new_links(), "the backlog counts")
            with client.websocket_connect(
                LINK_URL, headers={"Authorization": f"Bearer {newcomer_token}"}
            ) as newcomer:
                newcomer.send_text(encode(hello()))
                answer = parse_backend_message(newcomer.receive_text())
                assert isinstance(answer, Error) and "try again later" in answer.reason
                with pytest.raises(WebSocketDisconnect) as refused:
                    newcomer.receive_text()
                assert refused.value.code == 1013
            # The robot in session is still linked and waiting for its ack, not dropped.
            assert hub.link(robot.id) is not None
        finally:
            locker.execute("ROLLBACK")
            locker.close()
        assert controller.receive() == Ack(session_id=str(session.id), stream="telemetry", seq=1)
        controller.sync()  # the same link answers on
    stored = db.scalars(
        sa.select(TelemetryChunk.seq).where(TelemetryChunk.session_id == session.id)
    ).all()
    assert sorted(stored) == [0, 1]
    assert hub.ingest.admits_new_links()
