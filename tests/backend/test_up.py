"""``helrr up``: first-run bootstrap (demo admin, simulated robot and its token file), the web
UI's staleness check, and the whole thing as a process: it serves, its controller comes online
with its view, and SIGTERM stops everything cleanly."""

from __future__ import annotations

import os
import re
import signal
import socket
import stat
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
import sqlalchemy as sa

from backend.db import make_engine
from backend.models import Robot, User
from backend.security import hash_token
from backend.settings import Settings
from backend.up import (
    DEMO_ADMIN,
    SIM_ROBOT,
    UpError,
    bootstrap,
    build_frontend,
    check_port_free,
    database_url,
    frontend_stale,
)


def embedded_settings(data_dir: Path) -> Settings:
    return Settings(
        data_dir=data_dir, database_url=database_url(data_dir), argon2_time_cost=1,
        argon2_memory_kib=8, argon2_parallelism=1,
    )  # fmt: skip


def robot_row(url: str) -> tuple[str, int]:
    engine = make_engine(url)
    try:
        with engine.connect() as connection:
            row = connection.execute(
                sa.select(Robot.token_hash, sa.func.count()).where(Robot.name == SIM_ROBOT)
            ).one()
            users = connection.scalar(sa.select(sa.func.count()).select_from(User))
    finally:
        engine.dispose()
    assert users == 1
    return str(row[0]), int(row[1])


def test_the_first_run_makes_the_demo_admin_and_the_robot_and_later_runs_keep_them(
    tmp_path: Path,
) -> None:
    settings = embedded_settings(tmp_path)
    first = bootstrap(settings)
    assert (first.admin_username, first.robot_name) == (DEMO_ADMIN, SIM_ROBOT)
    assert first.admin_password is not None and len(first.admin_password) >= 20
    token = first.token_path.read_text(encoding="utf-8").strip()
    assert token.startswith("hlr_")
    assert stat.S_IMODE(first.token_path.stat().st_mode) == 0o600
    token_hash, robots = robot_row(first.database_url)
    assert (token_hash, robots) == (hash_token(token), 1)

    again = bootstrap(settings)
    assert (again.admin_password, again.admin_username, again.token_rotated) == (None, None, False)
    assert again.robot_id == first.robot_id
    assert again.token_path.read_text(encoding="utf-8").strip() == token

    first.token_path.unlink()
    rotated = bootstrap(settings)
    assert rotated.token_rotated
    new_token = rotated.token_path.read_text(encoding="utf-8").strip()
    assert new_token != token
    assert robot_row(first.database_url) == (hash_token(new_token), 1)


def test_the_web_ui_is_stale_when_missing_or_older_than_its_sources(tmp_path: Path) -> None:
    assert build_frontend(tmp_path) is False  # no frontend sources: API only
    (tmp_path / "src").mkdir()
    source = tmp_path / "src" / "main.ts"
    source.write_text("export {};\n")
    (tmp_path / "package.json").write_text("{}\n")
    assert frontend_stale(tmp_path)
    (tmp_path / "dist").mkdir()
    built = tmp_path / "dist" / "index.html"
    built.write_text("<html></html>\n")
    os.utime(source, (time.time() - 100, time.time() - 100))
    os.utime(tmp_path / "package.json", (time.time() - 100, time.time() - 100))
    assert not frontend_stale(tmp_path)
    assert build_frontend(tmp_path, npm="/nonexistent/npm") is True  # current: npm not needed
    os.utime(source, (time.time() + 100, time.time() + 100))
    assert frontend_stale(tmp_path)
    failing = tmp_path / "npm"
    failing.write_text("#!/bin/sh\nexit 3\n")
    failing.chmod(0o755)
    # A failed build keeps the old one being served (and says so in the log).
    assert build_frontend(tmp_path, npm=str(failing)) is True


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port: int = probe.getsockname()[1]
    return port


def test_a_port_in_use_is_refused_naming_the_option() -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(UpError, match=f"--view-port: 127.0.0.1:{port} is not free"):
            check_port_free("127.0.0.1", port, "--view-port")
    with pytest.raises(UpError, match="--port: must be within"):
        check_port_free("127.0.0.1", 70000)


