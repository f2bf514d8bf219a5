"""The robot-link WebSocket: handshake, hello, idempotent telemetry with acks, events, summary,
refusals that keep the connection, one link per robot, and the grace period of a lost link."""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable

import pytest
import sqlalchemy as sa
from fastapi import FastAPI
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session
from starlette.websockets import WebSocketDisconnect

from backend.link.hub import LinkHub
from backend.link.ingest import GroupCommitWriter
from backend.models import (
    AuditEvent,
    ParameterChange,
    Robot,
    SafetyEvent,
    TelemetryChunk,
    TrainingSession,
)
from backend.security import new_token
from backend.settings import Settings
from controller.fpvc import DEFAULT_PARAMS
from controller.link.messages import PROTOCOL_VERSION, Ack, Error
from tests.backend.conftest import make_test_settings
from tests.backend.link_support import (
    LINK_URL,
    FakeController,
    hello,
    linked_robot,
    parameter_event,
    safety_event,
    state_event,
    summary,
    telemetry,
)
from tests.factories import make_robot, make_session, make_user

GRACE_S = 0.4


@pytest.fixture
def settings(tmp_path: os.PathLike[str], db_url: str) -> Settings:
    return make_test_settings(
        os.path.join(tmp_path, "data"), db_url, link_grace_s=GRACE_S, link_command_timeout_s=2.0
    )


def hub_of(app: FastAPI) -> LinkHub:
    hub: LinkHub = app.state.link_hub
    return hub


def expect_ack(controller: FakeController, stream: str, seq: int) -> Ack:
    message = controller.receive()
    assert isinstance(message, Ack), message
    assert (message.stream, message.seq) == (stream, seq)
    return message


def expect_error(controller: FakeController, *fragments: str) -> Error:
    message = controller.receive()
    assert isinstance(message, Error), message
    for fragment in fragments:
        assert fragment in message.reason, message.reason
    return message


