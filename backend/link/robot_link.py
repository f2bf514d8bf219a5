"""One controller's live connection as the hub sees it (``RobotLink``): its socket, written only
on its own event loop, and the commands waiting for its answers."""

from __future__ import annotations

import asyncio
import datetime as dt
import threading
from collections.abc import Awaitable, Callable
from typing import Any, Final

from pydantic import BaseModel

from backend.link.commands import CommandResult, _Pending
from controller.link.messages import Event, encode
from controller.safety_texts import describe as describe_safety

SendText = Callable[[str], Awaitable[None]]

LATCHED_STATES: Final = frozenset({"fault", "estop"})
"""Controller states that hold until an explicit reset."""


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
        self.cause: dict[str, Any] | None = (
            {"state": state, "kind": state, "message": "it was latched before it connected",
             "session_id": session_id, "time_s": None}
            if state in LATCHED_STATES else None
        )  # fmt: skip
        """Why the robot is latched in fault or e-stop (see :meth:`observe_latch`), else None."""
        self._last_safety: dict[str, Any] | None = None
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

    def observe_latch(self, event: Event) -> bool:
        """Keep the cause of a latched state from the controller's events: the last safety
        event before a state event into fault or estop (or that state change itself), cleared
        when the robot leaves the latch. Returns whether the cause changed."""
        before = self.cause
        if event.kind == "safety" and event.safety is not None:
            text = describe_safety(event.safety.kind)
            self._last_safety = {
                "kind": event.safety.kind,
                "message": event.safety.message,
                "text": {"title": text.title, "happened": text.happened, "todo": text.todo},
                "session_id": event.session_id,
                "time_s": event.time_s,
            }
        elif event.kind == "state" and event.state is not None:
            if event.state in LATCHED_STATES:
                self.cause = {"state": event.state, **(self._last_safety or {
                    "kind": event.state,
                    "message": f"the controller went from {event.previous_state} to "
                               f"{event.state}",
                    "session_id": event.session_id,
                    "time_s": event.time_s,
                })}  # fmt: skip
            else:
                self.cause = None
                self._last_safety = None
        return self.cause != before

    def observe_executed(self, request_ids: list[str], state: str) -> None:
        """The controller carried out these commands (e-stops): done, answered with the state
        the robot is in now, even if another client's reset has moved it on since."""
        if request_ids:
            wanted = set(request_ids)
            for pending in self._take(lambda p: p.request_id in wanted):
                pending.resolve(CommandResult(pending.request_id, "done", state=state))

    def observe_parameter_change(self, request_id: str, change_id: int | None) -> bool:
        """The controller applied the parameter change of ``request_id`` (stored as
        ``change_id``); returns whether a command was waiting for it."""
        taken = self._take(lambda p: p.request_id == request_id and p.expect.parameter_change)
        for pending in taken:
            pending.resolve(CommandResult(request_id, "done", parameter_change_id=change_id))
        return bool(taken)

    def observe_direction(self, request_id: str) -> bool:
        """The controller reversed the session's direction for ``request_id``; returns whether
        a command was waiting for it."""
        taken = self._take(lambda p: p.request_id == request_id and p.expect.direction)
        for pending in taken:
            pending.resolve(CommandResult(request_id, "done", state=self.state))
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
