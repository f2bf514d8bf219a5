"""One controller's live connection as the hub sees it (``RobotLink``): its socket, written only
on its own event loop, and the commands waiting for its answers."""

from __future__ import annotations

import asyncio
import datetime as dt
import threading
from collections.abc import Awaitable, Callable
from typing import Any

from pydantic import BaseModel

from backend.link.commands import CommandResult, _Pending
from controller.link.messages import encode

SendText = Callable[[str], Awaitable[None]]


class RobotLink:
    """One controller's live connection, as the hub sees it."""

    def __init__(
        self,
        *,
        robot_id: int,
        robot_name: str,
        send_text: SendText,
        close: Callable[[int, str], Awaitable[None]],
        software_version: str,
        view_port: int | None,
        state: str,
        session_id: str | None,
        connected_at: dt.datetime,
    ) -> None:
        self.robot_id = robot_id
        self.robot_name = robot_name
        self.software_version = software_version
        self.view_port = view_port
        self.state = state
        self.session_id = session_id
        self.connected_at = connected_at
        self.last_status: dict[str, Any] | None = None
        self.loop = asyncio.get_running_loop()
        self._send_text = send_text
        self._close = close
        self._send_lock = asyncio.Lock()
        self._pending: dict[str, _Pending] = {}
        self._lock = threading.Lock()
        self.closed = False

    @property
    def label(self) -> str:
        return f"robot {self.robot_name!r}"

    async def send(self, message: BaseModel) -> None:
        """Send a message on this link's socket, from any event loop."""
        await self._on_link_loop(self._send_locked(encode(message)))

    async def close(self, code: int, reason: str) -> None:
        """Close the socket (from any event loop)."""
        await self._on_link_loop(self._close(code, reason))

    async def _on_link_loop(self, coro: Awaitable[None]) -> None:
        if asyncio.get_running_loop() is self.loop:
            await coro
            return
        if self.loop.is_closed():
            raise ConnectionError(f"the link of {self.label} is gone")

        async def run() -> None:
            await coro

        await asyncio.wrap_future(asyncio.run_coroutine_threadsafe(run(), self.loop))

    async def _send_locked(self, text: str) -> None:
        async with self._send_lock:
            await self._send_text(text)

    def add_pending(self, pending: _Pending) -> None:
        with self._lock:
            self._pending[pending.request_id] = pending

    def remove_pending(self, request_id: str) -> None:
        with self._lock:
            self._pending.pop(request_id, None)

    def _take(self, match: Callable[[_Pending], bool]) -> list[_Pending]:
        with self._lock:
            taken = [pending for pending in self._pending.values() if match(pending)]
            for pending in taken:
                del self._pending[pending.request_id]
        return taken

    def observe_state(self, state: str, session_id: str | None) -> None:
        """A state the controller reported (state event or status): confirm what it answers."""
        self.state = state
        for pending in self._take(
            lambda p: (
                state in p.expect.states
                and (p.expect.session_id is None or p.expect.session_id == session_id)
            )
        ):
            pending.resolve(CommandResult(pending.request_id, "done", state=state))

    def observe_parameter_change(self, request_id: str, change_id: int | None) -> bool:
        """The controller applied the parameter change of ``request_id`` (stored as
        ``change_id``); returns whether a command was waiting for it."""
        taken = self._take(lambda p: p.request_id == request_id and p.expect.parameter_change)
        for pending in taken:
            pending.resolve(CommandResult(request_id, "done", parameter_change_id=change_id))
        return bool(taken)

    def observe_error(self, request_id: str, reason: str) -> bool:
        """The controller refused ``request_id``; returns whether a command was waiting."""
        taken = self._take(lambda p: p.request_id == request_id)
        for pending in taken:
            pending.resolve(CommandResult(request_id, "refused", reason=reason))
        return bool(taken)

    def fail_all(self, reason: str) -> None:
        """The link closed: every waiting command ends as offline."""
        self.closed = True
        for pending in self._take(lambda _p: True):
            pending.resolve(CommandResult(pending.request_id, "offline", reason=reason))
