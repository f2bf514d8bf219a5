"""Live streams to browsers: authentication on the handshake, decimated telemetry, events and
status, per-client bounded queues, and the Redis fan-out between two app instances."""

from __future__ import annotations

import json
import os
import secrets
import socket
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session
from starlette.websockets import WebSocketDisconnect

from backend.app import create_app
from backend.link.hub import INTEREST_CHANNEL, INTEREST_TTL_S, LinkHub
from backend.link.live import (
    ClientQueue,
    LiveFanOut,
    live_every,
    session_channel,
    telemetry_message,
)
from backend.models import Robot
from backend.settings import Settings
from controller.telemetry import COLUMN_NAMES
from tests.backend.conftest import FakeClock, UserClient, login_client, make_test_settings
from tests.backend.link_support import (
    linked_robot,
    safety_event,
    state_event,
    summary,
    telemetry,
)
from tests.factories import DEFAULT_PASSWORD, make_robot, make_session, make_user

REDIS_HOST = ("127.0.0.1", 6379)


def receive_json(websocket: Any) -> dict[str, Any]:
    message: dict[str, Any] = json.loads(websocket.receive_text())
    return message


def receive_until(websocket: Any, kind: str, limit: int = 50) -> dict[str, Any]:
    for _ in range(limit):
        message = receive_json(websocket)
        if message["type"] == kind:
            return message
    raise AssertionError(f"no {kind} message within {limit}")


def refusal(user_client: TestClient, url: str, **kwargs: Any) -> WebSocketDisconnect:
    with (
        user_client.websocket_connect(url, **kwargs) as websocket,
        pytest.raises(WebSocketDisconnect) as refused,
    ):
        websocket.receive_text()
    return refused.value


# --- pure parts ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("period_s", "every", "rate_hz"), [(0.002, 9, 55.6), (0.005, 4, 50.0), (0.01, 2, 50.0)]
)
def test_live_decimation_stays_at_or_below_60_hz(
    period_s: float, every: int, rate_hz: float
) -> None:
    assert live_every(period_s) == every
    assert 1.0 / (period_s * every) == pytest.approx(rate_hz, abs=0.05)
    assert 1.0 / (period_s * every) <= 60.0
    with pytest.raises(ValueError, match="period_s"):
        live_every(0.0)


def test_a_telemetry_message_keeps_the_ticks_on_the_grid_and_sends_nan_as_null() -> None:
    ticks = np.arange(100, 150, dtype=np.int64)
    columns = {name: np.zeros(50) for name in COLUMN_NAMES}
    columns["tick"] = ticks
    columns["mcf_raw_n"] = np.where(ticks == 117, np.nan, 1.5)
    message = telemetry_message(session_id=3, seq=2, columns=columns, period_s=0.002, every=9)
    assert message is not None
    assert message["columns"]["tick"] == [108, 117, 126, 135, 144]
    assert message["columns"]["mcf_raw_n"] == [1.5, None, 1.5, 1.5, 1.5]
    assert set(message["columns"]) == set(COLUMN_NAMES)
    assert message["n_samples"] == 5
    json.dumps(message, allow_nan=False)
    short = {name: values[:5] for name, values in columns.items()}
    assert telemetry_message(session_id=3, seq=2, columns=short, period_s=0.002, every=9) is None


def test_a_full_client_queue_drops_its_oldest_messages_and_counts_them() -> None:
    fanout = LiveFanOut()
    slow = fanout.subscribe("session.1", maxlen=4)
    fast = fanout.subscribe("session.1", maxlen=100)
    other = fanout.subscribe("session.2")
    started = time.perf_counter()
    for index in range(10):
        fanout.deliver("session.1", str(index))
    assert time.perf_counter() - started < 0.05
    assert (len(slow), slow.dropped, slow.take_dropped(), slow.take_dropped()) == (4, 6, 6, 0)
    assert [slow.get_nowait() for _ in range(4)] == ["6", "7", "8", "9"]
    assert len(fast) == 10 and fast.dropped == 0
    assert len(other) == 0
    fanout.unsubscribe("session.1", slow)
    fanout.unsubscribe("session.1", fast)
    assert fanout.subscribers("session.1") == 0
    with pytest.raises(ValueError, match="maxlen"):
        ClientQueue(0)


