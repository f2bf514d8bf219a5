"""Fault injection into a running simulated robot, for tests and demonstrations (debug only).

``helrr controller --sim-fault-socket PATH`` opens a Unix socket at PATH (mode 0600, so only
the controller's own user can reach it) through which a test injects the simulator's faults
(``controller.robot.sim.FAULT_TYPES``) into the live ``SimRobot``, exactly as
``SimRobot.inject`` does in the unit tests: the safety supervisor, the link and the UI then
see what they would see on a real fault. It exists only for the simulator: the controller
refuses the option for any other driver, so no real robot ever has it.

The protocol is one JSON object per line each way::

    → {"kind": "drive_fault", "duration_s": 1.0}           (other keys: the fault's fields)
    ← {"ok": true, "kind": "drive_fault", "start_s": 12.5, "end_s": 13.5}
    → {"kind": "clear"}                                      (ends every injected fault)
    ← {"ok": true, "kind": "clear"}
    ← {"ok": false, "error": "unknown fault kind 'x' (known: ...)"}

Requests run on the controller's event loop between ticks, like the view's requests.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import os
from pathlib import Path
from typing import Any, Final

from controller.robot.sim import FAULT_TYPES, SimRobot

__all__ = ["FaultSocket", "apply_fault_request", "inject_fault"]

logger = logging.getLogger(__name__)

MAX_REQUEST_BYTES: Final = 4096


def apply_fault_request(robot: SimRobot, request: Any) -> dict[str, Any]:
    """Carry out one request on ``robot``; the answer (never raises for bad input).

    Input: the decoded JSON object (see the module text). Output: ``{"ok": True, ...}`` with
    the fault's window on the robot's clock (s), or ``{"ok": False, "error": reason}``.
    """
    if not isinstance(request, dict) or not isinstance(request.get("kind"), str):
        return {"ok": False, "error": 'expected a JSON object with a "kind"'}
    fields = dict(request)
    kind = fields.pop("kind")
    if kind == "clear":
        robot.clear_faults()
        return {"ok": True, "kind": "clear"}
    cls = FAULT_TYPES.get(kind)
    if cls is None:
        known = ", ".join(sorted([*FAULT_TYPES, "clear"]))
        return {"ok": False, "error": f"unknown fault kind {kind!r} (known: {known})"}
    duration = fields.pop("duration_s", None)
    if duration is not None and (
        isinstance(duration, bool)
        or not isinstance(duration, int | float)
        or not math.isfinite(duration)
    ):
        return {"ok": False, "error": f"duration_s must be a number of seconds, got {duration!r}"}
    try:
        fault = cls(**fields)
        injected = robot.inject(fault, duration_s=None if duration is None else float(duration))
    except (TypeError, ValueError) as exc:
        return {"ok": False, "error": f"{kind}: {exc}"}
    end = None if math.isinf(injected.end_s) else injected.end_s
    return {"ok": True, "kind": kind, "start_s": injected.start_s, "end_s": end}


class FaultSocket:
    """The Unix socket server of the module text, bound to one ``SimRobot``."""

    def __init__(self, robot: SimRobot, path: Path) -> None:
        self.robot = robot
        self.path = path
        self._server: asyncio.AbstractServer | None = None

    async def start(self) -> None:
        """Bind the socket (a stale file at the path is replaced); raises OSError."""
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        old_umask = os.umask(0o177)
        try:
            self._server = await asyncio.start_unix_server(
                self._serve, path=str(self.path), limit=MAX_REQUEST_BYTES
            )
        finally:
            os.umask(old_umask)
        logger.warning("DEBUG: simulator fault injection is open at %s", self.path)

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
            self._server = None
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            while line := await reader.readline():
                try:
                    request = json.loads(line)
                except ValueError as exc:
                    answer: dict[str, Any] = {"ok": False, "error": f"not JSON: {exc}"}
                else:
                    answer = apply_fault_request(self.robot, request)
                    logger.warning("DEBUG: sim fault request %s -> %s", request, answer)
                writer.write((json.dumps(answer) + "\n").encode())
                await writer.drain()
        except (ConnectionError, asyncio.LimitOverrunError, ValueError) as exc:
            logger.info("fault socket client dropped: %s", exc)
        finally:
            writer.close()
            with contextlib.suppress(ConnectionError):
                await writer.wait_closed()


def inject_fault(path: Path, request: dict[str, Any], timeout_s: float = 5.0) -> dict[str, Any]:
    """Send one request to a running controller's fault socket and return its answer (a
    blocking helper for tests and scripts)."""
    import socket  # noqa: PLC0415 - only the client side needs it

    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        sock.settimeout(timeout_s)
        sock.connect(str(path))
        sock.sendall((json.dumps(request) + "\n").encode())
        data = b""
        while not data.endswith(b"\n"):
            chunk = sock.recv(4096)
            if not chunk:
                break
            data += chunk
    answer: dict[str, Any] = json.loads(data)
    return answer