def wait_for(condition: Callable[[], bool], timeout_s: float = 3.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "condition not met in time"
        time.sleep(0.02)


def refused_with(client: TestClient, headers: dict[str, str]) -> WebSocketDisconnect:
    with (
        client.websocket_connect(LINK_URL, headers=headers) as websocket,
        pytest.raises(WebSocketDisconnect) as refused,
    ):
        websocket.receive_text()
    return refused.value


# --- handshake and hello ---------------------------------------------------------------------


def test_handshake_without_a_robot_token_closes_1008_with_the_reason(
    client: TestClient, db: Session
) -> None:
    assert refused_with(client, {}).code == 1008
    assert "robot token required" in refused_with(client, {}).reason
    personal = refused_with(client, {"Authorization": f"Bearer {new_token('personal')}"})
    assert (personal.code, personal.reason) == (1008, "the robot link takes robot tokens only")
    unknown = refused_with(client, {"Authorization": f"Bearer {new_token('robot')}"})
    assert (unknown.code, unknown.reason) == (1008, "unknown robot token")


def test_hello_records_device_version_and_last_seen_and_goes_online(
    app: FastAPI, client: TestClient, db: Session, robot: Robot, robot_token: str
) -> None:
    assert not hub_of(app).is_online(robot.id)
    with linked_robot(client, robot_token, software_version="1.2.3", view_port=8123):
        db.expire_all()
        stored = db.get(Robot, robot.id)
        assert stored is not None
        assert stored.software_version == "1.2.3"
        assert stored.device is not None
        assert stored.device["geometry"]["l1_mm"] == 650.0
        assert stored.device["schema"] == 1
        assert stored.last_seen_at is not None
        presence = hub_of(app).presence(robot.id)
        assert presence is not None and presence.online
        assert (presence.state, presence.view_port) == ("ready", 8123)
        actions = db.scalars(sa.select(AuditEvent.action).where(AuditEvent.actor.like("robot:%")))
        assert "robot.link.connect" in list(actions)
    wait_for(lambda: not hub_of(app).is_online(robot.id))


def test_a_protocol_version_mismatch_is_refused_and_closes_1002(
    client: TestClient, robot: Robot, robot_token: str
) -> None:
    with client.websocket_connect(
        LINK_URL, headers={"Authorization": f"Bearer {robot_token}"}
    ) as websocket:
        controller = FakeController(websocket)
        controller.send(hello(protocol_version=PROTOCOL_VERSION + 1))
        expect_error(controller, f"protocol version {PROTOCOL_VERSION + 1} is not supported")
        with pytest.raises(WebSocketDisconnect) as closed:
            websocket.receive_text()
    assert closed.value.code == 1002


def test_a_device_report_that_is_no_device_file_closes_1007(
    client: TestClient, robot: Robot, robot_token: str
) -> None:
    report = hello().device.model_copy(update={"geometry": {"l1_mm": 650.0}})
    with client.websocket_connect(
        LINK_URL, headers={"Authorization": f"Bearer {robot_token}"}
    ) as websocket:
        controller = FakeController(websocket)
        controller.send(hello(device=report))
        expect_error(controller, "missing key geometry.")
        with pytest.raises(WebSocketDisconnect) as closed:
            websocket.receive_text()
    assert closed.value.code == 1007


def test_messages_before_hello_and_malformed_frames_get_an_error_and_the_link_stays(
    client: TestClient, db: Session, robot: Robot, robot_token: str
) -> None:
    session = make_session(db, robot=robot, status="running")
    with client.websocket_connect(
        LINK_URL, headers={"Authorization": f"Bearer {robot_token}"}
    ) as websocket:
        controller = FakeController(websocket)
        controller.send(telemetry(session.id, 0, 0))
        expect_error(controller, "send hello first")
        controller.send(hello())
        websocket.send_text("not json at all")
        expect_error(controller, "malformed message")
        websocket.send_text('{"type": "telemetry", "session_id": "1"}')
        expect_error(controller, "malformed message", "seq")
        websocket.send_text('{"type": "launch_missiles"}')
        expect_error(controller, "malformed message")
        bad = telemetry(session.id, 0, 0).model_copy(update={"columns": {"tick": "@@"}})
        controller.send(bad)
        expect_error(controller, "telemetry", "columns.tick is not base64")
        controller.send(hello())
        expect_error(controller, "hello was already received")
        controller.send(telemetry(session.id, 0, 0))
        expect_ack(controller, "telemetry", 0)


# --- telemetry -------------------------------------------------------------------------------


def test_telemetry_sent_twice_is_stored_once_and_acked_each_time(
    client: TestClient, db: Session, robot: Robot, robot_token: str
) -> None:
    session = make_session(db, robot=robot, status="running")
    with linked_robot(client, robot_token) as controller:
        for _ in range(2):
            controller.send(telemetry(session.id, 0, 0))
            expect_ack(controller, "telemetry", 0)
        controller.send(telemetry(session.id, 1, 50))
        expect_ack(controller, "telemetry", 1)
        controller.send(telemetry(session.id, 0, 0))
        expect_ack(controller, "telemetry", 1)
    count = db.scalar(sa.select(sa.func.count()).where(TelemetryChunk.session_id == session.id))
    assert count == 2
    db.expire_all()
    assert db.get(TrainingSession, session.id).n_samples == 100  # type: ignore[union-attr]


def test_acks_are_cumulative_over_a_gap(
    client: TestClient, db: Session, robot: Robot, robot_token: str
) -> None:
    session = make_session(db, robot=robot, status="running")
    with linked_robot(client, robot_token) as controller:
        controller.send(telemetry(session.id, 0, 0))
        expect_ack(controller, "telemetry", 0)
        controller.send(telemetry(session.id, 2, 100))
        expect_ack(controller, "telemetry", 0)
        controller.send(telemetry(session.id, 3, 150))
        expect_ack(controller, "telemetry", 0)
        controller.send(telemetry(session.id, 1, 50))
        expect_ack(controller, "telemetry", 3)


def test_a_new_link_acks_what_an_earlier_link_stored(
    client: TestClient, db: Session, robot: Robot, robot_token: str
) -> None:
    session = make_session(db, robot=robot, status="running")
    with linked_robot(client, robot_token) as controller:
        for seq in range(3):
            controller.send(telemetry(session.id, seq, seq * 50))
            expect_ack(controller, "telemetry", seq)
    with linked_robot(client, robot_token) as controller:
        controller.send(telemetry(session.id, 3, 150))
        expect_ack(controller, "telemetry", 3)
        controller.send(telemetry(session.id, 1, 50))
        expect_ack(controller, "telemetry", 3)


def test_a_different_chunk_under_a_stored_seq_is_refused_and_the_link_stays(
    client: TestClient, db: Session, robot: Robot, robot_token: str
) -> None:
    session = make_session(db, robot=robot, status="running")
    with linked_robot(client, robot_token) as controller:
        controller.send(telemetry(session.id, 0, 0))
        expect_ack(controller, "telemetry", 0)
        controller.send(telemetry(session.id, 0, 0, seed=7))
        expect_error(controller, "telemetry", "already stored with other data")
        controller.send(telemetry(session.id, 1, 25))
        expect_error(controller, "overlaps")
        controller.send(telemetry(session.id, 1, 50))
        expect_ack(controller, "telemetry", 1)


def test_another_robots_token_cannot_ingest_for_this_session(
    client: TestClient, db: Session, robot: Robot
) -> None:
    session = make_session(db, robot=robot, status="running")
    other_token = new_token("robot")
    other = make_robot(db, token=other_token)
    with linked_robot(client, other_token) as controller:
        controller.send(telemetry(session.id, 0, 0))
        expect_error(controller, f"session {session.id} is not assigned to robot {other.name!r}")
        controller.send(telemetry(999_999, 0, 0))
        expect_error(controller, "session 999999 is not assigned")
        controller.send(state_event(session.id, 0, 0, "paused", "running"))
        expect_error(controller, "not assigned")
        controller.send(summary(session.id, first_tick=0, last_tick=49, n_samples=50, chunks=1))
        expect_error(controller, "not assigned")
    count = db.scalar(sa.select(sa.func.count()).where(TelemetryChunk.session_id == session.id))
    assert count == 0
    db.expire_all()
    assert db.get(TrainingSession, session.id).status == "running"  # type: ignore[union-attr]


def test_telemetry_of_a_planned_session_marks_it_running(
    client: TestClient, db: Session, robot: Robot, robot_token: str
) -> None:
    session = make_session(db, robot=robot)
    with linked_robot(client, robot_token) as controller:
        controller.send(telemetry(session.id, 0, 0))
        expect_ack(controller, "telemetry", 0)
    db.expire_all()
    row = db.get(TrainingSession, session.id)
    assert row is not None
    assert (row.status, row.n_samples) == ("running", 50)
    assert row.started_at is not None


# --- events and summary ----------------------------------------------------------------------


def test_a_session_lifecycle_through_events_and_summary(
    client: TestClient, db: Session, robot: Robot, robot_token: str
) -> None:
    therapist = make_user(db, role="therapist")
    session = make_session(db, robot=robot, therapist=therapist)
    changed = DEFAULT_PARAMS.model_copy(update={"f_i_n": 12.0})
    with linked_robot(client, robot_token) as controller:
        sid = session.id
        controller.send(state_event(sid, 0, 0, "running", "ready"))
        expect_ack(controller, "event", 0)
        db.expire_all()
        assert db.get(TrainingSession, sid).status == "running"  # type: ignore[union-attr]
        for seq in range(4):
            controller.send(telemetry(sid, seq, seq * 50))
            expect_ack(controller, "telemetry", seq)
        controller.send(safety_event(sid, 1, 60))
        expect_ack(controller, "event", 1)
        controller.send(safety_event(sid, 1, 60))
        expect_ack(controller, "event", 1)
        controller.send(parameter_event(sid, 2, 80, changed, changed_by=therapist.username))
        expect_ack(controller, "event", 2)
        controller.send(state_event(sid, 3, 120, "paused", "running"))
        expect_ack(controller, "event", 3)
        db.expire_all()
        assert db.get(TrainingSession, sid).status == "paused"  # type: ignore[union-attr]
        controller.send(state_event(sid, 4, 150, "running", "paused"))
        expect_ack(controller, "event", 4)
        controller.send(state_event(sid, 5, 199, "stopped", "running"))
        expect_ack(controller, "event", 5)
        controller.send(summary(sid, first_tick=0, last_tick=199, n_samples=200, chunks=4,
                                events=6))  # fmt: skip
        expect_ack(controller, "summary", 0)
    db.expire_all()
    row = db.get(TrainingSession, sid)
    assert row is not None
    assert row.status == "completed"
    assert row.ended_at is not None
    assert row.telemetry_complete is True
    assert row.checksum is not None and len(row.checksum) == 64
    assert row.summary is not None
    assert row.summary["mav_n"] == 20.0
    assert row.summary["telemetry_sent"] == {"first_tick": 0, "last_tick": 199, "n_samples": 200}
    assert row.params_current["f_i_n"] == 12.0
    safety = db.scalars(sa.select(SafetyEvent).where(SafetyEvent.session_id == sid)).all()
    assert [(event.kind, event.tick, event.value, event.threshold) for event in safety] == [
        ("spasm", 60, 130.0, 120.0)
    ]
    changes = db.scalars(sa.select(ParameterChange).where(ParameterChange.session_id == sid)).all()
    assert len(changes) == 1
    assert (changes[0].tick, changes[0].source, changes[0].changed_by_id) == (
        80,
        "web",
        therapist.id,
    )
    assert changes[0].before["f_i_n"] == 10.0
    assert changes[0].after["f_i_n"] == 12.0


def test_halts_pressed_by_a_user_are_attributed_to_them_in_the_audit_trail(
    client: TestClient, db: Session, robot: Robot, robot_token: str
) -> None:
    therapist = make_user(db, role="therapist")
    session = make_session(db, robot=robot, therapist=therapist)
    sid = session.id
    with linked_robot(client, robot_token) as controller:
        controller.send(state_event(sid, 0, 0, "running", "ready"))
        expect_ack(controller, "event", 0)
        controller.send(state_event(sid, 1, 50, "paused", "running", by=therapist.username))
        expect_ack(controller, "event", 1)
        controller.send(state_event(sid, 2, 90, "running", "paused", by="nobody-we-know"))
        expect_ack(controller, "event", 2)
        controller.send(state_event(sid, 3, 120, "estop", "running", by=therapist.username))
        expect_ack(controller, "event", 3)
    db.expire_all()
    rows = db.scalars(
        sa.select(AuditEvent)
        .where(AuditEvent.action == "session.status", AuditEvent.object_id == str(sid))
        .order_by(AuditEvent.id)
    ).all()
    moves = [(row.detail["to"], row.actor, row.detail["reason"]) for row in rows]
    robot_actor = f"robot:{robot.name}"
    assert moves[0][:2] == ("running", robot_actor)  # the controller's own start
    assert moves[1][:2] == ("paused", therapist.username)
    assert f"asked by {therapist.username} through robot {robot.name!r}" in moves[1][2]
    assert moves[2][:2] == ("running", robot_actor)  # a name the backend does not know
    assert "'nobody-we-know' (no such user)" in moves[2][2]
    assert moves[3][:2] == ("aborted", therapist.username)


def test_a_controller_shutdown_is_stored_as_such_never_as_completed(
    client: TestClient, db: Session, robot: Robot, robot_token: str
) -> None:
    """Ctrl-C of ``helrr up`` mid-session: the controller records a ``shutdown`` safety event
    and stops; the session is aborted with the shutdown as its reason (issue 9, part 6)."""
    session = make_session(db, robot=robot)
    with linked_robot(client, robot_token) as controller:
        sid = session.id
        controller.send(state_event(sid, 0, 0, "running", "ready"))
        expect_ack(controller, "event", 0)
        controller.send(telemetry(sid, 0, 0))
        expect_ack(controller, "telemetry", 0)
        controller.send(safety_event(sid, 1, 40, kind="shutdown"))
        expect_ack(controller, "event", 1)
        controller.send(state_event(sid, 2, 49, "stopped", "running"))
        expect_ack(controller, "event", 2)
        db.expire_all()
        row = db.get(TrainingSession, sid)
        assert row is not None and row.status == "aborted"
        controller.send(summary(sid, first_tick=0, last_tick=49, n_samples=50, chunks=1,
                                events=3))  # fmt: skip
        expect_ack(controller, "summary", 0)
    db.expire_all()
    row = db.get(TrainingSession, sid)
    assert row is not None and row.status == "aborted"
    moves = db.scalars(
        sa.select(AuditEvent.detail).where(
            AuditEvent.action == "session.status", AuditEvent.object_id == str(sid)
        ).order_by(AuditEvent.id)
    ).all()  # fmt: skip
    assert [(m["to"], m["reason"].split(":")[0]) for m in moves] == [
        ("running", "controller"), ("aborted", "controller shutdown")
    ]


def test_a_summary_that_reports_more_than_was_stored_leaves_the_telemetry_incomplete(
    client: TestClient, db: Session, robot: Robot, robot_token: str
) -> None:
    session = make_session(db, robot=robot, status="running")
    with linked_robot(client, robot_token) as controller:
        controller.send(telemetry(session.id, 0, 0))
        expect_ack(controller, "telemetry", 0)
        controller.send(summary(session.id, first_tick=0, last_tick=99, n_samples=100,
                                chunks=2, final_state="fault"))  # fmt: skip
        expect_ack(controller, "summary", 0)
        db.expire_all()
        row = db.get(TrainingSession, session.id)
        assert row is not None
        assert (row.status, row.telemetry_complete) == ("fault", False)
        # The missing chunk arrives late: the session is sealed complete after all.
        controller.send(telemetry(session.id, 1, 50))
        expect_ack(controller, "telemetry", 1)
    db.expire_all()
    assert db.get(TrainingSession, session.id).telemetry_complete is True  # type: ignore[union-attr]


def test_an_ended_session_keeps_its_first_end(
    client: TestClient, db: Session, robot: Robot, robot_token: str
) -> None:
    session = make_session(db, robot=robot, status="aborted")
    with linked_robot(client, robot_token) as controller:
        controller.send(state_event(session.id, 0, 10, "stopped", "running"))
        expect_ack(controller, "event", 0)
    db.expire_all()
    assert db.get(TrainingSession, session.id).status == "aborted"  # type: ignore[union-attr]


def test_a_summary_of_a_session_never_started_is_refused(
    client: TestClient, db: Session, robot: Robot, robot_token: str
) -> None:
    session = make_session(db, robot=robot)
    with linked_robot(client, robot_token) as controller:
        controller.send(summary(session.id, first_tick=0, last_tick=9, n_samples=10, chunks=1))
        expect_error(controller, "has not started")


# --- one link per robot, and lost links -------------------------------------------------------


def test_a_second_connection_of_the_robot_replaces_the_first(
    app: FastAPI, client: TestClient, robot: Robot, robot_token: str
) -> None:
    with linked_robot(client, robot_token) as first:
        first_link = hub_of(app).link(robot.id)
        with linked_robot(client, robot_token):
            with pytest.raises(WebSocketDisconnect) as closed:
                first.receive()
            assert closed.value.code == 4000
            assert hub_of(app).link(robot.id) is not first_link
            assert hub_of(app).is_online(robot.id)
        wait_for(lambda: not hub_of(app).is_online(robot.id))


def test_a_running_session_whose_robot_stays_offline_is_aborted_with_its_telemetry(
    app: FastAPI, client: TestClient, db: Session, robot: Robot, robot_token: str
) -> None:
    session = make_session(db, robot=robot, status="running")
    with linked_robot(client, robot_token) as controller:
        controller.send(telemetry(session.id, 0, 0))
        expect_ack(controller, "telemetry", 0)
    wait_for(lambda: hub_of(app).grace_pending(robot.id))

    def aborted() -> bool:
        db.expire_all()
        return db.get(TrainingSession, session.id).status == "aborted"  # type: ignore[union-attr]

    wait_for(aborted, timeout_s=GRACE_S + 3.0)
    row = db.get(TrainingSession, session.id)
    assert row is not None
    assert (row.n_samples, row.telemetry_complete) == (50, True)
    assert row.checksum is not None
    assert row.ended_at is not None


def test_a_robot_back_within_the_grace_period_keeps_its_session(
    app: FastAPI, client: TestClient, db: Session, robot: Robot, robot_token: str
) -> None:
    session = make_session(db, robot=robot, status="running")
    with linked_robot(client, robot_token):
        pass
    wait_for(lambda: hub_of(app).grace_pending(robot.id))
    with linked_robot(client, robot_token, state="paused", session_id=str(session.id)):
        assert not hub_of(app).grace_pending(robot.id)
        time.sleep(GRACE_S + 0.3)
        db.expire_all()
        assert db.get(TrainingSession, session.id).status == "running"  # type: ignore[union-attr]


def test_sessions_left_running_at_start_up_are_aborted_unless_their_robot_returns(
    app: FastAPI, db: Session, robot: Robot
) -> None:
    session = make_session(db, robot=robot, status="paused")
    with TestClient(app):

        def aborted() -> bool:
            db.expire_all()
            row = db.get(TrainingSession, session.id)
            return row is not None and row.status == "aborted"

        wait_for(aborted, timeout_s=GRACE_S + 3.0)
        # The lifespan disposes of the engine on exit: hand the connection back first.
        db.close()


def test_frames_that_arrive_together_are_stored_together_and_acked_cumulatively(
    client: TestClient, db: Session, robot: Robot, robot_token: str
) -> None:
    session = make_session(db, robot=robot, status="running")
    with linked_robot(client, robot_token) as controller:
        for seq in range(12):
            controller.send(telemetry(session.id, seq, seq * 50))
            if seq == 5:
                controller.send(telemetry(session.id, 5, 250, seed=9))  # other data, same seq
        controller.sync()
        acks = [message for message in controller.received if isinstance(message, Ack)]
        errors = [message for message in controller.received if isinstance(message, Error)]
    assert [error.reason for error in errors] == [
        error.reason for error in errors if "already stored with other data" in error.reason
    ]
    assert len(errors) == 1
    seqs = [ack.seq for ack in acks]
    assert seqs == sorted(seqs)
    assert seqs[-1] == 11
    count = db.scalar(sa.select(sa.func.count()).where(TelemetryChunk.session_id == session.id))
    assert count == 12


def test_the_group_commit_writer_shares_transactions_and_retries_alone_after_a_failure(
    app: FastAPI,
) -> None:
    release = threading.Event()

    class Job:
        def __init__(self, name: str, *, fail: bool = False, wait: bool = False) -> None:
            self.name, self.fail, self.wait = name, fail, wait

        def store(self, db: Session) -> str:
            if self.wait:
                release.wait(5.0)
            if self.fail:
                raise RuntimeError("the shared transaction fails")
            return self.name

        def answer(self, db: Session, stored: str) -> str:
            return f"shared {stored}"

        def alone(self) -> str:
            return f"alone {self.name}"

    writer = GroupCommitWriter(app.state.session_factory)
    try:
        first = writer.submit(Job("first", wait=True))
        time.sleep(0.1)  # the writer is now inside the first transaction
        waiting = [writer.submit(Job("ok")), writer.submit(Job("bad", fail=True))]
        release.set()
        assert first.result(timeout=5) == "shared first"
        assert [future.result(timeout=5) for future in waiting] == ["alone ok", "alone bad"]
        assert (writer.transactions, writer.jobs) == (2, 3)
    finally:
        writer.close()