def wait_until(condition: object, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if callable(condition) and condition():
            return
        time.sleep(0.2)
    raise AssertionError(f"{what} within {timeout_s} s")


@pytest.mark.slow
def test_helrr_up_serves_runs_a_simulated_robot_with_its_view_and_stops_on_sigterm(
    tmp_path: Path,
) -> None:
    port = free_port()
    env = {key: value for key, value in os.environ.items() if not key.startswith("HELRR_")}
    env.pop("DATABASE_URL", None)
    env.pop("REDIS_URL", None)
    up = subprocess.Popen(
        [sys.executable, "-m", "helrr", "up", "--port", str(port), "--data-dir", str(tmp_path),
         "--no-build", "--view-port", "0"],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env=env, text=True,
    )  # fmt: skip
    try:
        assert up.stdout is not None
        banner = [up.stdout.readline() for _ in range(5)]
        assert banner[0].strip() == f"HE-LRR Studio is running at http://127.0.0.1:{port}/"
        found = re.search(r"demo admin: (\S+) / (\S+)", banner[1])
        assert found is not None, banner
        base = f"http://127.0.0.1:{port}"
        with httpx.Client(base_url=base, timeout=10.0) as browser:
            login = browser.post(
                "/api/v1/auth/login",
                json={"username": found.group(1), "password": found.group(2)},
            )
            assert login.status_code == 200, login.text

            def robot_online() -> bool:
                items = browser.get("/api/v1/link/robots").json()["items"]
                return [(item["name"], item["online"]) for item in items] == [(SIM_ROBOT, True)]

            wait_until(robot_online, 60.0, "the simulated controller came online")
            robot = browser.get("/api/v1/link/robots").json()["items"][0]

            def view_served() -> bool:
                response = browser.get(f"/robots/{robot['robot_id']}/view/")
                return response.status_code == 200 and b"<html" in response.content.lower()

            wait_until(view_served, 60.0, "the robot's 3-D view came through the proxy")
        up.send_signal(signal.SIGTERM)
        assert up.wait(timeout=40) == 0
        with pytest.raises(httpx.TransportError):
            httpx.get(f"{base}/api/v1/health", timeout=2.0)
    finally:
        if up.poll() is None:
            up.kill()
            up.wait()
        if up.stdout is not None:
            up.stdout.close()


@pytest.mark.slow
def test_ctrl_c_of_helrr_up_during_a_session_is_recorded_as_a_shutdown(tmp_path: Path) -> None:
    """Ctrl-C mid-session: the controller records a ``shutdown`` safety event and stops the
    session under control, the summary says so, and the session is aborted — never
    "completed (stopped by request)" (issue 9, part 6)."""
    port = free_port()
    env = {key: value for key, value in os.environ.items() if not key.startswith("HELRR_")}
    env.pop("DATABASE_URL", None)
    env.pop("REDIS_URL", None)
    up = subprocess.Popen(
        [sys.executable, "-m", "helrr", "up", "--port", str(port), "--data-dir", str(tmp_path),
         "--no-build", "--view-port", "0"],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env=env, text=True,
    )  # fmt: skip
    try:
        assert up.stdout is not None
        banner = [up.stdout.readline() for _ in range(5)]
        found = re.search(r"demo admin: (\S+) / (\S+)", banner[1])
        assert found is not None, banner
        with httpx.Client(base_url=f"http://127.0.0.1:{port}/api/v1", timeout=20.0) as api:
            login = {"username": found.group(1), "password": found.group(2)}
            assert api.post("/auth/login", json=login).status_code == 200
            api.headers["X-CSRF-Token"] = api.cookies["helrr_csrf"]

            def robot_ready() -> bool:
                items = api.get("/link/robots").json()["items"]
                return bool(items) and items[0]["online"] and items[0]["state"] == "ready"

            wait_until(robot_ready, 90.0, "the simulated robot came up ready")
            robot_id = api.get("/link/robots").json()["items"][0]["robot_id"]
            subject = api.post("/subjects", json={"code": "UP-CTRL-C"}).json()
            planned = api.post("/sessions", json={
                "subject_id": subject["id"], "robot_id": robot_id, "mode": "motomed",
                "trajectory": {"kind": "circle"}, "duration_s": 600.0, "synthetic": True,
            })  # fmt: skip
            assert planned.status_code == 201, planned.text
            sid = planned.json()["id"]
            started = api.post(f"/sessions/{sid}/start")
            assert started.status_code == 200, started.text
            time.sleep(1.0)
        up.send_signal(signal.SIGINT)
        assert up.wait(timeout=60) == 0
    finally:
        if up.poll() is None:
            up.kill()
            up.wait()
        if up.stdout is not None:
            up.stdout.close()
    engine = make_engine(database_url(tmp_path))
    try:
        with engine.connect() as db:
            status, summary = db.execute(
                sa.text("SELECT status, summary FROM training_sessions WHERE id = :id"), {"id": sid}
            ).one()
            kinds = db.scalars(
                sa.text("SELECT kind FROM safety_events WHERE session_id = :id"), {"id": sid}
            ).all()
    finally:
        engine.dispose()
    assert status == "aborted"
    assert kinds == ["shutdown"]
    assert summary is not None and "shutdown" in str(summary)
