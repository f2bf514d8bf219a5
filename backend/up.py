"""``helrr up``: the embedded default in one command (DESIGN.md §1).

1. The SQLite database in the data directory is created or upgraded to the migration head.
2. First run (no user yet): a demo admin ``admin`` with a random password, printed once.
3. A simulated robot ``sim-1`` is registered; its token lives in ``<data_dir>/robot-sim-1.token``
   (mode 0600), and is replaced when the file is missing or no longer matches.
4. The web UI (``frontend/``) is built with ``npm ci && npm run build`` when its build is missing
   or older than its sources and npm is available; without ``frontend/`` or npm this is skipped
   with a log line (the backend then serves the API alone).
5. Two child processes: the backend (``helrr serve``) and, once it answers, one simulated
   controller with its 3-D view (``helrr controller`` with the shipped sim device file).
6. The URL (and, on the first run, the credentials) go to stdout. Ctrl-C or SIGTERM stops
   the controller first (its session comes to a controlled stop), then the backend; a child
   that dies on its own stops the other and ``helrr up`` exits 1.
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Final

from sqlalchemy import func, select

from backend import totp
from backend.api.routes.robots import register_robot
from backend.api.routes.users import create_user
from backend.audit import SYSTEM_ACTOR, record_audit
from backend.db import make_engine, make_session_factory, upgrade_database
from backend.frontend_static import DEFAULT_DIST_DIR
from backend.models import Robot, User
from backend.security import hash_token, make_password_hasher, new_token, token_display_prefix
from backend.settings import Settings
from controller.device import DEFAULT_DEVICE_PATH

logger = logging.getLogger(__name__)

DEMO_ADMIN: Final = "admin"
SIM_ROBOT: Final = "sim-1"
HEALTH_TIMEOUT_S: Final = 60.0
STOP_TIMEOUT_S: Final = 15.0
POLL_S: Final = 0.2
FRONTEND_DIR: Final = DEFAULT_DIST_DIR.parent
_FRONTEND_SOURCES: Final = (
    "src",
    "index.html",
    "package.json",
    "package-lock.json",
    "vite.config.ts",
    "tsconfig.json",
)


class UpError(ValueError):
    """``helrr up`` cannot start as asked (the message names the option or the problem)."""


@dataclass(frozen=True, slots=True)
class UpOptions:
    """What ``helrr up`` runs: ports, data directory, and which parts."""

    port: int = 8000
    host: str = "127.0.0.1"
    data_dir: Path = Path("data")
    view_port: int = 8080
    build_frontend: bool = True
    controller: bool = True


@dataclass(frozen=True, slots=True)
class Bootstrap:
    """What the first steps found or made."""

    database_url: str
    admin_username: str | None
    admin_password: str | None
    robot_name: str
    robot_id: int
    token_path: Path
    token_rotated: bool


def database_url(data_dir: Path) -> str:
    """The embedded SQLite database of a data directory."""
    return f"sqlite:///{data_dir.resolve() / 'helrr.db'}"


def token_path(data_dir: Path, robot_name: str = SIM_ROBOT) -> Path:
    return data_dir / f"robot-{robot_name}.token"


def _write_secret(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as handle:
        handle.write(text + "\n")
    path.chmod(0o600)


def _stored_token(path: Path) -> str | None:
    try:
        token = path.read_text(encoding="utf-8").strip()
    except FileNotFoundError:
        return None
    return token or None


def bootstrap(settings: Settings, *, robot_name: str = SIM_ROBOT) -> Bootstrap:
    """Upgrade the database, create the demo admin on first run, register the simulated robot.

    Input: settings whose ``database_url`` and ``data_dir`` are the embedded ones. Output: what
    was found or made; ``admin_password`` is set only when the admin was created now.
    """
    upgrade_database(settings.database_url, secret_keys=totp.secret_keys(settings))
    engine = make_engine(settings.database_url)
    path = token_path(settings.data_dir, robot_name)
    try:
        with make_session_factory(engine)() as db:
            admin_username = admin_password = None
            if not db.scalar(select(func.count()).select_from(User)):
                user, admin_password = create_user(
                    db=db, hasher=make_password_hasher(settings), username=DEMO_ADMIN,
                    role="admin", display_name="Demo admin", password=None,
                )  # fmt: skip
                admin_username = user.username
                record_audit(
                    db, actor=SYSTEM_ACTOR, action="user.create", object_type="user",
                    object_id=user.id, detail={"role": "admin", "via": "helrr up"},
                )  # fmt: skip
                logger.info("created the demo admin %r", user.username)
            robot = db.scalar(select(Robot).where(Robot.name == robot_name))
            stored = _stored_token(path)
            rotated = False
            if robot is None:
                robot, token = register_robot(db=db, name=robot_name)
                record_audit(db, actor=SYSTEM_ACTOR, action="robot.create", object_type="robot",
                             object_id=robot.id, detail={"via": "helrr up"})  # fmt: skip
                _write_secret(path, token)
                logger.info("registered the simulated robot %r", robot_name)
            elif stored is None or hash_token(stored) != robot.token_hash:
                token = new_token("robot")
                robot.token_hash = hash_token(token)
                robot.token_prefix = token_display_prefix(token)
                record_audit(db, actor=SYSTEM_ACTOR, action="robot.rotate_token",
                             object_type="robot", object_id=robot.id,
                             detail={"via": "helrr up"})  # fmt: skip
                _write_secret(path, token)
                rotated = True
                logger.info("gave robot %r a new token (%s was missing or stale)", robot_name, path)
            db.commit()
            return Bootstrap(
                database_url=settings.database_url,
                admin_username=admin_username,
                admin_password=admin_password,
                robot_name=robot.name,
                robot_id=robot.id,
                token_path=path,
                token_rotated=rotated,
            )
    finally:
        engine.dispose()


def _newest_mtime(paths: Iterable[Path]) -> float:
    newest = 0.0
    for path in paths:
        if path.is_dir():
            for child in path.rglob("*"):
                if child.is_file():
                    newest = max(newest, child.stat().st_mtime)
        elif path.is_file():
            newest = max(newest, path.stat().st_mtime)
    return newest


def frontend_stale(frontend_dir: Path) -> bool:
    """Whether ``frontend_dir/dist`` is missing or older than any of the UI's sources."""
    built = frontend_dir / "dist" / "index.html"
    if not built.is_file():
        return True
    sources = [frontend_dir / name for name in _FRONTEND_SOURCES]
    return _newest_mtime(sources) > built.stat().st_mtime


