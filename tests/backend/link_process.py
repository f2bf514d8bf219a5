"""Test support: ``helrr serve`` as a real process (API plus link workers) on a temporary SQLite
database, and a streaming robot that keeps what is not acknowledged and resends it after a
reconnect, as the controller's journal does."""

from __future__ import annotations

import asyncio
import base64
import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import sqlalchemy as sa
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed, InvalidHandshake

from backend.api.routes.robots import register_robot
from backend.db import make_engine, make_session_factory, upgrade_database
from backend.link.worker import die_with_parent
from backend.models import Subject, TelemetryChunk, TrainingSession, User
from controller.device import load_default_device
from controller.link.messages import PROTOCOL_VERSION
from controller.telemetry import TELEMETRY_COLUMNS

CHUNK_SAMPLES = 50
CHUNK_PERIOD_S = 0.1


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def wait_for(condition: Callable[[], Any], timeout_s: float, what: str) -> Any:
    deadline = time.monotonic() + timeout_s
    last: Exception | None = None
    while time.monotonic() < deadline:
        try:
            value = condition()
        except (httpx.HTTPError, OSError, KeyError, ValueError) as exc:
            last, value = exc, None
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"{what}: not within {timeout_s:g} s (last error: {last})")


def prepare_running_sessions(url: str, n_robots: int) -> list[tuple[str, int]]:
    """Robots, each with a running session: (robot token, session id)."""
    upgrade_database(url)
    engine = make_engine(url)
    pairs: list[tuple[str, int]] = []
    try:
        with make_session_factory(engine)() as db:
            stamp = time.monotonic_ns()
            therapist = User(username=f"t{stamp}", password_hash="!", role="therapist")
            subject = Subject(code=f"S-{stamp}")
            db.add_all([therapist, subject])
            db.flush()
            for index in range(n_robots):
                robot, token = register_robot(db=db, name=f"r-{stamp}-{index}")
                row = TrainingSession(
                    subject_id=subject.id, robot_id=robot.id, therapist_id=therapist.id,
                    mode="motomed", trajectory={"kind": "circle"}, direction="ccw",
                    program={"period_s": 0.002}, params_at_start={}, params_current={},
                    duration_target_s=600.0, status="running", synthetic=True,
                )  # fmt: skip
                db.add(row)
                db.flush()
                pairs.append((token, row.id))
            db.commit()
    finally:
        engine.dispose()
    return pairs


def stored_seqs(url: str, session_id: int) -> list[int]:
    engine = make_engine(url)
    try:
        with engine.connect() as connection:
            return list(
                connection.scalars(
                    sa.select(TelemetryChunk.seq)
                    .where(TelemetryChunk.session_id == session_id)
                    .order_by(TelemetryChunk.seq)
                )
            )
    finally:
        engine.dispose()


class ServeProcess:
    """``helrr serve`` with its link workers; stopped with the test, and with pytest (the
    kernel's parent-death signal) when pytest itself is killed."""

    def __init__(self, directory: Path, *, link_workers: int = 1) -> None:
        self.directory = directory
        self.db_url = f"sqlite:///{directory / 'helrr.db'}"
        self.port = free_port()
        self.link_port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        # Without link workers (--link-workers 0) the link is the API process's, as it was.
        link_port = self.link_port if link_workers else self.port
        self.link_ws = f"ws://127.0.0.1:{link_port}/api/v1/robot/link"
        self.link_workers = link_workers
        self.env = {**os.environ, "HELRR_DATA_DIR": str(directory), "DATABASE_URL": self.db_url,
                    "HELRR_ENVIRONMENT": "development"}  # fmt: skip
        self.env.pop("REDIS_URL", None)
        self.process: subprocess.Popen[bytes] | None = None
        self.log_path = directory / "serve.log"

    def start(self) -> None:
        log = self.log_path.open("ab")
        self.process = subprocess.Popen(
            [sys.executable, "-m", "helrr", "serve", "--port", str(self.port),
             "--link-port", str(self.link_port), "--link-workers", str(self.link_workers)],
            env=self.env, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            preexec_fn=die_with_parent,  # noqa: PLW1509 - nothing but one prctl call
        )  # fmt: skip
        log.close()
        wait_for(self._api_up, 90.0, "helrr serve answers /health")
        if self.link_workers:
            wait_for(self._link_up, 90.0, "the link worker answers /health")

    def _api_up(self) -> bool:
        assert self.process is not None
        if self.process.poll() is not None:
            raise AssertionError(f"helrr serve exited: {self.log_path.read_text()[-3000:]}")
        return httpx.get(f"{self.url}/api/v1/health", timeout=2).status_code == 200

    def _link_up(self) -> bool:
        url = f"http://127.0.0.1:{self.link_port}/api/v1/health"
        return httpx.get(url, timeout=2).json()["role"] == "link"

    def health(self) -> dict[str, Any]:
        data: dict[str, Any] = httpx.get(f"{self.url}/api/v1/health", timeout=10).json()
        return data

    def freeze(self) -> None:
        assert self.process is not None
        self.process.send_signal(signal.SIGSTOP)

    def thaw(self) -> None:
        assert self.process is not None
        self.process.send_signal(signal.SIGCONT)

    def stop(self) -> None:
        if self.process is None or self.process.poll() is not None:
            return
        self.thaw()
        self.process.terminate()
        try:
            self.process.wait(30)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()