# --- the session stream ----------------------------------------------------------------------


def test_a_browser_sees_a_running_sessions_telemetry_events_and_end(
    client: TestClient,
    therapist_client: UserClient,
    db: Session,
    robot: Robot,
    robot_token: str,
) -> None:
    session = make_session(db, robot=robot)
    with (
        linked_robot(client, robot_token) as controller,
        therapist_client.websocket_connect(f"/api/v1/sessions/{session.id}/live") as browser,
    ):
        hello = receive_json(browser)
        assert hello["type"] == "hello"
        assert hello["session"]["id"] == session.id
        assert hello["session"]["status"] == "planned"
        assert hello["session"]["robot_online"] is True
        assert hello["robot"]["online"] is True
        assert (hello["every"], hello["columns"]) == (9, list(COLUMN_NAMES))

        controller.send(state_event(session.id, 0, 0, "running", "ready"))
        assert receive_until(browser, "event")["event"]["state"] == "running"
        assert receive_until(browser, "session")["status"] == "running"
        controller.send(telemetry(session.id, 0, 0))
        first = receive_until(browser, "telemetry")
        assert first["columns"]["tick"] == [0, 9, 18, 27, 36, 45]
        assert first["seq"] == 0
        assert len(first["columns"]["mcf_raw_n"]) == 6
        controller.send(telemetry(session.id, 1, 50))
        assert receive_until(browser, "telemetry")["columns"]["tick"] == [54, 63, 72, 81, 90, 99]
        controller.send(telemetry(session.id, 1, 50))  # a resend is not streamed again
        controller.send(safety_event(session.id, 1, 70))
        safety = receive_until(browser, "event")
        assert safety["event"]["safety"]["kind"] == "spasm"
        # The plain words come with it (controller.safety_texts), the code stays in the event.
        assert safety["text"]["title"] == "Spasm detected"
        assert "resumes" in safety["text"]["happened"] and safety["text"]["todo"]
        controller.send(summary(session.id, first_tick=0, last_tick=99, n_samples=100, chunks=2))
        end = receive_until(browser, "session")
        assert (end["status"], end["telemetry_complete"], end["n_samples"]) == (
            "completed",
            True,
            100,
        )


def test_the_browser_hears_when_the_robot_goes_offline_and_comes_back(
    *,
    app: FastAPI,
    client: TestClient,
    therapist_client: UserClient,
    db: Session,
    robot: Robot,
    robot_token: str,
) -> None:
    session = make_session(db, robot=robot, status="running")
    with therapist_client.websocket_connect(f"/api/v1/sessions/{session.id}/live") as browser:
        assert receive_json(browser)["session"]["robot_online"] is False
        with linked_robot(client, robot_token):
            pass
        lost = receive_until(browser, "robot")
        assert lost["online"] is False
        assert lost["grace_s"] == app.state.settings.link_grace_s
        assert "abort_at" in lost
        with linked_robot(client, robot_token, state="paused", session_id=str(session.id)):
            back = receive_until(browser, "robot")
            assert back["online"] is True


def test_the_robots_stream_lists_every_robot_and_follows_their_status(
    client: TestClient, researcher_client: UserClient, db: Session, robot: Robot, robot_token: str
) -> None:
    with researcher_client.websocket_connect("/api/v1/robots/live") as browser:
        hello = receive_json(browser)
        assert hello["robots"] == [
            {"type": "robot", "robot_id": robot.id, "name": robot.name, "online": False}
        ]
        with linked_robot(client, robot_token, view_port=9100):
            online = receive_until(browser, "robot")
            assert (online["robot_id"], online["online"], online["view_port"]) == (
                robot.id,
                True,
                9100,
            )
        for _ in range(10):
            presence = receive_until(browser, "robot")
            if not presence["online"]:
                break
        assert presence == {
            "type": "robot", "robot_id": robot.id, "name": robot.name, "online": False,
            "worker": presence["worker"], "state": None, "session_id": None,
            "software_version": "0.1.0-test", "view_port": None, "connected_at": None,
            "status": None, "cause": None,
        }  # fmt: skip
        browser.send_text('{"type": "ping"}')
        assert receive_until(browser, "pong") == {"type": "pong"}


