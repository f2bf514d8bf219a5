"""Real processes for the end-to-end tests: ``helrr serve``, ``helrr controller``, the Modbus
device simulator, an API client signed in like the web UI, and a minimal viser browser."""

from __future__ import annotations

import datetime as dt
import os
import re
import secrets
import signal
import socket
import struct
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Final

import httpx
import msgspec.msgpack
import numpy as np
import pytest
import viser
import zstandard
from websockets.sync.client import ClientConnection, connect
from websockets.typing import Subprotocol

from controller.device import DEFAULT_DEVICE_PATH
from controller.features import compute_features
from controller.states import PHASE_CODES, STATE_CODES

HELRR: Final = str(Path(sys.executable).with_name("helrr"))
PASSWORD: Final = "e2e-" + secrets.token_urlsafe(12)
PERIOD_S: Final = 0.01
"""The control period of the e2e sessions: the test machine is shared by several engineers'
test runs, and at 2 ms a loaded core misses deadline streaks that fault the loop; 10 ms is one
of the periods the controller must run at (DESIGN.md §2) and keeps these runs clean."""

MAX_MISSED_DEADLINES: Final = 200
"""Consecutive late ticks that fault the loop in these tests (the default is 3): the controller
asks for SCHED_FIFO as it does by default, but where that is not granted a loaded shared
machine can hold a process back for a second; deadlines are measured by bench/, not here."""


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def wait_for(condition: Callable[[], Any], timeout_s: float, what: str) -> Any:
    """Poll ``condition`` until it returns something truthy (returned); AssertionError after
    ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    last_error: Exception | None = None
    while time.monotonic() < deadline:
        try:
            value = condition()
        except (httpx.HTTPError, AssertionError, KeyError) as exc:
            last_error = exc
            value = None
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"{what}: not within {timeout_s:g} s (last error: {last_error})")


def _stop(process: subprocess.Popen[bytes] | None, timeout_s: float = 15.0) -> None:
    if process is None or process.poll() is not None:
        return
    process.send_signal(signal.SIGTERM)
    try:
        process.wait(timeout_s)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()


class BackendProcess:
    """``helrr serve`` on a free port with its own data directory and database."""

    def __init__(self, directory: Path, database_url: str, *, grace_s: float = 20.0) -> None:
        self.directory = directory
        directory.mkdir(parents=True, exist_ok=True)
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.link_port = free_port()
        self.link_url = f"http://127.0.0.1:{self.link_port}"
        """Where controllers dial: the link workers' port, apart from the API."""
        self.log_path = directory / "backend.log"
        self.env = {
            **os.environ,
            "HELRR_DATA_DIR": str(directory / "data"),
            "DATABASE_URL": database_url,
            "HELRR_SECRET_KEY": secrets.token_urlsafe(48),
            "HELRR_ENVIRONMENT": "development",
            "HELRR_ARGON2_TIME_COST": "1",
            "HELRR_ARGON2_MEMORY_KIB": "8",
            "HELRR_ARGON2_PARALLELISM": "1",
            "HELRR_LINK_GRACE_S": str(grace_s),
            "HELRR_LINK_COMMAND_TIMEOUT_S": "10",
        }
        self.process: subprocess.Popen[bytes] | None = None
        self.robot_token = ""
        self.robot_id = 0

    def _run(self, *args: str, stdin: str | None = None) -> str:
        result = subprocess.run(
            [HELRR, *args], env=self.env, input=stdin, capture_output=True, text=True,
            timeout=120, check=False,
        )  # fmt: skip
        if result.returncode != 0:
            raise AssertionError(f"helrr {' '.join(args)} failed: {result.stderr}")
        return result.stdout

    def adopt(self, robot_token: str, robot_id: int) -> None:
        """Use a database already prepared (a copy of a prepared one)."""
        self.robot_token = robot_token
        self.robot_id = robot_id

    def prepare(self) -> None:
        """Migrate the database, create the therapist ``ann`` and the robot ``sim1``."""
        self._run("db", "upgrade")
        self._run("user", "create", "--username", "ann", "--role", "therapist",
                  "--password-stdin", stdin=PASSWORD + "\n")  # fmt: skip
        out = self._run("robot", "register", "sim1")
        token = re.search(r"robot token \(shown once\): (\S+)", out)
        robot = re.search(r"\(id (\d+)\)", out)
        assert token is not None and robot is not None, out
        self.robot_token = token.group(1)
        self.robot_id = int(robot.group(1))

    def start(self) -> None:
        log = self.log_path.open("ab")
        self.process = subprocess.Popen(
            [HELRR, "serve", "--port", str(self.port), "--link-port", str(self.link_port)],
            env=self.env, stdout=log,
            stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
        )  # fmt: skip
        log.close()

        def healthy() -> bool:
            assert self.process is not None
            if self.process.poll() is not None:
                raise RuntimeError(f"helrr serve exited: {self.log_path.read_text()[-2000:]}")
            return httpx.get(f"{self.url}/api/v1/health", timeout=2).status_code == 200

        wait_for(healthy, 60.0, "the backend answers /health")

    def kill(self) -> None:
        """SIGKILL: no shutdown of any kind."""
        assert self.process is not None
        self.process.kill()
        self.process.wait()

    def stop(self) -> None:
        _stop(self.process)


