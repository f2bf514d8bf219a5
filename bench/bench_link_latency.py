"""Tick → browser latency of live telemetry, with the 3-D view open and a browser on it.

    .venv/bin/python bench/bench_link_latency.py [--seconds 20] [--period-ms 2] [--no-view]
                                                 [--realtime]

The backend runs as ``helrr serve`` (SQLite in a temporary directory) in a process of its own;
the controller (``ControllerApp``: simulated robot with its virtual patient, journal, link
client, and the viser view in its own process) runs in this process; two browsers run as
processes of their own: one on the backend's live session stream (``/api/v1/sessions/{id}/live``,
signed in with the session cookie, like the web UI), one on the viser view (reading every frame
viser sends, like its page). A MOTomed session is started through the API and runs for
``--seconds``.

For each live ``telemetry`` message the browser received it prints the age of the newest and of
the oldest sample in it: from the tick's deadline on the control loop's grid to the moment the
browser had the message, p50 / p99 / max in ms over every message. All processes read the same
CLOCK_MONOTONIC. The newest sample's age is what the path adds (journal fsync, link, ingest,
fan-out); the oldest adds the ~100 ms a telemetry chunk collects before it is sent.

``bench_link_jitter.py`` reuses the rig defined here.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import os
import platform
import re
import secrets
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from controller.device import DEFAULT_DEVICE_PATH
from controller.kinematics import Vec3
from controller.link.client import Backoff
from controller.link.runner import ControllerApp, ControllerOptions
from controller.loop import ControlLoop
from controller.robot.base import Robot, RobotState
from controller.session import SafetyConfig

HELRR = str(Path(sys.executable).with_name("helrr"))
PASSWORD = "bench-" + secrets.token_urlsafe(12)


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


_LAUNCHER = (
    "import os, sys; os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0)); "
    "os.execv(sys.executable, [sys.executable, *sys.argv[1:]])"
)


def machine_line() -> str:
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    return (f"machine: {platform.platform()}, {os.cpu_count()} CPUs, Python "
            f"{platform.python_version()}, load average {load}")  # fmt: skip


class StampedRobot:
    """Wraps the app's robot: notes when each tick reads it, its lateness after the tick's
    deadline, and the deadline of the session's tick 0."""

    def __init__(self, robot: Robot) -> None:
        self.robot = robot
        self.loop: ControlLoop | None = None
        self.stamps: list[float] = []
        self.late: list[float] = []
        self.recording = False
        self.session_t0: float | None = None

    def __getattr__(self, name: str) -> Any:  # emergency_halt, close, place …
        return getattr(self.robot, name)

    async def read(self) -> RobotState:
        now = time.monotonic()
        loop = self.loop
        if loop is not None:
            if self.session_t0 is None and loop.session_id is not None:
                # The session began during the previous tick: that tick is its tick 0.
                self.session_t0 = loop.deadline_s(loop.tick - 1)
            if self.recording:
                self.stamps.append(now)
                self.late.append(now - loop.deadline_s(loop.tick))
        return await self.robot.read()

    async def command(self, velocities_mm_s: Vec3) -> None:
        await self.robot.command(velocities_mm_s)

    async def enable(self) -> None:
        await self.robot.enable()

    async def disable(self) -> None:
        await self.robot.disable()

    async def estop(self) -> None:
        await self.robot.estop()


class Backend:
    """``helrr serve`` in a temporary directory, with a therapist and a registered robot."""

    def __init__(self, directory: Path) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.env = {
            **os.environ, "HELRR_DATA_DIR": str(directory / "backend"),
            "DATABASE_URL": f"sqlite:///{directory / 'helrr.db'}",
            "HELRR_SECRET_KEY": secrets.token_urlsafe(48), "HELRR_ARGON2_TIME_COST": "1",
            "HELRR_ARGON2_MEMORY_KIB": "8", "HELRR_ARGON2_PARALLELISM": "1",
        }  # fmt: skip
        self._run("db", "upgrade")
        self._run("user", "create", "--username", "bench", "--role", "therapist",
                  "--password-stdin", stdin=PASSWORD + "\n")  # fmt: skip
        out = self._run("robot", "register", "bench-robot")
        token = re.search(r"robot token \(shown once\): (\S+)", out)
        robot = re.search(r"\(id (\d+)\)", out)
        assert token and robot, out
        self.robot_token = token.group(1)
        self.robot_id = int(robot.group(1))
        self.log = (directory / "backend.log").open("wb")
        self.process = subprocess.Popen([HELRR, "serve", "--port", str(self.port)], env=self.env,
                                        stdout=self.log, stderr=subprocess.STDOUT)  # fmt: skip
        wait(lambda: httpx.get(f"{self.url}/api/v1/health").status_code == 200, 60.0)
        self.http = httpx.Client(base_url=f"{self.url}/api/v1", timeout=30.0)
        response = self.http.post("/auth/login", json={"username": "bench", "password": PASSWORD})
        response.raise_for_status()
        self.http.headers["X-CSRF-Token"] = self.http.cookies["helrr_csrf"]
        self.cookie = self.http.cookies["helrr_session"]

    def _run(self, *args: str, stdin: str | None = None) -> str:
        done = subprocess.run([HELRR, *args], env=self.env, input=stdin, capture_output=True,
                              text=True, check=True)  # fmt: skip
        return done.stdout

    def call(self, method: str, path: str, **kwargs: Any) -> Any:
        response = self.http.request(method, path, **kwargs)
        response.raise_for_status()
        return response.json()

    def close(self) -> None:
        self.http.close()
        self.process.send_signal(signal.SIGTERM)
        try:
            self.process.wait(15.0)
        except subprocess.TimeoutExpired:
            self.process.kill()
        self.log.close()