def test_the_robots_stream_pushes_a_latch_with_its_cause_its_reset_and_session_changes(
    client: TestClient, therapist_client: UserClient, db: Session, robot: Robot, robot_token: str
) -> None:
    session = make_session(db, robot=robot)
    with (
        therapist_client.websocket_connect("/api/v1/robots/live") as browser,
        linked_robot(client, robot_token) as controller,
    ):
        receive_json(browser)
        assert receive_until(browser, "robot")["cause"] is None
        # A fault in a session: the safety event names the cause, the state event latches it.
        controller.send(state_event(session.id, 0, 0, "running", "ready"))
        assert receive_until(browser, "session")["status"] == "running"
        controller.send(safety_event(session.id, 1, 40, kind="force_spike"))
        controller.send(state_event(session.id, 2, 41, "fault", "running"))
        while (latched := receive_until(browser, "robot"))["state"] != "fault":
            pass
        assert latched["cause"]["state"] == "fault"
        assert latched["cause"]["kind"] == "force_spike"
        assert latched["cause"]["session_id"] == str(session.id)
        ended = receive_until(browser, "session")
        assert (ended["session_id"], ended["status"]) == (session.id, "fault")
        # The reset (a state event outside any session) clears it at once.
        controller.send(state_event(None, 3, 50, "idle", "fault"))
        while (reset := receive_until(browser, "robot"))["state"] != "idle":
            pass
        assert reset["cause"] is None


def test_live_handshakes_need_a_sign_in_a_good_origin_and_a_real_session(
    client: TestClient, therapist_client: UserClient, db: Session
) -> None:
    session = make_session(db)
    anonymous = refusal(client, f"/api/v1/sessions/{session.id}/live")
    assert anonymous.code == 1008
    assert "authentication required" in anonymous.reason
    assert refusal(client, "/api/v1/robots/live").code == 1008
    foreign = refusal(
        therapist_client,
        f"/api/v1/sessions/{session.id}/live",
        headers={"Origin": "https://evil.example"},
    )
    assert (foreign.code, foreign.reason) == (1008, "WebSocket origin not allowed")
    missing = refusal(therapist_client, "/api/v1/sessions/999999/live")
    assert (missing.code, missing.reason) == (1008, "no session with id 999999")
    bad = refusal(therapist_client, "/api/v1/sessions/abc/live")
    assert bad.code == 1008 and "positive integer" in bad.reason
    with therapist_client.websocket_connect(
        f"/api/v1/sessions/{session.id}/live", headers={"Origin": "http://testserver"}
    ) as browser:
        assert receive_json(browser)["type"] == "hello"


def test_a_stream_is_closed_when_its_sign_in_ends(
    monkeypatch: pytest.MonkeyPatch, app: FastAPI, db: Session
) -> None:
    monkeypatch.setattr("backend.api.routes.live.REVALIDATE_S", 0.2)
    user = make_user(db, role="therapist")
    session = make_session(db)
    with (
        login_client(app, user) as browser_client,
        browser_client.websocket_connect(f"/api/v1/sessions/{session.id}/live") as browser,
    ):
        assert receive_json(browser)["type"] == "hello"
        assert browser_client.post("/api/v1/auth/logout").status_code in (200, 204)
        with pytest.raises(WebSocketDisconnect) as closed:
            receive_until(browser, "never")
    assert closed.value.code == 1008
    assert "sign in again" in closed.value.reason


# --- Redis: two workers share the streams and the commands ----------------------------------


def redis_reachable() -> bool:
    try:
        with socket.create_connection(REDIS_HOST, timeout=0.5):
            return True
    except OSError:
        return False


@pytest.fixture
def redis_url() -> str:
    if not redis_reachable():
        if os.environ.get("CI"):
            pytest.fail("CI must run the Redis fan-out test, but Redis at 127.0.0.1:6379 is down")
        pytest.skip("Redis is not reachable at 127.0.0.1:6379")
    return "redis://127.0.0.1:6379/0"


@pytest.fixture
def redis_settings(tmp_path: os.PathLike[str], db_url: str, redis_url: str) -> Settings:
    return make_test_settings(
        os.path.join(tmp_path, "data"),
        db_url,
        redis_url=redis_url,
        redis_prefix=f"helrr-test-{secrets.token_hex(6)}",
        link_command_timeout_s=3.0,
    )


