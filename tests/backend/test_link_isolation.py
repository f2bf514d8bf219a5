"""The robot link runs in link worker processes apart from the API (``helrr serve``): API load
can never hold up a robot's frames or acks, and a dead link worker is restarted without losing
a chunk (the robot resends what was not acknowledged, as the controller's journal does).

These start real processes; they assert what happens, never how fast (timing is bench/'s:
``bench/bench_api_under_load.py``)."""

from __future__ import annotations

import asyncio
import os
import signal
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from tests.backend.link_process import (
    JournalRobot,
    ServeProcess,
    prepare_running_sessions,
    stored_seqs,
    wait_for,
)

WAIT_S = 90.0
"""Generous: a shared 2-core machine may be slow, never wrong."""


async def until(condition: Callable[[], bool], what: str, timeout_s: float = WAIT_S) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not within {timeout_s:g} s")
        await asyncio.sleep(0.05)


def _state(pid: int) -> str:
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]


@pytest.fixture
def serve(tmp_path: Path) -> ServeProcess:
    return ServeProcess(tmp_path)


def test_acks_keep_flowing_while_the_api_process_gets_no_cpu_at_all(serve: ServeProcess) -> None:
    # The limit of "any amount of API traffic": the API process stopped outright (SIGSTOP).
    # With the link in the API process (as before the link workers) not one ack would come.
    ((token, session_id),) = prepare_running_sessions(serve.db_url, 1)
    try:
        serve.start()
        robot = JournalRobot(serve.link_ws, token, session_id)
        assert serve.process is not None
        api_pid = serve.process.pid

        async def scenario() -> int:
            task = asyncio.create_task(robot.run(duration_s=600))
            await until(lambda: robot.acked >= 2, "the first acks")
            serve.freeze()
            try:
                await until(lambda: _state(api_pid) == "T", "the API process stopped", 10)
                sent_when_frozen = robot.sent
                await until(
                    lambda: robot.acked >= sent_when_frozen + 20,
                    "20 chunks sent after the API stopped acknowledged",
                )
                assert _state(api_pid) == "T", "the API process ran meanwhile"
                acked_while_frozen = robot.acked - sent_when_frozen + 1
            finally:
                serve.thaw()
            robot.stop = True
            await asyncio.wait_for(task, WAIT_S)
            return acked_while_frozen

        acked_while_frozen = asyncio.run(scenario())
        assert acked_while_frozen >= 20
        assert robot.connections == 1, "the link never dropped"
        assert stored_seqs(serve.db_url, session_id) == list(range(robot.sent))
    finally:
        serve.stop()


def test_a_killed_link_worker_is_restarted_and_nothing_is_lost(serve: ServeProcess) -> None:
    ((token, session_id),) = prepare_running_sessions(serve.db_url, 1)
    try:
        serve.start()
        (worker,) = serve.health()["link_workers"]
        assert worker["alive"] and worker["restarts"] == 0
        robot = JournalRobot(serve.link_ws, token, session_id)

        async def scenario() -> None:
            task = asyncio.create_task(robot.run(duration_s=600))
            await until(lambda: robot.acked >= 5, "the first acks")
            os.kill(worker["pid"], signal.SIGKILL)
            await asyncio.to_thread(
                wait_for,
                lambda: (
                    (w := serve.health()["link_workers"][0])["restarts"] == 1
                    and w["alive"]
                    and w["last_exit"] == -signal.SIGKILL
                ),
                WAIT_S,
                "the supervisor reports the worker restarted",
            )
            await until(lambda: robot.connections >= 2, "the robot reconnected")
            resumed_from = robot.sent
            await until(lambda: robot.acked >= resumed_from + 5, "acks after the restart")
            robot.stop = True
            await asyncio.wait_for(task, WAIT_S)

        asyncio.run(scenario())
        assert serve.health()["status"] == "ok"
        assert stored_seqs(serve.db_url, session_id) == list(range(robot.sent))
        log = serve.log_path.read_text()
        assert "link worker 0" in log and "exited with status -9" in log
    finally:
        serve.stop()