def wait(condition: Callable[[], Any], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if condition():
                return
        except (httpx.HTTPError, KeyError):
            pass
        time.sleep(0.05)
    raise TimeoutError("condition not met in time")


async def until(condition: Callable[[], bool], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise TimeoutError("condition not met in time")
        await asyncio.sleep(0.02)


class Rig:
    """Backend process + in-process ControllerApp (+ its view) + browser processes."""

    def __init__(
        self, directory: Path, *, period_s: float, view: bool, realtime: bool = False
    ) -> None:
        self.directory = directory
        self.period_s = period_s
        self.backend = Backend(directory)
        token_file = directory / "robot-token"
        token_file.write_text(self.backend.robot_token)
        # A bench measures deadlines; it must not be stopped by missing them.
        relaxed = SafetyConfig(max_missed_deadlines=1000)
        self.app = ControllerApp(ControllerOptions(
            device_path=DEFAULT_DEVICE_PATH, backend_url=self.backend.url,
            token=self.backend.robot_token, data_dir=directory / "controller",
            view_port=0 if view else None, period_s=period_s, idle_safety=relaxed,
            backoff=Backoff(initial_s=0.1, max_s=1.0), realtime=realtime,
        ))  # fmt: skip
        self.robot = StampedRobot(self.app.robot)
        self.robot.loop = self.app.loop
        self.app.loop.robot = self.robot
        self.browsers: list[subprocess.Popen[bytes]] = []
        self.session_id = 0
        self.task: asyncio.Task[int] | None = None

    async def start(self) -> None:
        self.task = asyncio.create_task(self.app.run())
        await until(lambda: self.app.client is not None and self.app.client.connected, 60.0)
        await until(lambda: self.app.loop.state.value == "ready", 30.0)

    def start_session(self, seconds: float) -> None:
        subject = self.backend.call("POST", "/subjects", json={"code": f"B-{time.time_ns()}"})
        session = self.backend.call("POST", "/sessions", json={
            "subject_id": subject["id"], "robot_id": self.backend.robot_id, "mode": "motomed",
            "trajectory": {"kind": "circle"}, "duration_s": seconds + 30.0,
            "period_s": self.period_s, "safety": {"max_missed_deadlines": 1000},
            "synthetic": True,
        })  # fmt: skip
        self.session_id = int(session["id"])
        self.backend.call("POST", f"/sessions/{self.session_id}/start")

    def _spawn_browser(self, *args: str) -> None:
        # A process started from here inherits the loop's SCHED_FIFO (when granted): a tiny
        # launcher (python -S, no imports) drops it before the browser's interpreter starts,
        # so the browser never competes with the control loop at its priority.
        self.browsers.append(subprocess.Popen([sys.executable, "-S", "-c", _LAUNCHER,
                                               __file__, *args]))  # fmt: skip

    def open_live_browser(self, out: Path) -> None:
        url = f"ws://127.0.0.1:{self.backend.port}/api/v1/sessions/{self.session_id}/live"
        self._spawn_browser("--browser-live", url, "--cookie", self.backend.cookie,
                            "--out", str(out))  # fmt: skip

    def open_view_browser(self) -> None:
        view = self.app.view
        assert view is not None and view.port is not None
        self._spawn_browser("--browser-view", str(view.port))

    async def stop(self) -> None:
        for browser in self.browsers:
            browser.send_signal(signal.SIGTERM)
        # Waiting for a process blocks: never on the control loop's thread.
        await asyncio.to_thread(self._reap)
        self.app.request_stop()
        if self.task is not None:
            await asyncio.wait_for(self.task, 30.0)
        await asyncio.to_thread(self.backend.close)

    def _reap(self) -> None:
        for browser in self.browsers:
            try:
                browser.wait(10.0)
            except subprocess.TimeoutExpired:
                browser.kill()


# --- the browsers (separate processes) ---------------------------------------------------------


def run_live_browser(url: str, cookie: str, out: Path) -> None:
    """Read the live session stream; on SIGTERM write (received s, oldest tick, newest tick)."""
    from websockets.sync.client import connect  # noqa: PLC0415

    received: list[tuple[float, int, int]] = []
    stop = False

    def on_term(signum: int, frame: object) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, on_term)
    with connect(url, additional_headers={"Cookie": f"helrr_session={cookie}"},
                 max_size=None) as ws:  # fmt: skip
        while not stop:
            try:
                text = ws.recv(timeout=0.5)
            except TimeoutError:
                continue
            now = time.monotonic()
            message = json.loads(text)
            if message.get("type") == "telemetry" and message["n_samples"]:
                ticks = message["columns"]["tick"]
                received.append((now, int(ticks[0]), int(ticks[-1])))
    out.write_text(json.dumps(received))


def run_view_browser(port: int) -> None:
    """Connect to the viser view like its page and read every frame until SIGTERM."""
    import msgspec.msgpack  # noqa: PLC0415
    import viser  # noqa: PLC0415
    from websockets.sync.client import connect  # noqa: PLC0415
    from websockets.typing import Subprotocol  # noqa: PLC0415

    stop = False

    def on_term(signum: int, frame: object) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, on_term)
    protocol = Subprotocol(f"viser-v{viser.__version__}")
    with connect(f"ws://127.0.0.1:{port}", subprotocols=[protocol], max_size=None) as ws:
        ws.send(msgspec.msgpack.encode({
            "type": "ViewerCameraMessage", "wxyz": (1.0, 0.0, 0.0, 0.0),
            "position": (2.0, 0.0, 0.5), "fov": 1.0, "near": 0.01, "far": 100.0,
            "image_height": 480, "image_width": 640, "look_at": (0.0, -0.45, 0.35),
            "up_direction": (0.0, 0.0, 1.0),
        }))  # fmt: skip
        while not stop:
            try:
                ws.recv(timeout=0.5)
            except TimeoutError:
                continue


