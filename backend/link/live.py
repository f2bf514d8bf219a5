"""Live streams to browsers: decimated telemetry, robot status and events, fanned out per channel.

Channels (names are plain text; with Redis they are prefixed by ``settings.redis_prefix``):

- ``session.<id>``: one running session — ``telemetry`` (decimated samples), ``event``
  (state changes, applied parameter changes, safety events), ``session`` (status changes),
  ``status`` (the controller's status while it runs this session) and ``robot`` (its robot went
  on- or offline).
- ``robots``: every robot's presence and status (``robot`` messages).
- ``sessions``: every session's status changes (``session`` messages, as on its own channel),
  for pages that list sessions or robots.
- ``robot.<id>.command`` and ``reply.<worker>``: session commands relayed between workers
  (``backend.link.hub``); browsers never see these.
- ``interest``: which sessions each worker's browsers watch (``backend.link.hub``), so that the
  worker holding a robot's link builds the live telemetry of a chunk only when someone watches.

Every message is one JSON object with a ``type``; see :func:`telemetry_message` for the sample
layout. Delivery never blocks a publisher: each browser has a :class:`ClientQueue` of bounded
length that drops its oldest message when the browser falls behind (and tells it how many it
missed), so a slow browser never slows another one, nor the robot link's ingest.

A single process needs nothing but itself (:class:`LocalBroker`). With ``REDIS_URL`` set,
:class:`RedisBroker` carries every message through Redis pub/sub, so that several uvicorn
workers share the streams: the worker holding a robot's link publishes, the worker holding a
browser's socket delivers. Publishing goes through a bounded outbox drained by a task, so the
ingest path never waits on Redis either.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from contextlib import suppress
from typing import Any, Final, Protocol

import numpy as np
import numpy.typing as npt

from controller.telemetry import COLUMN_NAMES

logger = logging.getLogger(__name__)

LIVE_MAX_RATE_HZ: Final = 60.0
"""Highest sample rate of the live telemetry stream."""
CLIENT_QUEUE_MESSAGES: Final = 256
"""Messages a browser may fall behind by before its oldest are dropped (~25 s of telemetry)."""
OUTBOX_MESSAGES: Final = 10_000
"""Messages waiting for Redis before the oldest is dropped (Redis down or slow)."""

Deliver = Callable[[str, str], None]
"""``deliver(channel, text)``: hand one published message to the local subscribers."""


SESSION_PREFIX: Final = "session."


def session_channel(session_id: int) -> str:
    """The channel of one session's live stream."""
    return f"{SESSION_PREFIX}{session_id}"


ROBOTS_CHANNEL: Final = "robots"
SESSIONS_CHANNEL: Final = "sessions"


def live_every(period_s: float, max_rate_hz: float = LIVE_MAX_RATE_HZ) -> int:
    """Keep every k-th tick so that the live rate is at most ``max_rate_hz``.

    Input: the control period, s. Output: k ≥ 1 (500 Hz → 9, i.e. 55.6 Hz; 100 Hz → 2).
    """
    if not period_s > 0 or not math.isfinite(period_s):
        raise ValueError(f"period_s must be a positive number, got {period_s}")
    return max(1, math.ceil((1.0 / period_s) / max_rate_hz - 1e-9))


def _json_list(values: npt.NDArray[Any]) -> list[Any]:
    items: list[Any] = values.tolist()
    if values.dtype.kind == "f" and not bool(np.isfinite(values).all()):
        # JSON has no NaN or infinity: a non-finite sample travels as null.
        return [value if math.isfinite(value) else None for value in items]
    return items


def telemetry_message(
    *,
    session_id: int,
    seq: int,
    columns: Mapping[str, npt.NDArray[Any]],
    period_s: float,
    every: int,
) -> dict[str, Any] | None:
    """The live ``telemetry`` message of one chunk: the samples whose tick is a multiple of
    ``every``, every column of ``controller.telemetry.TELEMETRY_COLUMNS`` as a list (non-finite
    floats as null), or None when the chunk holds no such tick.

    ``{"type": "telemetry", "session_id", "seq", "period_s", "every", "n_samples",
    "columns": {"tick": [...], "t_s": [...], "mcf_raw_n": [...], ...}}``
    """
    ticks = columns["tick"]
    keep = np.flatnonzero(ticks % every == 0) if every > 1 else np.arange(len(ticks))
    if len(keep) == 0:
        return None
    return {
        "type": "telemetry",
        "session_id": session_id,
        "seq": seq,
        "period_s": period_s,
        "every": every,
        "n_samples": len(keep),
        "columns": {name: _json_list(columns[name][keep]) for name in COLUMN_NAMES},
    }


