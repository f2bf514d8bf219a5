"""Test support for the link: a fake backend speaking the real protocol over a real WebSocket,
a paced virtual clock, and a polling wait."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from typing import Any

from websockets.asyncio.server import Server, ServerConnection, serve

from controller.clock import SimClock
from controller.link.messages import (
    Ack,
    ControllerMessage,
    Event,
    Hello,
    Summary,
    Telemetry,
    encode,
    parse_controller_message,
)
from controller.link.messages import Error as ErrorMessage

TOKEN = "hlr_test-token"


class PacedClock(SimClock):
    """Virtual time that runs ``speedup`` times faster than the wall clock (not flat out), so
    a loop task leaves the CPU, the sockets and the client's timers room."""

    def __init__(self, speedup: float = 4.0) -> None:
        super().__init__()
        self.speedup = speedup
        self._origin = time.monotonic()

    async def sleep_until(self, deadline_s: float) -> None:
        await super().sleep_until(deadline_s)
        ahead = self.now() / self.speedup - (time.monotonic() - self._origin)
        if ahead > 0.002:
            await asyncio.sleep(ahead)


class FakeBackend:
    """The backend's side of the link: records every message, acks like the real endpoint
    (telemetry cumulatively up to the first gap, on the connection the frame came in on),
    sends commands on the newest connection, drops connections."""

    def __init__(self, *, acks: bool = True) -> None:
        self.acks = acks
        self.received: list[ControllerMessage] = []
        self.authorizations: list[str | None] = []
        self.hellos: list[Hello] = []
        self.chunks: dict[str, dict[int, Telemetry]] = {}
        self.events: dict[str, dict[int, Event]] = {}
        self.summaries: dict[str, Summary] = {}
        self.duplicates = 0
        self.ws: ServerConnection | None = None
        self.server: Server | None = None
        self.url = ""
        self.refuse_token = False
        self.ignored: set[int] = set()
        self.storing = True
        """False: frames are received and recorded, but neither stored nor acknowledged (as a
        backend that dies before it commits)."""

    async def start(self) -> None:
        self.server = await serve(self._handler, "127.0.0.1", 0, compression=None)
        port = next(iter(self.server.sockets)).getsockname()[1]
        self.url = f"ws://127.0.0.1:{port}/api/v1/robot/link"

    async def stop(self) -> None:
        if self.server is not None:
            self.server.close()
            await self.server.wait_closed()

    async def _handler(self, ws: ServerConnection) -> None:
        assert ws.request is not None
        self.authorizations.append(ws.request.headers.get("Authorization"))
        if self.refuse_token:
            await ws.close(1008, "unknown robot token")
            return
        self.ws = ws
        async for frame in ws:
            message = parse_controller_message(frame)
            self.received.append(message)
            if not self.storing and not isinstance(message, Hello):
                continue
            if isinstance(message, Hello):
                self.hellos.append(message)
            elif isinstance(message, Telemetry):
                if message.seq in self.ignored:
                    continue
                stored = self.chunks.setdefault(message.session_id, {})
                self.duplicates += message.seq in stored
                stored[message.seq] = message
                if self.acks:
                    upto = -1
                    while upto + 1 in stored:
                        upto += 1
                    if upto >= 0:
                        await ws.send(encode(Ack(session_id=message.session_id,
                                                 stream="telemetry", seq=upto)))  # fmt: skip
            elif isinstance(message, Event) and message.session_id is not None:
                events = self.events.setdefault(message.session_id, {})
                self.duplicates += message.seq in events
                events[message.seq] = message
                if self.acks:
                    ack = Ack(session_id=message.session_id, stream="event", seq=message.seq)
                    await ws.send(encode(ack))
            elif isinstance(message, Summary):
                self.summaries[message.session_id] = message
                if self.acks:
                    ack = Ack(session_id=message.session_id, stream="summary", seq=0)
                    await ws.send(encode(ack))

    async def send(self, message: Any) -> None:
        assert self.ws is not None
        await self.ws.send(message if isinstance(message, str) else encode(message))

    async def drop(self) -> None:
        assert self.ws is not None
        await self.ws.close(1011, "test: backend gone")

    def received_seqs(self, session_id: str) -> list[int]:
        return [m.seq for m in self.of(Telemetry) if m.session_id == session_id]

    def of(self, kind: type[Any]) -> list[Any]:
        return [m for m in self.received if isinstance(m, kind)]

    def states(self, session_id: str) -> list[str | None]:
        events = self.events.get(session_id, {})
        return [events[seq].state for seq in sorted(events) if events[seq].kind == "state"]

    def errors(self) -> list[ErrorMessage]:
        return self.of(ErrorMessage)


async def until(condition: Callable[[], bool], timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError("condition not met in time")
        await asyncio.sleep(0.01)