class ControllerProcess:
    """``helrr controller`` for the backend's robot, with its own journal directory."""

    def __init__(
        self,
        directory: Path,
        backend: BackendProcess,
        *,
        device: Path = DEFAULT_DEVICE_PATH,
        view_port: int | None = None,
        extra: tuple[str, ...] = ("--max-missed-deadlines", str(MAX_MISSED_DEADLINES)),
    ) -> None:
        self.directory = directory
        directory.mkdir(parents=True, exist_ok=True)
        self.token_file = directory / "robot-token"
        self.token_file.write_text(backend.robot_token + "\n")
        self.token_file.chmod(0o600)
        self.log_path = directory / "controller.log"
        self.args = [
            HELRR, "controller", "--device", str(device), "--backend", backend.link_url,
            "--robot-token-file", str(self.token_file), "--data-dir", str(directory / "data"),
            "--period", str(PERIOD_S),
        ]  # fmt: skip
        self.args += ["--no-view"] if view_port is None else ["--view-port", str(view_port)]
        self.args += extra
        self.process: subprocess.Popen[bytes] | None = None

    def start(self) -> None:
        log = self.log_path.open("ab")
        self.process = subprocess.Popen(
            self.args, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL
        )
        log.close()

    def kill(self) -> None:
        assert self.process is not None
        self.process.kill()
        self.process.wait()

    def stop(self) -> int | None:
        _stop(self.process)
        return None if self.process is None else self.process.returncode

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def log_times(self, pattern: str) -> list[dt.datetime]:
        """Local times of the log lines matching ``pattern`` (the log's asctime, ms)."""
        times = []
        for line in self.log().splitlines():
            if re.search(pattern, line):
                times.append(dt.datetime.strptime(line[:23], "%Y-%m-%d %H:%M:%S,%f"))
        return times


