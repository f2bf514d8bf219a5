"""The controller as two processes (``loop_process=True``, the ``helrr controller`` default)
against a fake backend: a session end to end, the loop process killed (reported), the
companion killed (the loop stops the session under control and exits)."""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import pytest

from controller.device import DEFAULT_DEVICE_PATH
from controller.link.client import Backoff
from controller.link.messages import Start, Status
from controller.link.runner import ControllerApp, ControllerOptions
from controller.session import SafetyConfig, SessionSpec, TrajectorySpec
from controller.states import State
from tests.controller.link.fake_backend import TOKEN, FakeBackend, until

PERIOD_S = 0.01  # the machine is shared: 100 Hz keeps these real-time tests clear of overruns


def options(backend: FakeBackend, data_dir: Path, **overrides: Any) -> ControllerOptions:
    values: dict[str, Any] = {
        "device_path": DEFAULT_DEVICE_PATH, "backend_url": backend.url, "token": TOKEN,
        "data_dir": data_dir, "view_port": None, "period_s": PERIOD_S,
        "backoff": Backoff(initial_s=0.05, max_s=0.3), "seed": 3, "loop_process": True,
    }  # fmt: skip
    values.update(overrides)
    return ControllerOptions(**values)


def spec(session_id: str, duration_s: float = 1.0) -> SessionSpec:
    return SessionSpec(
        session_id=session_id, mode="motomed", trajectory=TrajectorySpec(kind="circle"),
        duration_s=duration_s, period_s=PERIOD_S,
        safety=SafetyConfig(max_missed_deadlines=20),
    )  # fmt: skip


def statuses(backend: FakeBackend) -> list[Status]:
    return [m for m in backend.received if isinstance(m, Status)]


@pytest.fixture
async def backend() -> AsyncIterator[FakeBackend]:
    fake = FakeBackend()
    await fake.start()
    yield fake
    await fake.stop()


def _gone(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return True
    return stat.rsplit(")", 1)[1].split()[0] in {"Z", "X"}


async def test_a_session_runs_with_the_loop_in_its_own_process(
    tmp_path: Path, backend: FakeBackend
) -> None:
    app = ControllerApp(options(backend, tmp_path))
    task = asyncio.create_task(app.run())
    try:
        await until(lambda: app.client is not None and app.client.connected
                    and app.loop.state is State.READY, 60.0)  # fmt: skip
        assert app.loop_process is not None and app.loop_process.pid != os.getpid()
        await backend.send(Start(request_id="r1", spec=spec("71", duration_s=2.0)))
        await until(lambda: "71" in backend.summaries, 30.0)
    finally:
        app.request_stop()
        status = await asyncio.wait_for(task, 30.0)
    assert status == 0
    summary = backend.summaries["71"].summary
    assert summary.final_state == "stopped"
    assert summary.distance_mm > 20.0  # the virtual patient pedals, in the loop's process
    assert sorted(backend.chunks["71"]) == list(range(summary.telemetry_chunks))
    assert backend.states("71")[-1] == "stopped"
    assert app.loop_process is not None and _gone(app.loop_process.pid or 0)


async def test_a_killed_loop_process_is_reported_to_the_backend_and_in_the_log(
    tmp_path: Path, backend: FakeBackend, caplog: pytest.LogCaptureFixture
) -> None:
    app = ControllerApp(options(backend, tmp_path))
    task = asyncio.create_task(app.run())
    try:
        await until(lambda: app.client is not None and app.client.connected
                    and app.loop.state is State.READY, 60.0)  # fmt: skip
        await backend.send(Start(request_id="r1", spec=spec("72", duration_s=60.0)))
        await until(lambda: "running" in backend.states("72"), 20.0)
        assert app.loop_process is not None and app.loop_process.pid is not None
        os.kill(app.loop_process.pid, signal.SIGKILL)
        status = await asyncio.wait_for(task, 30.0)
    finally:
        if not task.done():
            app.request_stop()
            await asyncio.wait_for(task, 30.0)
    assert status == 1
    assert any("control loop process" in r.message and "SIGKILL" in r.message
               for r in caplog.records if r.levelname == "ERROR")  # fmt: skip
    summary = backend.summaries["72"].summary
    assert summary.final_state == "aborted"
    assert "control loop process" in summary.reason and "died" in summary.reason
    assert statuses(backend)[-1].state == "fault"


def _die_with_parent() -> None:
    ctypes.CDLL(None).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


async def test_a_killed_companion_makes_the_loop_stop_the_session_and_exit(
    tmp_path: Path, backend: FakeBackend
) -> None:
    log_path = tmp_path / "controller.log"
    env = {**os.environ, "HELRR_ROBOT_TOKEN": TOKEN}
    with log_path.open("wb") as log:
        companion = subprocess.Popen(
            [sys.executable, "-m", "helrr", "controller", "--device", str(DEFAULT_DEVICE_PATH),
             "--backend", backend.url, "--no-view", "--data-dir", str(tmp_path / "data"),
             "--period", str(PERIOD_S), "--no-realtime", "--spin", "0.001"],
            stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True,
            preexec_fn=_die_with_parent,  # noqa: PLW1509 - prctl only, before exec
        )  # fmt: skip
    loop_pid: int | None = None
    try:
        await until(lambda: any(s.state == "ready" for s in statuses(backend)), 60.0)
        match = re.search(r"control loop in process (\d+)", log_path.read_text())
        assert match is not None
        loop_pid = int(match.group(1))
        await backend.send(Start(request_id="r1", spec=spec("73", duration_s=60.0)))
        await until(lambda: "running" in backend.states("73"), 20.0)
        companion.kill()
        companion.wait(10.0)
        await until(lambda: _gone(loop_pid or 0), 20.0)
        text = log_path.read_text()
        assert "the companion process (pid" in text
        assert "stopping session 73 under control" in text
        assert re.search(r"session 73 closed \(safe stop: shutdown\)", text), text[-3000:]
        assert "loop process ends" in text
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(companion.pid, signal.SIGKILL)
        if companion.poll() is None:
            companion.wait(10.0)
        deadline = time.monotonic() + 5.0
        while loop_pid is not None and not _gone(loop_pid) and time.monotonic() < deadline:
            await asyncio.sleep(0.05)


async def test_a_stop_request_ends_the_session_as_a_shutdown_and_then_the_loop_process(
    tmp_path: Path, backend: FakeBackend
) -> None:
    app = ControllerApp(options(backend, tmp_path))
    task = asyncio.create_task(app.run())
    try:
        await until(lambda: app.client is not None and app.client.connected
                    and app.loop.state is State.READY, 60.0)  # fmt: skip
        await backend.send(Start(request_id="r1", spec=spec("74", duration_s=60.0)))
        await until(lambda: "running" in backend.states("74"), 20.0)
    finally:
        app.request_stop("SIGTERM")
        status = await asyncio.wait_for(task, 30.0)
    assert status == 0
    summary = backend.summaries["74"].summary
    assert summary.reason == "safe stop: shutdown"
    assert backend.states("74")[-1] == "stopped"
    assert app.loop_process is not None and _gone(app.loop_process.pid or 0)
