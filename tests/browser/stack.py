"""The real HE-LRR Studio stack for browser tests and the live-chart bench.

:class:`Stack` sets up a throwaway data directory (SQLite, migrated with ``helrr db upgrade``),
an admin account (``helrr user create``), a registered robot (``helrr robot register``), then
starts ``helrr serve`` on a free port and, when this checkout has it, a simulated
``helrr controller`` with its 3-D view, and waits until the robot is online. Every process is
started here and stopped here, by its own pid; their output goes to log files in the data
directory (``logs/``), which the failure messages point to.

It also makes sure the built UI (``frontend/dist``) is there and not older than its sources,
running ``npm ci`` / ``npm run build`` when it is not.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Final

import httpx

REPO: Final = Path(__file__).resolve().parents[2]
FRONTEND: Final = REPO / "frontend"
DIST_INDEX: Final = FRONTEND / "dist" / "index.html"
DEVICE_FILE: Final = REPO / "controller" / "devices" / "helrr-sim.toml"
ADMIN_USER: Final = "admin"
ADMIN_PASSWORD: Final = "browser-test-Passw0rd!"
ROBOT_NAME: Final = "sim-1"
MISSED_DEADLINES: Final = 20
"""Late ticks in a row that fault the loop, between sessions and in the tests' sessions: the
machine running the tests is shared (browser, backend, other test processes), and the tests
are about the UI, not the loop's timing (bench/bench_jitter.py measures that)."""
CHROMIUM: Final = "/usr/bin/chromium"
CHROMIUM_ARGS: Final = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--enable-unsafe-swiftshader",
    "--use-angle=swiftshader",
)


class StackError(RuntimeError):
    """The stack could not be set up or started; the message says which step and where the logs
    are."""


def helrr_command() -> list[str]:
    """The ``helrr`` console script of this interpreter's environment."""
    script = Path(sys.executable).with_name("helrr")
    if script.exists():
        return [str(script)]
    return [sys.executable, "-c", "import sys; from helrr.cli import main; sys.exit(main())"]


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


def _newest_mtime(paths: list[Path]) -> float:
    newest = 0.0
    for path in paths:
        files = [path] if path.is_file() else [p for p in path.rglob("*") if p.is_file()]
        for file in files:
            newest = max(newest, file.stat().st_mtime)
    return newest


def ensure_frontend_built() -> None:
    """Build ``frontend/dist`` when it is missing or older than the UI's sources."""
    sources = [
        FRONTEND / "src",
        FRONTEND / "index.html",
        FRONTEND / "package-lock.json",
        FRONTEND / "vite.config.ts",
    ]
    if DIST_INDEX.exists() and DIST_INDEX.stat().st_mtime >= _newest_mtime(sources):
        return
    if not (FRONTEND / "node_modules").is_dir():
        _run(["npm", "ci", "--no-audit", "--no-fund"], cwd=FRONTEND, what="npm ci")
    _run(["npm", "run", "build"], cwd=FRONTEND, what="npm run build")