class ClientQueue:
    """One subscriber's bounded queue of encoded messages: never blocks the publisher.

    ``offer`` may be called from any thread or event loop; ``get`` waits on the loop of the
    subscriber. When full, the oldest message is dropped and counted in ``dropped``.
    """

    def __init__(self, maxlen: int = CLIENT_QUEUE_MESSAGES) -> None:
        if maxlen < 1:
            raise ValueError(f"maxlen must be >= 1, got {maxlen}")
        self._items: deque[str] = deque(maxlen=maxlen)
        self._lock = threading.Lock()
        self._ready = asyncio.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self.maxlen = maxlen
        self.dropped = 0
        self._unreported = 0

    def __len__(self) -> int:
        return len(self._items)

    def offer(self, text: str) -> None:
        """Append a message, dropping the oldest one when full."""
        with self._lock:
            if len(self._items) == self.maxlen:
                self.dropped += 1
                self._unreported += 1
            self._items.append(text)
        loop = self._loop
        if loop is None:
            return
        try:
            running = asyncio.get_running_loop()
        except RuntimeError:
            running = None
        if running is loop:
            self._ready.set()
        elif not loop.is_closed():
            loop.call_soon_threadsafe(self._ready.set)

    def take_dropped(self) -> int:
        """How many messages were dropped since the last call."""
        with self._lock:
            count, self._unreported = self._unreported, 0
            return count

    def get_nowait(self) -> str | None:
        """The oldest message, or None when empty."""
        with self._lock:
            return self._items.popleft() if self._items else None

    async def get(self) -> str:
        """Wait for and return the oldest message."""
        self._loop = asyncio.get_running_loop()
        while True:
            with self._lock:
                if self._items:
                    return self._items.popleft()
                self._ready.clear()
            await self._ready.wait()


class LiveFanOut:
    """Channel → the local subscribers' queues. Thread-safe; ``deliver`` is O(subscribers).

    ``on_change(channel)`` (optional) is called, outside the lock, whenever a channel gains its
    first subscriber or loses its last one.
    """

    def __init__(self, on_change: Callable[[str], None] | None = None) -> None:
        self._channels: dict[str, set[ClientQueue]] = {}
        self._lock = threading.Lock()
        self._on_change = on_change

    def subscribe(
        self, channel: str, maxlen: int = CLIENT_QUEUE_MESSAGES, *, queue: ClientQueue | None = None
    ) -> ClientQueue:
        """A queue receiving every message later delivered on ``channel``: a new one, or
        ``queue`` (one browser's queue may follow several channels)."""
        queue = ClientQueue(maxlen) if queue is None else queue
        with self._lock:
            queues = self._channels.setdefault(channel, set())
            first = not queues
            queues.add(queue)
        if first and self._on_change is not None:
            self._on_change(channel)
        return queue

    def unsubscribe(self, channel: str, queue: ClientQueue) -> None:
        with self._lock:
            queues = self._channels.get(channel)
            if queues is None:
                return
            queues.discard(queue)
            last = not queues
            if last:
                del self._channels[channel]
        if last and self._on_change is not None:
            self._on_change(channel)

    def subscribers(self, channel: str) -> int:
        with self._lock:
            return len(self._channels.get(channel, ()))

    def watched_sessions(self) -> list[int]:
        """The sessions whose channel has a local subscriber, ascending."""
        with self._lock:
            channels = list(self._channels)
        return sorted(
            int(name[len(SESSION_PREFIX):]) for name in channels
            if name.startswith(SESSION_PREFIX) and name[len(SESSION_PREFIX):].isdigit()
        )  # fmt: skip

    def deliver(self, channel: str, text: str) -> None:
        """Offer ``text`` to every queue subscribed to ``channel``."""
        with self._lock:
            queues = tuple(self._channels.get(channel, ()))
        for queue in queues:
            queue.offer(text)


class Broker(Protocol):
    """Carries published messages to every worker's ``deliver`` (including the publisher's)."""

    distributed: bool
    """True when other processes may hold links and subscribers (Redis)."""

    async def start(self, deliver: Deliver) -> None: ...

    async def close(self) -> None: ...

    def publish_nowait(self, channel: str, text: str) -> None:
        """Queue a message for every subscriber of ``channel``; never blocks."""
        ...


class LocalBroker:
    """In-process delivery: a publish is delivered at once, in the publisher's thread."""

    distributed = False

    def __init__(self) -> None:
        self._deliver: Deliver | None = None

    async def start(self, deliver: Deliver) -> None:
        self._deliver = deliver

    async def close(self) -> None:
        self._deliver = None

    def bind(self, deliver: Deliver) -> None:
        """Deliver to ``deliver`` even before (or without) ``start``."""
        self._deliver = deliver

    def publish_nowait(self, channel: str, text: str) -> None:
        if self._deliver is not None:
            self._deliver(channel, text)


