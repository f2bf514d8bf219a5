"""The API process's supervision of its link workers (``backend.link.worker``).

The supervisor binds the link port once and starts ``workers`` processes that all accept on it;
a worker that exits is logged as an error and started again (after 0.5 s, doubling up to 10 s
while it keeps dying young). Meanwhile the kernel keeps new robot connections in the socket's
backlog, and a robot whose link died reconnects and resends from its journal what was not
acknowledged: nothing acknowledged is lost, because an ack is sent only after the commit. The
health route reports each worker (alive, pid, restarts, last exit) so a worker that cannot stay
up is visible. Workers run in sessions of their own (a terminal's Ctrl-C reaches the API
process, which stops them in order) and each is asked to be killed with its parent
(``PR_SET_PDEATHSIG``), so that a killed API process leaves no orphan holding the port.
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from typing import Final

logger = logging.getLogger(__name__)

RESTART_MIN_S: Final = 0.5
RESTART_MAX_S: Final = 10.0
YOUNG_S: Final = 10.0
"""A worker that dies within this long of its start restarts after a growing delay."""
STOP_TIMEOUT_S: Final = 10.0
POLL_S: Final = 0.2
BACKLOG: Final = 1024


@dataclass(slots=True)
class WorkerState:
    """What the health route shows of one link worker."""

    index: int
    process: subprocess.Popen[bytes] | None = None
    started_monotonic_s: float = 0.0
    restarts: int = 0
    last_exit: int | None = None
    restart_at_s: float | None = None
    delay_s: float = RESTART_MIN_S

    @property
    def alive(self) -> bool:
        return self.process is not None and self.process.poll() is None

    def report(self) -> dict[str, object]:
        return {
            "index": self.index,
            "alive": self.alive,
            "pid": self.process.pid if self.alive and self.process is not None else None,
            "restarts": self.restarts,
            "last_exit": self.last_exit,
        }


def bind_link_socket(host: str, port: int) -> socket.socket:
    """The listening socket of the link port (inheritable, for the workers)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError:
        sock.close()
        raise
    sock.listen(BACKLOG)
    sock.set_inheritable(True)
    return sock


class LinkSupervisor:
    """Start, watch and restart the link workers of this API process.

    Args:
        sock: the bound, listening link socket (:func:`bind_link_socket`).
        workers: how many worker processes accept on it.
        env: the workers' environment (settings, including ``HELRR_LINK_IPC_SOCKET``).
    """

    def __init__(self, sock: socket.socket, *, workers: int, env: dict[str, str]) -> None:
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.sock = sock
        self.env = env
        self.workers = [WorkerState(index) for index in range(workers)]
        self._stopping = threading.Event()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None

    @property
    def port(self) -> int:
        return int(self.sock.getsockname()[1])

    def argv(self, index: int) -> list[str]:
        return [sys.executable, "-m", "backend.link.worker", "--fd", str(self.sock.fileno()),
                "--index", str(index), "--parent", str(os.getpid())]  # fmt: skip

    def start(self) -> None:
        with self._lock:
            for worker in self.workers:
                self._spawn(worker)
        self._thread = threading.Thread(target=self._watch, name="link-supervisor", daemon=True)
        self._thread.start()

    def _spawn(self, worker: WorkerState) -> None:
        worker.process = subprocess.Popen(
            self.argv(worker.index), env=self.env, pass_fds=(self.sock.fileno(),),
            stdin=subprocess.DEVNULL, start_new_session=True,
        )  # fmt: skip
        worker.started_monotonic_s = time.monotonic()
        worker.restart_at_s = None
        logger.info("link worker %s started (pid %s) on port %s",
                    worker.index, worker.process.pid, self.port)  # fmt: skip

    def _watch(self) -> None:
        while not self._stopping.wait(POLL_S):
            with self._lock:
                if self._stopping.is_set():
                    return
                now = time.monotonic()
                for worker in self.workers:
                    self._check(worker, now)

    def _check(self, worker: WorkerState, now: float) -> None:
        process = worker.process
        if worker.restart_at_s is None and process is not None and process.poll() is not None:
            worker.last_exit = process.returncode
            young = now - worker.started_monotonic_s < YOUNG_S
            worker.delay_s = min(RESTART_MAX_S, worker.delay_s * 2) if young else RESTART_MIN_S
            worker.restart_at_s = now + worker.delay_s
            logger.error(
                "link worker %s (pid %s) exited with status %s: its robots reconnect and "
                "resend; restarting it in %.1f s", worker.index, process.pid,
                process.returncode, worker.delay_s,
            )  # fmt: skip
        if worker.restart_at_s is not None and now >= worker.restart_at_s:
            worker.restarts += 1
            try:
                self._spawn(worker)
            except OSError as exc:
                logger.error("link worker %s cannot start: %s", worker.index, exc)
                worker.restart_at_s = now + RESTART_MAX_S

    def report(self) -> list[dict[str, object]]:
        with self._lock:
            return [worker.report() for worker in self.workers]

    def stop(self) -> None:
        """Stop the workers (SIGTERM, then SIGKILL after ``STOP_TIMEOUT_S``) and the socket."""
        self._stopping.set()
        with self._lock:
            processes = [w.process for w in self.workers if w.process is not None]
            for process in processes:
                if process.poll() is None:
                    process.send_signal(signal.SIGTERM)
            for process in processes:
                try:
                    process.wait(STOP_TIMEOUT_S)
                except subprocess.TimeoutExpired:
                    logger.warning("link worker pid %s did not stop: killing it", process.pid)
                    process.kill()
                    process.wait()
        if self._thread is not None:
            self._thread.join(STOP_TIMEOUT_S)
        self.sock.close()