def _run(
    command: list[str],
    *,
    cwd: Path,
    what: str,
    env: dict[str, str] | None = None,
    stdin: str | None = None,
) -> str:
    result = subprocess.run(
        command,
        cwd=cwd,
        env=env,
        input=stdin,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    if result.returncode != 0:
        raise StackError(f"{what} failed ({result.returncode}): {result.stderr.strip()[-2000:]}")
    return result.stdout


@dataclass
class Stack:
    """A running backend (and controller) on a free port; use as a context manager."""

    root: Path
    port: int = field(default_factory=free_port)
    with_controller: bool = True
    # 100 Hz and SCHED_FIFO where permitted (the controller asks for it by default): on a 2-core
    # machine shared with the browser, a 500 Hz loop at normal priority misses deadlines.
    period_s: float = 0.01
    controller_available: bool = False
    robot_id: int | None = None
    _procs: list[tuple[str, subprocess.Popen[bytes], IO[bytes]]] = field(default_factory=list)
    _commands: dict[str, list[str]] = field(default_factory=dict)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def logs(self) -> Path:
        return self.root / "logs"

    @property
    def fault_socket(self) -> Path:
        """The controller's debug fault-injection socket (controller/robot/fault_socket.py)."""
        return self.root / "sim-faults.sock"

    def env(self) -> dict[str, str]:
        data = self.root / "data"
        env = {k: v for k, v in os.environ.items() if not k.startswith(("HELRR_", "DATABASE_URL"))}
        env.update(
            HELRR_DATA_DIR=str(data),
            DATABASE_URL=f"sqlite:///{data / 'helrr.db'}",
            HELRR_ENVIRONMENT="development",
            # Cheap hashing: the tests sign in often; production refuses these values.
            HELRR_ARGON2_TIME_COST="1",
            HELRR_ARGON2_MEMORY_KIB="8",
            HELRR_ARGON2_PARALLELISM="1",
            PYTHONUNBUFFERED="1",
        )
        return env

    def __enter__(self) -> Stack:
        try:
            self.start()
        except BaseException:
            self.stop()
            raise
        return self

    def __exit__(self, *_exc: object) -> None:
        self.stop()

    def start(self) -> None:
        ensure_frontend_built()
        self.logs.mkdir(parents=True, exist_ok=True)
        env = self.env()
        helrr = helrr_command()
        _run([*helrr, "db", "upgrade"], cwd=REPO, env=env, what="helrr db upgrade")
        _run(
            [
                *helrr,
                "user",
                "create",
                "--username",
                ADMIN_USER,
                "--role",
                "admin",
                "--display-name",
                "Test Admin",
                "--password-stdin",
            ],
            cwd=REPO,
            env=env,
            stdin=ADMIN_PASSWORD + "\n",
            what="helrr user create",
        )
        out = _run(
            [*helrr, "robot", "register", ROBOT_NAME],
            cwd=REPO,
            env=env,
            what="helrr robot register",
        )
        token = next((word for word in out.split() if word.startswith("hlr_")), None)
        if token is None:
            raise StackError(f"helrr robot register printed no token: {out!r}")
        token_file = self.root / "robot-token"
        token_file.write_text(token + "\n", encoding="utf-8")
        token_file.chmod(0o600)

        self.link_port = free_port()
        self._spawn(
            "backend",
            [*helrr, "serve", "--port", str(self.port), "--link-port", str(self.link_port)],
            env,
        )
        self._wait_http()
        self.controller_available = self.with_controller and self._has_controller(helrr, env)
        if self.controller_available:
            self._spawn(
                "controller",
                [
                    *helrr,
                    "controller",
                    "--device",
                    str(DEVICE_FILE),
                    "--backend",
                    f"http://127.0.0.1:{self.link_port}",
                    "--robot-token-file",
                    str(token_file),
                    "--view-port",
                    "0",
                    "--data-dir",
                    str(self.root / "controller"),
                    "--seed",
                    "0",
                    "--period",
                    str(self.period_s),
                    "--max-missed-deadlines",
                    str(MISSED_DEADLINES),
                    "--sim-fault-socket",
                    str(self.fault_socket),
                ],
                env,
            )
            self._wait_robot_online()

    @staticmethod
    def _has_controller(helrr: list[str], env: dict[str, str]) -> bool:
        result = subprocess.run(
            [*helrr, "controller", "--help"], env=env, capture_output=True, timeout=60, check=False
        )
        return result.returncode == 0

    def _spawn(self, name: str, command: list[str], env: dict[str, str]) -> None:
        self._commands[name] = command
        log = (self.logs / f"{name}.log").open("ab")
        proc = subprocess.Popen(
            command, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
        )
        self._procs.append((name, proc, log))

    def _check_alive(self) -> None:
        for name, proc, _log in self._procs:
            if proc.poll() is not None:
                tail = (self.logs / f"{name}.log").read_text(errors="replace")[-3000:]
                raise StackError(f"{name} exited with {proc.returncode}; its log ends:\n{tail}")

    def _wait_http(self, timeout_s: float = 60.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self._check_alive()
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(f"{self.url}/api/v1/health", timeout=2.0).status_code == 200:
                    return
            time.sleep(0.2)
        raise StackError(f"the backend did not answer within {timeout_s} s (see {self.logs})")

    @contextlib.contextmanager
    def client(self) -> Iterator[httpx.Client]:
        """An httpx client signed in as the admin (cookie session, CSRF header set), closed
        on leaving the block."""
        client = httpx.Client(base_url=self.url, timeout=10.0)
        try:
            response = client.post(
                "/api/v1/auth/login", json={"username": ADMIN_USER, "password": ADMIN_PASSWORD}
            )
            response.raise_for_status()
            client.headers["X-CSRF-Token"] = client.cookies["helrr_csrf"]
            yield client
        finally:
            client.close()

    def _wait_robot_online(self, timeout_s: float = 60.0) -> None:
        deadline = time.monotonic() + timeout_s
        with self.client() as client:
            while time.monotonic() < deadline:
                self._check_alive()
                items = client.get("/api/v1/link/robots").json()["items"]
                for item in items:
                    if item["name"] == ROBOT_NAME and item["online"]:
                        self.robot_id = int(item["robot_id"])
                        return
                time.sleep(0.3)
        raise StackError(f"robot {ROBOT_NAME} did not come online in {timeout_s} s ({self.logs})")

    def kill(self, name: str) -> None:
        """Kill one of the stack's processes ("backend" or "controller") at once (SIGKILL, as
        a crash would): its own process group (it started one), so its children go too."""
        for entry in list(self._procs):
            proc_name, proc, log = entry
            if proc_name == name:
                if proc.poll() is None:
                    with contextlib.suppress(ProcessLookupError):
                        os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait(timeout=10)
                log.close()
                self._procs.remove(entry)

    def restart(self, name: str) -> None:
        """Start a killed process again with its first command line; waits until the backend
        answers or the robot is online again."""
        self._spawn(name, self._commands[name], self.env())
        if name == "backend":
            self._wait_http()
        else:
            self._wait_robot_online()

    def stop(self) -> None:
        """Stop the processes this stack started (controller first), each by its own pid."""
        for _name, proc, log in reversed(self._procs):
            if proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    proc.send_signal(signal.SIGINT)
                try:
                    proc.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(timeout=5)
            log.close()
        self._procs.clear()


@contextlib.contextmanager
def running_stack(root: Path, *, with_controller: bool = True) -> Iterator[Stack]:
    with Stack(root=root, with_controller=with_controller) as stack:
        yield stack