class Api:
    """The backend's REST API as the web UI uses it: cookie session plus the CSRF header."""

    def __init__(self, backend: BackendProcess) -> None:
        self.backend = backend
        self.client = httpx.Client(base_url=f"{backend.url}/api/v1", timeout=30.0)
        response = self.client.post("/auth/login", json={"username": "ann",
                                                         "password": PASSWORD})  # fmt: skip
        assert response.status_code == 200, response.text
        csrf = self.client.cookies.get("helrr_csrf")
        assert csrf
        self.client.headers["X-CSRF-Token"] = csrf

    def close(self) -> None:
        self.client.close()

    def call(self, method: str, path: str, **kwargs: Any) -> Any:
        response = self.client.request(method, path, **kwargs)
        if response.status_code >= 400:
            raise AssertionError(f"{method} {path}: {response.status_code} {response.text}")
        return response.json() if response.content else None

    def robot_link(self) -> dict[str, Any]:
        result: dict[str, Any] = self.call("GET", f"/robots/{self.backend.robot_id}/link")
        return result

    def wait_robot(self, state: str = "ready", timeout_s: float = 60.0) -> None:
        wait_for(lambda: self.robot_link()["online"] and self.robot_link()["state"] == state,
                 timeout_s, f"the robot is online and {state}")  # fmt: skip

    def wait_phase(self, phase: str, timeout_s: float = 60.0) -> None:
        """Wait until the robot's status reports the session in ``phase`` (e.g. "active" once
        the approach to the path's start is over)."""

        def reached() -> bool:
            status = self.robot_link().get("status") or {}
            return status.get("phase") == phase

        wait_for(reached, timeout_s, f"the session's phase {phase}")

    def plan_session(self, code: str, **spec: Any) -> int:
        subject = self.call("POST", "/subjects", json={"code": code})
        body = {
            "subject_id": subject["id"], "robot_id": self.backend.robot_id, "mode": "motomed",
            "trajectory": {"kind": "circle"}, "duration_s": 120.0, "period_s": PERIOD_S,
            "safety": {"max_missed_deadlines": MAX_MISSED_DEADLINES}, "synthetic": True,
        }  # fmt: skip
        body.update(spec)
        session = self.call("POST", "/sessions", json=body)
        return int(session["id"])

    def session(self, session_id: int) -> dict[str, Any]:
        result: dict[str, Any] = self.call("GET", f"/sessions/{session_id}")
        return result

    def command(self, session_id: int, command: str) -> dict[str, Any]:
        result: dict[str, Any] = self.call("POST", f"/sessions/{session_id}/{command}")
        return result

    def summary(self, session_id: int, timeout_s: float = 30.0) -> dict[str, Any]:
        def arrived() -> dict[str, Any] | None:
            body: dict[str, Any] = self.call("GET", f"/sessions/{session_id}/summary")
            return body if body["summary"] is not None else None

        result: dict[str, Any] = wait_for(arrived, timeout_s, f"session {session_id}'s summary")
        return result

    def telemetry(self, session_id: int) -> dict[str, np.ndarray]:
        """Every stored sample of the session (undecimated), column by column."""
        body = self.call("GET", f"/sessions/{session_id}/telemetry", params={"every": 1})
        return {name: np.array(values, dtype=float) for name, values in body["columns"].items()}

    def verify(self, session_id: int) -> dict[str, Any]:
        result: dict[str, Any] = self.call(
            "GET", f"/sessions/{session_id}/telemetry/verify", params={"deep": "true"}
        )
        return result


def recompute_summary(columns: dict[str, np.ndarray], period_s: float = PERIOD_S) -> dict[str, Any]:
    """The summary figures recomputed from stored telemetry, independently of the controller:
    features (Eq. 21) and RMS error over the samples in state running and the active phase,
    the path length over every sample, cycles as last recorded."""
    running = columns["state"] == STATE_CODES["running"]
    active = running & (columns["phase"] == PHASE_CODES["active"])
    pedal = np.stack([columns["pedal_x_mm"], columns["pedal_y_mm"], columns["pedal_z_mm"]])
    steps = np.linalg.norm(np.diff(pedal, axis=1), axis=0)
    active_steps = steps[active[1:]]
    period = period_s
    features = compute_features(columns["mcf_filtered_n"][active].tolist())
    active_s = int(active.sum()) * period
    return {
        "n_samples": len(columns["tick"]),
        "first_tick": int(columns["tick"][0]),
        "last_tick": int(columns["tick"][-1]),
        "cycles": int(columns["cycles"][-1]),
        "distance_mm": float(steps.sum()),
        "mean_speed_mm_s": float(active_steps.sum()) / active_s,
        "rms_error_mm": float(np.sqrt(np.mean(columns["error_mm"][active] ** 2))),
        "mav_n": features.mav_n,
        "rms_n": features.rms_n,
        "var_n2": features.var_n2,
        "var_mean_removed_n2": features.var_mean_removed_n2,
        "zc": features.zc,
    }


FEATURES = ("mav_n", "rms_n", "var_n2", "var_mean_removed_n2")


def changes_from(api: Api, session_id: int, source: str) -> list[dict[str, Any]]:
    """The session's recorded parameter changes made from ``source``, oldest first."""
    items = api.call("GET", f"/sessions/{session_id}/parameter-changes")["items"]
    return [c for c in items if c["source"] == source]