def _hello() -> str:
    device = load_default_device().to_dict()
    return json.dumps(
        {"type": "hello", "protocol_version": PROTOCOL_VERSION, "software_version": "test",
         "state": "running",
         "device": {"name": device["name"], "version": device["version"], "driver": "sim",
                    "geometry": device["geometry"], "limits": device["limits"]}}
    )  # fmt: skip


def telemetry_frame(session_id: int, seq: int) -> str:
    first_tick = seq * CHUNK_SAMPLES
    ticks = np.arange(first_tick, first_tick + CHUNK_SAMPLES, dtype="<i8")
    columns: dict[str, str] = {}
    for column in TELEMETRY_COLUMNS:
        if column.name == "tick":
            values = ticks
        elif column.name == "t_s":
            values = (ticks * 0.002).astype("<f8")
        else:
            values = np.full(CHUNK_SAMPLES, seq % 7, dtype=column.dtype)
        columns[column.name] = base64.b64encode(values.tobytes()).decode("ascii")
    return json.dumps(
        {"type": "telemetry", "session_id": str(session_id), "seq": seq,
         "first_tick": first_tick, "n_samples": CHUNK_SAMPLES, "columns": columns}
    )  # fmt: skip


@dataclass
class JournalRobot:
    """Streams a chunk every 100 ms; what is not acknowledged is resent after a reconnect."""

    url: str
    token: str
    session_id: int
    sent: int = 0
    acked: int = -1
    ack_times: list[tuple[float, int]] = field(default_factory=list)
    connections: int = 0
    stop: bool = False

    async def run(self, duration_s: float) -> None:
        started = time.monotonic()
        while True:
            try:
                await self._connected(started, duration_s)
                return
            except (ConnectionClosed, OSError, InvalidHandshake, TimeoutError):
                await asyncio.sleep(0.2)

    async def _connected(self, started: float, duration_s: float) -> None:
        async with connect(
            self.url, additional_headers={"Authorization": f"Bearer {self.token}"},
            open_timeout=10, max_size=2**22,
        ) as websocket:  # fmt: skip
            self.connections += 1
            await websocket.send(_hello())
            reader = asyncio.create_task(self._read(websocket))
            try:
                for seq in range(self.acked + 1, self.sent):  # the journal's resend
                    await websocket.send(telemetry_frame(self.session_id, seq))
                while not self.stop and time.monotonic() - started < duration_s:
                    due = started + self.sent * CHUNK_PERIOD_S
                    await asyncio.sleep(max(0.0, due - time.monotonic()))
                    await websocket.send(telemetry_frame(self.session_id, self.sent))
                    self.sent += 1
                while self.acked < self.sent - 1:
                    if reader.done():
                        reader.result()
                        raise ConnectionClosed(None, None)
                    await asyncio.sleep(0.05)
            finally:
                reader.cancel()
                with contextlib.suppress(asyncio.CancelledError, ConnectionClosed):
                    await reader

    async def _read(self, websocket: Any) -> None:
        async for frame in websocket:
            message = json.loads(frame)
            if message.get("type") == "ack" and message.get("stream") == "telemetry":
                self.acked = max(self.acked, int(message["seq"]))
                self.ack_times.append((time.monotonic(), self.acked))