class RedisBroker:
    """Redis pub/sub between workers (``redis.asyncio``): one pattern subscription on
    ``<prefix>.*`` read by a task, and a bounded outbox drained by another task.

    A lost Redis connection is retried with backoff; messages published meanwhile wait in the
    outbox (the oldest dropped beyond ``OUTBOX_MESSAGES``), live messages during the outage are
    lost, and nothing else is affected: the record is the database, not the stream.
    """

    distributed = True

    def __init__(self, url: str, prefix: str, *, outbox: int = OUTBOX_MESSAGES) -> None:
        self.url = url
        self.prefix = prefix
        self._outbox: deque[tuple[str, str]] = deque(maxlen=outbox)
        self._outbox_ready = asyncio.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._deliver: Deliver | None = None
        self._subscribed = asyncio.Event()
        self.dropped = 0

    async def start(self, deliver: Deliver) -> None:
        """Connect, subscribe and start the reader and publisher tasks; waits (≤ 5 s) for the
        subscription so that nothing published after start is missed."""
        self._deliver = deliver
        self._loop = asyncio.get_running_loop()
        self._outbox_ready = asyncio.Event()
        self._subscribed = asyncio.Event()
        self._tasks = [
            asyncio.create_task(self._read_forever(), name="redis-broker-reader"),
            asyncio.create_task(self._publish_forever(), name="redis-broker-publisher"),
        ]
        try:
            await asyncio.wait_for(self._subscribed.wait(), timeout=5.0)
        except TimeoutError:
            logger.warning("Redis at %s is not reachable yet; live streams wait for it", self.url)

    async def close(self) -> None:
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with suppress(asyncio.CancelledError):
                await task
        self._tasks = []

    def publish_nowait(self, channel: str, text: str) -> None:
        if len(self._outbox) == self._outbox.maxlen:
            self.dropped += 1
        self._outbox.append((f"{self.prefix}.{channel}", text))
        loop = self._loop
        if loop is None or loop.is_closed():
            return
        try:
            running = asyncio.get_running_loop()
        except RuntimeError:
            running = None
        if running is loop:
            self._outbox_ready.set()
        else:
            loop.call_soon_threadsafe(self._outbox_ready.set)

    def _client(self) -> Any:
        import redis.asyncio  # noqa: PLC0415 - only a deployment with REDIS_URL needs it

        return redis.asyncio.Redis.from_url(self.url)

    async def _read_forever(self) -> None:
        backoff_s = 0.2
        prefix_len = len(self.prefix) + 1
        while True:
            client = self._client()
            pubsub = client.pubsub(ignore_subscribe_messages=True)
            try:
                await pubsub.psubscribe(f"{self.prefix}.*")
                self._subscribed.set()
                backoff_s = 0.2
                while True:
                    message = await pubsub.get_message(timeout=1.0)
                    if message is None or message.get("type") != "pmessage":
                        continue
                    channel = _text(message["channel"])[prefix_len:]
                    if self._deliver is not None:
                        self._deliver(channel, _text(message["data"]))
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # any Redis failure: reconnect
                logger.warning("Redis subscription lost (%s); retrying in %.1f s", exc, backoff_s)
                await asyncio.sleep(backoff_s)
                backoff_s = min(5.0, backoff_s * 2)
            finally:
                await _close_quietly(pubsub, client)

    async def _publish_forever(self) -> None:
        client = self._client()
        try:
            while True:
                if not self._outbox:
                    self._outbox_ready.clear()
                    await self._outbox_ready.wait()
                    continue
                channel, text = self._outbox[0]
                try:
                    await client.publish(channel, text)
                except asyncio.CancelledError:
                    raise
                except Exception as exc:  # any Redis failure: retry later
                    logger.warning("Redis publish failed (%s); retrying in 1 s", exc)
                    await asyncio.sleep(1.0)
                    continue
                if self._outbox and self._outbox[0] == (channel, text):
                    self._outbox.popleft()
        finally:
            await _close_quietly(None, client)


def _text(value: bytes | str) -> str:
    return value.decode("utf-8") if isinstance(value, bytes) else value


async def _close_quietly(pubsub: Any, client: Any) -> None:
    try:
        if pubsub is not None:
            await pubsub.aclose()
        await client.aclose()
    except Exception as exc:  # closing a broken connection may fail too
        logger.debug("closing a Redis connection: %s", exc)


def encode_live(message: Mapping[str, Any]) -> str:
    """The JSON text of a live message (compact; non-finite numbers are refused)."""
    return json.dumps(message, separators=(",", ":"), allow_nan=False)


class RateLimitedLog:
    """Log a recurring warning at most once per ``interval_s``."""

    def __init__(self, interval_s: float = 10.0) -> None:
        self.interval_s = interval_s
        self._last: dict[str, float] = {}

    def warning(self, key: str, message: str, *args: object) -> None:
        now = time.monotonic()
        if now - self._last.get(key, -math.inf) >= self.interval_s:
            self._last[key] = now
            logger.warning(message, *args)