def _dependencies_stale(frontend_dir: Path) -> bool:
    installed = frontend_dir / "node_modules" / ".package-lock.json"
    lock = frontend_dir / "package-lock.json"
    if not installed.is_file():
        return True
    return lock.is_file() and lock.stat().st_mtime > installed.stat().st_mtime


def build_frontend(frontend_dir: Path = FRONTEND_DIR, *, npm: str | None = None) -> bool:
    """Build the web UI when needed (``npm ci`` when its dependencies are stale, then
    ``npm run build``). Returns whether a current build is there afterwards; every skip or
    failure is logged, never raised (the API runs without the UI)."""
    if not (frontend_dir / "package.json").is_file():
        logger.info("no web UI sources at %s: serving the API only", frontend_dir)
        return False
    if not frontend_stale(frontend_dir):
        logger.info("the web UI build in %s is current", frontend_dir / "dist")
        return True
    npm = npm or _which("npm")
    if npm is None:
        logger.warning("the web UI in %s needs building but npm is not installed", frontend_dir)
        return (frontend_dir / "dist" / "index.html").is_file()
    steps: list[list[str]] = []
    if _dependencies_stale(frontend_dir):
        steps.append([npm, "ci", "--no-audit", "--no-fund"])
    steps.append([npm, "run", "build"])
    for step in steps:
        logger.info("building the web UI: %s", " ".join(step[1:]))
        if subprocess.run(step, cwd=frontend_dir, check=False).returncode != 0:
            logger.error("`npm %s` failed in %s: serving without a fresh UI", step[1], frontend_dir)
            return (frontend_dir / "dist" / "index.html").is_file()
    return True


def _which(name: str) -> str | None:
    import shutil  # noqa: PLC0415

    return shutil.which(name)


def check_port_free(host: str, port: int, option: str = "--port") -> None:
    """Raises UpError naming ``option`` when nothing can listen on ``host:port``."""
    if not 1 <= port <= 65535:
        raise UpError(f"{option}: must be within 1–65535, got {port}")
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind((host, port))
        except OSError as exc:
            raise UpError(f"{option}: {host}:{port} is not free ({exc.strerror})") from exc