@pytest.fixture
def two_workers(redis_settings: Settings, clock: FakeClock) -> Iterator[tuple[FastAPI, FastAPI]]:
    first = create_app(redis_settings, clock=clock)
    second = create_app(redis_settings, clock=clock)
    yield first, second
    first.state.engine.dispose()
    second.state.engine.dispose()


def test_two_workers_share_live_streams_and_commands_through_redis(
    two_workers: tuple[FastAPI, FastAPI], robot_token: str
) -> None:
    robot_worker, browser_worker = two_workers
    with browser_worker.state.session_factory() as db:
        robot = make_robot(db, token=robot_token)
        user = make_user(db, role="therapist")
        session = make_session(db, robot=robot, therapist=user)  # on the subject's care team
        robot_id, robot_name, session_id = robot.id, robot.name, session.id
    with (
        TestClient(robot_worker) as robot_side,
        login_client(browser_worker, user, DEFAULT_PASSWORD) as therapist,
        linked_robot(robot_side, robot_token, serve=True) as controller,
        therapist.websocket_connect(f"/api/v1/sessions/{session_id}/live") as browser,
    ):
        assert browser_worker.state.link_hub.link(robot_id) is None
        deadline = time.monotonic() + 5.0
        while not browser_worker.state.link_hub.is_online(robot_id):
            assert time.monotonic() < deadline, "the second worker never saw the robot online"
            time.sleep(0.05)
        assert receive_json(browser)["type"] == "hello"
        started = therapist.post(f"/api/v1/sessions/{session_id}/start")
        assert started.status_code == 200, started.text
        assert started.json()["session"]["status"] == "running"
        assert started.json()["robot_state"] == "running"
        controller.send(telemetry(session_id, 0, 0))
        streamed = receive_until(browser, "telemetry")
        assert streamed["columns"]["tick"] == [0, 9, 18, 27, 36, 45]
        links = therapist.get("/api/v1/link/robots").json()["items"]
        assert [(item["name"], item["online"]) for item in links] == [(robot_name, True)]


# --- Viewer interest: a link worker builds live telemetry only for watched sessions ----------


class _RecordingBroker:
    """A distributed broker that keeps what is published (nothing crosses processes)."""

    distributed = True

    def __init__(self) -> None:
        self.published: list[tuple[str, dict[str, Any]]] = []

    def publish_nowait(self, channel: str, text: str) -> None:
        self.published.append((channel, json.loads(text)))


def test_a_link_worker_builds_live_telemetry_only_while_another_worker_watches(
    app: FastAPI,
) -> None:
    def hub_named(worker_id: str) -> tuple[LinkHub, _RecordingBroker]:
        hub = LinkHub(settings=app.state.settings, session_factory=app.state.session_factory,
                      clock=app.state.clock, worker_id=worker_id)  # fmt: skip
        broker = _RecordingBroker()
        hub.broker = broker  # type: ignore[assignment]
        return hub, broker

    link_worker, _ = hub_named("link-0")
    api, api_broker = hub_named("api")
    assert not link_worker.has_viewers(7)
    queue = api.live.subscribe(session_channel(7))
    channel, said = api_broker.published[-1]
    assert (channel, said["sessions"]) == (INTEREST_CHANNEL, [7])
    link_worker._dispatch(channel, json.dumps(said))
    assert link_worker.has_viewers(7)
    assert not link_worker.has_viewers(8)
    # Said long ago and not repeated (the API process died): forgotten.
    sessions, heard = link_worker._interest["api"]
    link_worker._interest["api"] = (sessions, heard - INTEREST_TTL_S - 1)
    assert not link_worker.has_viewers(7)
    link_worker._dispatch(channel, json.dumps(said))
    api.live.unsubscribe(session_channel(7), queue)
    channel, said = api_broker.published[-1]
    assert said["sessions"] == []
    link_worker._dispatch(channel, json.dumps(said))
    assert not link_worker.has_viewers(7)
    # A worker that starts asks; a worker with viewers answers.
    api.live.subscribe(session_channel(9))
    before = len(api_broker.published)
    api._dispatch(INTEREST_CHANNEL, json.dumps({"type": "interest_query", "worker": "link-1"}))
    assert api_broker.published[before:] == [
        (INTEREST_CHANNEL, {"type": "interest", "worker": "api", "sessions": [9]})
    ]