def check_stored_whole(api: Api, session_id: int) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Every tick stored from 0, contiguous, checksums valid; returns summary and columns."""
    summary = api.summary(session_id)
    # The backend keeps what the controller says it sent under telemetry_sent.
    report = {**summary["summary"], **summary["summary"]["telemetry_sent"]}
    verify = api.verify(session_id)
    assert verify["complete"], verify["problems"]
    assert verify["deep"] and verify["corrupt_chunks"] == []
    assert verify["checksum_matches"] is True
    assert verify["n_gaps"] == 0 and verify["missing_ticks"] == 0 and verify["missing_seqs"] == 0
    assert summary["telemetry_complete"] is True
    assert verify["n_chunks"] == report["telemetry_chunks"]
    columns = api.telemetry(session_id)
    ticks = columns["tick"].astype(int)
    assert ticks[0] == 0
    assert np.array_equal(ticks, np.arange(len(ticks)))
    assert len(ticks) == report["n_samples"] == verify["n_samples"]
    assert report["last_tick"] == ticks[-1]
    return report, columns


def check_features(
    report: dict[str, Any], columns: dict[str, np.ndarray], period_s: float = PERIOD_S
) -> None:
    recomputed = recompute_summary(columns, period_s)
    for name in ("n_samples", "first_tick", "last_tick", "cycles", "zc"):
        assert report[name] == recomputed[name], name
    for name in (*FEATURES, "distance_mm", "mean_speed_mm_s", "rms_error_mm"):
        assert report[name] == pytest.approx(recomputed[name], rel=1e-9, abs=1e-9), name


# --- a minimal browser for the viser view (its wire format: zstd-compressed msgpack) -----------

PROTOCOL: Final = Subprotocol(f"viser-v{viser.__version__}")


class ViserBrowser:
    """Connects to a viser server like its page does and operates GUI controls."""

    def __init__(self, port: int) -> None:
        self.ws: ClientConnection = connect(
            f"ws://127.0.0.1:{port}", subprotocols=[PROTOCOL], open_timeout=20
        )
        self.ws.send(msgspec.msgpack.encode({
            "type": "ViewerCameraMessage", "wxyz": (1.0, 0.0, 0.0, 0.0),
            "position": (2.0, 0.0, 0.5), "fov": 1.0, "near": 0.01, "far": 100.0,
            "image_height": 480, "image_width": 640, "look_at": (0.0, -0.45, 0.35),
            "up_direction": (0.0, 0.0, 1.0),
        }))  # fmt: skip
        self.controls: dict[tuple[str, str], str] = {}

    def close(self) -> None:
        self.ws.close()

    @staticmethod
    def _messages(frame: bytes) -> list[dict[str, Any]]:
        size, compressed_size = struct.unpack_from("<QQ", frame)
        inner = zstandard.ZstdDecompressor().decompress(
            frame[16 : 16 + compressed_size], max_output_size=size
        )
        return list(msgspec.msgpack.decode(inner)["messages"])

    def find(self, label: str, kind: str, timeout_s: float = 20.0) -> str:
        """The uuid of the GUI control ``kind`` (e.g. GuiSliderMessage) labelled ``label``."""
        deadline = time.monotonic() + timeout_s
        while (label, kind) not in self.controls:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise AssertionError(f"no {kind} labelled {label!r} in the view")
            frame = self.ws.recv(timeout=remaining)
            if not isinstance(frame, bytes):
                continue
            for message in self._messages(frame):
                props = message.get("props")
                if isinstance(props, dict) and "label" in props and "uuid" in message:
                    self.controls[(str(props["label"]), str(message["type"]))] = str(
                        message["uuid"]
                    )
        return self.controls[(label, kind)]

    def set(self, uuid: str, value: object) -> None:
        self.ws.send(msgspec.msgpack.encode(
            {"type": "GuiUpdateMessage", "uuid": uuid, "updates": {"value": value}}
        ))  # fmt: skip


class DeviceSimProcess:
    """``python -m controller.robot.device_sim``: the Modbus register map served from SimRobot."""

    def __init__(self, directory: Path, *, task: str = "motomed") -> None:
        directory.mkdir(parents=True, exist_ok=True)
        self.port_file = directory / "device-port"
        self.log_path = directory / "device_sim.log"
        log = self.log_path.open("ab")
        self.process = subprocess.Popen(
            [sys.executable, "-m", "controller.robot.device_sim", "--port", "0", "--task", task,
             "--port-file", str(self.port_file)],
            stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
        )  # fmt: skip
        log.close()

        def port() -> int | None:
            if self.process.poll() is not None:
                raise RuntimeError(f"device_sim exited: {self.log_path.read_text()[-2000:]}")
            text = self.port_file.read_text(encoding="utf-8") if self.port_file.exists() else ""
            return int(text) if text.strip().isdigit() else None

        self.port: int = wait_for(port, 30.0, "the device simulator serves")

    def stop(self) -> None:
        _stop(self.process)