def wait_for_health(
    url: str, child: subprocess.Popen[bytes], timeout_s: float, stopping: Sequence[int] = ()
) -> bool:
    """Poll ``url`` until it answers 200 (True) or a stop was asked for (False); raises UpError
    when the child exits or time runs out."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if stopping:
            return False
        if child.poll() is not None:
            raise UpError(f"the backend exited with status {child.returncode} while starting")
        try:
            with urllib.request.urlopen(url, timeout=2.0) as response:
                if response.status == 200:
                    return True
        except (urllib.error.URLError, OSError):
            pass
        time.sleep(POLL_S)
    raise UpError(f"the backend did not answer {url} within {timeout_s:g} s")


class Children:
    """The child processes, stopped in reverse start order."""

    def __init__(self) -> None:
        self.running: list[tuple[str, subprocess.Popen[bytes]]] = []

    def start(self, name: str, argv: Sequence[str], env: dict[str, str]) -> subprocess.Popen[bytes]:
        # A session of their own: a terminal's Ctrl-C reaches only us, and we stop them in order.
        # Their output goes to stderr, so that stdout carries the banner alone.
        child = subprocess.Popen(argv, env=env, start_new_session=True, stdout=_stderr_fd())
        self.running.append((name, child))
        logger.info("started the %s (pid %s)", name, child.pid)
        return child

    def exited(self) -> tuple[str, int] | None:
        for name, child in self.running:
            if child.poll() is not None:
                return name, child.returncode
        return None

    def stop(self) -> None:
        for name, child in reversed(self.running):
            if child.poll() is None:
                logger.info("stopping the %s (pid %s)", name, child.pid)
                child.terminate()
                try:
                    child.wait(timeout=STOP_TIMEOUT_S)
                except subprocess.TimeoutExpired:
                    logger.warning("the %s did not stop in %g s: killing it", name, STOP_TIMEOUT_S)
                    child.kill()
                    child.wait()
        self.running.clear()


def _stderr_fd() -> int | None:
    try:
        return sys.stderr.fileno()
    except (AttributeError, OSError, ValueError):
        return None


def child_env(data_dir: Path, url: str) -> dict[str, str]:
    """The environment of the children: the embedded data directory and database."""
    env = dict(os.environ)
    env["HELRR_DATA_DIR"] = str(data_dir.resolve())
    env["DATABASE_URL"] = url
    return env


def backend_argv(options: UpOptions) -> list[str]:
    return [sys.executable, "-m", "helrr", "serve", "--host", options.host,
            "--port", str(options.port), "--link-port", str(link_port(options))]  # fmt: skip


def link_port(options: UpOptions) -> int:
    """The robot link's port: served by the backend's link worker, apart from the API."""
    return options.port + 1


def controller_argv(options: UpOptions, setup: Bootstrap) -> list[str]:
    return [
        sys.executable, "-m", "helrr", "controller",
        "--device", str(DEFAULT_DEVICE_PATH),
        "--backend", f"http://{_client_host(options.host)}:{link_port(options)}",
        "--robot-token-file", str(setup.token_path),
        "--data-dir", str((options.data_dir / "controller").resolve()),
        "--view-port", str(options.view_port),
    ]  # fmt: skip


def _client_host(host: str) -> str:
    return "127.0.0.1" if host in ("0.0.0.0", "") else host


def _banner(options: UpOptions, setup: Bootstrap) -> str:
    url = f"http://{_client_host(options.host)}:{options.port}/"
    lines = [f"HE-LRR Studio is running at {url}"]
    if setup.admin_password is not None:
        lines.append(f"  demo admin: {setup.admin_username} / {setup.admin_password}")
        lines.append(
            f"  (the password is shown this once: change it after signing in, at {url}account)"
        )
    else:
        lines.append(f"  sign in with your account (the demo admin {DEMO_ADMIN!r} was made on the "
                     "first run)")  # fmt: skip
    lines.append(f"  simulated robot: {setup.robot_name} (token in {setup.token_path})")
    lines.append(f"  robot link: ws://{_client_host(options.host)}:{link_port(options)} "
                 "(the backend's link worker)")  # fmt: skip
    lines.append("Press Ctrl-C to stop.")
    return "\n".join(lines)


def run(options: UpOptions) -> int:
    """Run ``helrr up`` until Ctrl-C/SIGTERM (0) or until a child dies (1)."""
    check_port_free(options.host, options.port)
    check_port_free(options.host, link_port(options), "the robot link port (--port + 1)")
    if options.controller and options.view_port:
        check_port_free("127.0.0.1", options.view_port, "--view-port")
    data_dir = options.data_dir
    url = database_url(data_dir)
    settings = Settings(data_dir=data_dir, database_url=url)
    setup = bootstrap(settings)
    if options.build_frontend:
        build_frontend()
    stopping: list[int] = []

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        stopping.append(signum)

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    children = Children()
    env = child_env(data_dir, url)
    try:
        backend = children.start("backend", backend_argv(options), env)
        health = f"http://{_client_host(options.host)}:{options.port}/api/v1/health"
        if not wait_for_health(health, backend, HEALTH_TIMEOUT_S, stopping):
            return 0
        if options.controller:
            children.start("controller", controller_argv(options, setup), env)
        print(_banner(options, setup), flush=True)
        while not stopping:
            ended = children.exited()
            if ended is not None:
                logger.error("the %s exited with status %s: stopping everything", *ended)
                return 1
            time.sleep(POLL_S)
        logger.info("stopping (signal %s)", stopping[0])
        return 0
    finally:
        children.stop()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
