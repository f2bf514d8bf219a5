"""Session commands from the API to a robot's controller, and how they end.

A command is a backend → controller message with a ``request_id``; it ends ``done`` (the
controller reports the state it asked for, or applies the parameter change carrying the id),
``refused`` (the controller's ``error`` naming the request), ``offline`` or ``timeout``. The
:class:`Expectation` says what confirms a command; it travels as JSON with a command relayed to
the worker that holds the robot's link (``backend.link.hub``), and the :class:`CommandResult`
comes back the same way.

Errors a route can raise as they are (mapped to HTTP by ``backend.errors``)::

    RobotOffline (Conflict, 409)       the robot has no live link
    CommandRefused (Conflict, 409)     the controller answered ``error`` with a reason
    CommandTimeout (ApiError, 504)     no answer within the timeout
"""

from __future__ import annotations

import asyncio
import secrets
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

from backend.errors import ApiError, Conflict

CommandOutcome = Literal["done", "refused", "timeout", "offline"]


class LinkError(ApiError):
    """Base of the live-link errors the API reports."""


class RobotOffline(LinkError, Conflict):  # noqa: N818 - reads as the condition
    """The robot has no live link to this backend."""


class CommandRefused(LinkError, Conflict):  # noqa: N818 - reads as the condition
    """The controller refused the command; the text carries its reason."""


class CommandTimeout(LinkError):  # noqa: N818 - reads as the condition
    """The controller did not confirm the command in time (HTTP 504)."""

    status_code = 504


@dataclass(frozen=True, slots=True)
class Expectation:
    """What confirms a command: a reported controller state in ``states`` (for the session
    ``session_id`` when given), or, with ``parameter_change``, the applied parameter change that
    carries the request id, or with ``direction``, the change of direction that carries it."""

    states: frozenset[str] = frozenset()
    session_id: str | None = None
    parameter_change: bool = False
    direction: bool = False

    def to_json(self) -> dict[str, Any]:
        return {
            "states": sorted(self.states),
            "session_id": self.session_id,
            "parameter_change": self.parameter_change,
            "direction": self.direction,
        }

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> Expectation:
        return cls(
            states=frozenset(str(state) for state in data.get("states", ())),
            session_id=data.get("session_id"),
            parameter_change=bool(data.get("parameter_change", False)),
            direction=bool(data.get("direction", False)),
        )


@dataclass(frozen=True, slots=True)
class CommandResult:
    """How a command ended: ``done`` (with the confirming ``state`` or the stored
    ``parameter_change_id``), ``refused`` or ``offline`` (with ``reason``), or ``timeout``."""

    request_id: str
    outcome: CommandOutcome
    reason: str | None = None
    state: str | None = None
    parameter_change_id: int | None = None

    def raise_for_outcome(self, robot_label: str) -> CommandResult:
        """Self when done; otherwise the API error saying why, naming the robot."""
        if self.outcome == "done":
            return self
        if self.outcome == "offline":
            raise RobotOffline(self.reason or f"{robot_label} is offline")
        if self.outcome == "refused":
            raise CommandRefused(f"{robot_label} refused the command: {self.reason}")
        raise CommandTimeout(self.reason or f"{robot_label} did not confirm the command in time")


def _resolve_on(loop: asyncio.AbstractEventLoop, future: asyncio.Future[Any], value: Any) -> None:
    def resolve() -> None:
        if not future.done():
            future.set_result(value)

    try:
        running = asyncio.get_running_loop()
    except RuntimeError:
        running = None
    if running is loop:
        resolve()
    elif not loop.is_closed():
        loop.call_soon_threadsafe(resolve)


@dataclass(slots=True)
class _Pending:
    request_id: str
    expect: Expectation
    loop: asyncio.AbstractEventLoop
    future: asyncio.Future[CommandResult]

    def resolve(self, result: CommandResult) -> None:
        _resolve_on(self.loop, self.future, result)


def new_request_id() -> str:
    """A fresh command request id (random, 16 hex characters)."""
    return secrets.token_hex(8)