# --- the latency run -------------------------------------------------------------------------


def percentiles(values_ms: np.ndarray) -> str:
    return (f"p50 {np.percentile(values_ms, 50):7.1f}  p99 {np.percentile(values_ms, 99):7.1f}  "
            f"max {values_ms.max():7.1f}")  # fmt: skip


async def measure_latency(seconds: float, period_s: float, view: bool, realtime: bool) -> None:
    with tempfile.TemporaryDirectory(prefix="helrr-bench-") as tmp:
        directory = Path(tmp)
        rig = Rig(directory, period_s=period_s, view=view, realtime=realtime)
        out = directory / "live.json"
        try:
            await rig.start()
            await asyncio.to_thread(rig.start_session, seconds)
            await until(lambda: rig.robot.session_t0 is not None, 10.0)
            # Starting a process forks this one: off the control loop's thread.
            await asyncio.to_thread(rig.open_live_browser, out)
            if view:
                await asyncio.to_thread(rig.open_view_browser)
            await asyncio.sleep(seconds)
        finally:
            await rig.stop()
        received = np.array(json.loads(out.read_text()), dtype=float)
    t0 = rig.robot.session_t0
    assert t0 is not None
    if not len(received):
        raise SystemExit("the browser received no telemetry")
    newest_ms = (received[:, 0] - (t0 + received[:, 2] * period_s)) * 1e3
    oldest_ms = (received[:, 0] - (t0 + received[:, 1] * period_s)) * 1e3
    print(f"T = {period_s * 1e3:g} ms, {seconds:g} s of session, view "
          f"{'open with a browser on it' if view else 'off'}, SCHED_FIFO "
          f"{'asked for' if realtime else 'not asked for'}; {len(received)} live telemetry "
          "messages received")  # fmt: skip
    print(f"  newest sample → browser (ms): {percentiles(newest_ms)}")
    print(f"  oldest sample → browser (ms): {percentiles(oldest_ms)}")
    overruns = rig.app.loop.overruns
    print(f"  control loop overruns during the run: {overruns}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="session time measured")
    parser.add_argument("--period-ms", type=float, default=2.0, help="control period (2)")
    parser.add_argument("--no-view", action="store_true", help="run without the 3-D view")
    parser.add_argument(
        "--realtime", action="store_true", help="run the control loop under SCHED_FIFO"
    )
    parser.add_argument("--browser-live", help=argparse.SUPPRESS)
    parser.add_argument("--browser-view", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--cookie", help=argparse.SUPPRESS)
    parser.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.browser_live:
        run_live_browser(args.browser_live, args.cookie, args.out)
        return
    if args.browser_view:
        run_view_browser(args.browser_view)
        return
    logging.basicConfig(
        level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    print(machine_line())
    asyncio.run(
        measure_latency(args.seconds, args.period_ms / 1000.0, not args.no_view, args.realtime)
    )


if __name__ == "__main__":
    main()
