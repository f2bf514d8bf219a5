"""One Modbus TCP connection with several requests in flight, matched by transaction id.

``ModbusLink`` is the transport of ``ModbusRobot``: :meth:`ModbusLink.send` writes a request
frame and returns at once with an :class:`Exchange`; the answer is matched to it by its MBAP
transaction id when it arrives (on the event loop, while the control loop sleeps or plans), is
checked against the request there and then, and its arrival time is recorded. A caller awaits
an exchange only when it needs its answer (:meth:`ModbusLink.wait`); a command nobody awaits is
still checked, and a failed or missing answer is kept for the driver to collect
(:meth:`ModbusLink.take_failures`). An answer whose transaction id is not pending (it came after
its request was given up) is counted and dropped, never taken for another request's.

:class:`PrefetchTimer` is the one-shot timer the driver sends its next state read with, half way
between two control ticks.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable
from typing import Final

from controller.clock import TimerFd
from controller.robot.base import CommTimeout, RobotError
from controller.robot.mbap import Expected, Reply, check_reply, decode_reply, split_frames
from controller.robot.registers import WORD_MAX, DriverError

logger = logging.getLogger(__name__)

MAX_IN_FLIGHT: Final = 32
"""Requests pending at once; more means answers stopped coming (the timeout says so first)."""


class Exchange:
    """One request and, once it arrives, its answer.

    ``reply`` is the checked answer, or ``error`` what went wrong (a Modbus exception, an answer
    that does not fit the request, no answer by ``deadline``, the connection lost);
    ``received_s`` the time the answer arrived, on the driver's clock. ``echo`` is whatever the
    sender wants to remember with the request (the heartbeat a state read must echo).
    """

    __slots__ = (
        "deadline", "done", "echo", "error", "expected", "on_done", "received_s", "reply", "what",
    )  # fmt: skip

    def __init__(self, what: str, expected: Expected, deadline: float, echo: int | None) -> None:
        self.what = what
        self.expected = expected
        self.deadline = deadline
        self.echo = echo
        self.done = asyncio.Event()
        self.reply: Reply | None = None
        self.error: RobotError | None = None
        self.received_s = 0.0
        self.on_done: Callable[[], None] | None = None
        """Called once the exchange is done (answered, failed or given up)."""

    def finish(self) -> None:
        self.done.set()
        callback, self.on_done = self.on_done, None
        if callback is not None:
            callback()


class _Protocol(asyncio.Protocol):
    def __init__(self, link: ModbusLink) -> None:
        self._link = link
        self._buffer = bytearray()

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self._link.transport_ready(transport)

    def data_received(self, data: bytes) -> None:
        self._buffer += data
        try:
            frames, used = split_frames(self._buffer)
        except DriverError as exc:
            self._link.lose(exc)
            return
        del self._buffer[:used]
        for frame in frames:
            self._link.answer(frame)

    def connection_lost(self, exc: Exception | None) -> None:
        self._link.lose(CommTimeout(f"connection closed: {exc!r}" if exc else "connection closed"))


class ModbusLink:
    """A pipelined Modbus TCP connection to one unit (see the module docstring).

    Inputs: ``endpoint`` (named in errors), ``unit_id``, ``timeout_s`` (how long a request may
    wait for its answer, s) and ``now`` (the clock arrival times are taken on, s).
    """

    def __init__(
        self, endpoint: str, unit_id: int, timeout_s: float, now: Callable[[], float]
    ) -> None:
        self.endpoint = endpoint
        self.unit_id = unit_id
        self.timeout_s = timeout_s
        self._now = now
        self._transport: asyncio.WriteTransport | None = None
        self._pending: dict[int, Exchange] = {}
        self._unwatched: list[Exchange] = []
        self._failures: list[RobotError] = []
        self._transaction = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self.closed_by: RobotError | None = None
        """Why the connection ended (None while it is open)."""
        self.late_answers = 0
        """Answers that arrived after their request was given up (or matched none)."""

    async def open(self, host: str, port: int) -> None:
        """Connect within ``timeout_s``; CommTimeout otherwise."""
        self._loop = asyncio.get_running_loop()
        try:
            async with asyncio.timeout(self.timeout_s):
                await self._loop.create_connection(lambda: _Protocol(self), host, port)
        except (TimeoutError, OSError) as exc:
            raise CommTimeout(f"cannot connect to {self.endpoint}: {exc!r}") from exc

    def transport_ready(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.WriteTransport)
        self._transport = transport

    @property
    def connected(self) -> bool:
        return self._transport is not None and self.closed_by is None

    @property
    def in_flight(self) -> int:
        return len(self._pending)

    def close(self) -> None:
        """Close the connection; requests still pending fail with CommTimeout."""
        self.lose(CommTimeout("connection closed by the driver"))

    def send(
        self,
        what: str,
        build: Callable[[int], tuple[bytes, Expected]],
        *,
        echo: int | None = None,
        watched: bool = True,
    ) -> Exchange:
        """Write one request and return without waiting for its answer.

        ``build(transaction_id)`` returns the frame and its expected answer (an ``encode_*`` of
        ``controller.robot.mbap``). An unwatched request's failure is kept for
        :meth:`take_failures`. Raises CommTimeout when not connected or when too many requests
        are pending.
        """
        if self._transport is None or self.closed_by is not None:
            raise CommTimeout(f"{what}: not connected to {self.endpoint}")
        if len(self._pending) >= MAX_IN_FLIGHT:
            raise CommTimeout(
                f"{what}: {len(self._pending)} requests to {self.endpoint} unanswered"
            )
        self._transaction = self._transaction % WORD_MAX + 1
        while self._transaction in self._pending:  # only after 65535 requests without answers
            self._transaction = self._transaction % WORD_MAX + 1
        frame, expected = build(self._transaction)
        assert self._loop is not None
        exchange = Exchange(what, expected, self._loop.time() + self.timeout_s, echo)
        self._pending[self._transaction] = exchange
        if not watched:
            self._unwatched.append(exchange)
        self._transport.write(frame)
        return exchange

    async def wait(self, exchange: Exchange) -> Reply:
        """The checked answer of ``exchange``, waiting for it until its deadline at most.

        Raises CommTimeout (no answer by the deadline, connection lost) or DriverError (a
        Modbus exception, an answer that does not fit the request).
        """
        if not exchange.done.is_set():
            assert self._loop is not None
            try:
                async with asyncio.timeout_at(exchange.deadline):
                    await exchange.done.wait()
            except TimeoutError:
                self._expire(exchange)
        if exchange.error is not None:
            raise exchange.error
        assert exchange.reply is not None
        return exchange.reply

    def overdue(self, exchange: Exchange) -> bool:
        """Whether ``exchange`` is past its deadline (answered or not)."""
        assert self._loop is not None
        return self._loop.time() >= exchange.deadline

    def take_failures(self) -> list[RobotError]:
        """The failures of unwatched requests since the last call: error answers, and requests
        past their deadline without an answer (which are given up now)."""
        if self._unwatched:
            assert self._loop is not None
            now = self._loop.time()
            still: list[Exchange] = []
            for exchange in self._unwatched:
                if not exchange.done.is_set() and now >= exchange.deadline:
                    self._expire(exchange)
                if exchange.done.is_set():
                    if exchange.error is not None:
                        self._failures.append(exchange.error)
                else:
                    still.append(exchange)
            self._unwatched = still
        failures, self._failures = self._failures, []
        return failures

    def _expire(self, exchange: Exchange) -> None:
        for transaction, pending in self._pending.items():
            if pending is exchange:
                del self._pending[transaction]
                break
        exchange.error = CommTimeout(
            f"{exchange.what}: no answer from {self.endpoint} within {self.timeout_s * 1e3:g} ms"
        )
        exchange.finish()

    def answer(self, frame: bytes) -> None:
        """Match an answer frame to its request and check it (called by the protocol)."""
        received_s = self._now()
        try:
            reply = decode_reply(frame)
        except DriverError as exc:
            self.lose(DriverError(f"{self.endpoint}: {exc}"))
            return
        exchange = self._pending.pop(reply.transaction_id, None)
        if exchange is None:
            self.late_answers += 1
            logger.debug("%s: late answer %d dropped", self.endpoint, reply.transaction_id)
            return
        try:
            check_reply(reply, exchange.expected, self.unit_id)
        except DriverError as exc:
            exchange.error = DriverError(f"{exchange.what}: {self.endpoint} answered {exc}")
        else:
            exchange.reply = reply
        exchange.received_s = received_s
        exchange.finish()

    def lose(self, reason: RobotError) -> None:
        """End the connection: every pending request fails with ``reason``."""
        if self.closed_by is None:
            self.closed_by = reason
        if self._transport is not None:
            self._transport.abort()
        pending, self._pending = self._pending, {}
        for exchange in pending.values():
            exchange.error = CommTimeout(f"{exchange.what}: {self.endpoint}: {reason}")
            exchange.finish()


class PrefetchTimer:
    """Calls ``send`` once, ``delay_s`` after :meth:`arm`, on the running event loop.

    A timerfd where Linux has one (asyncio's own timers wake in whole milliseconds, too late
    for half of a 2 ms period), else ``loop.call_later``.
    """

    def __init__(self, send: Callable[[], None]) -> None:
        self._send = send
        self._loop = asyncio.get_running_loop()
        self._handle: asyncio.TimerHandle | None = None
        self._armed = False
        try:
            self._timer: TimerFd | None = TimerFd()
        except OSError:
            self._timer = None
        else:
            self._loop.add_reader(self._timer.fd, self._fire)

    @property
    def loop(self) -> asyncio.AbstractEventLoop:
        return self._loop

    def arm(self, delay_s: float) -> None:
        self._armed = True
        if self._timer is not None:
            self._timer.arm(time.monotonic() + delay_s)
        else:
            self._handle = self._loop.call_later(delay_s, self._fire)

    def cancel(self) -> bool:
        """Disarm; True if it was armed and had not fired yet."""
        was_armed, self._armed = self._armed, False
        if self._timer is not None:
            self._timer.disarm()
            self._timer.consume()
        elif self._handle is not None:
            self._handle.cancel()
            self._handle = None
        return was_armed

    def _fire(self) -> None:
        if self._timer is not None and not self._timer.consume():
            return
        if self._armed:
            self._armed = False
            self._send()

    def close(self) -> None:
        self.cancel()
        if self._timer is not None:
            if not self._loop.is_closed():
                self._loop.remove_reader(self._timer.fd)
            self._timer.close()
            self._timer = None
