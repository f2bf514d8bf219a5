"""Pub/sub between the API process and its link workers over a Unix socket, for a backend
without Redis (``helrr serve`` and ``helrr up``).

It carries exactly what Redis carries between workers (``backend.link.live``): presence on
``robots``, live session streams, relayed commands ``robot.<id>.command`` and their replies
``reply.<worker>``. The API process listens (:class:`IpcBroker` with ``serve=True``); each link
worker connects to it. A message published anywhere is delivered to the publisher's own
subscribers at once and forwarded to every other process (the listener relays between workers).

Wire format: one message per line, ``channel`` TAB ``text`` NEWLINE, UTF-8. Live texts are
compact JSON (``encode_live``), which never holds a raw newline or tab, and channels are plain
names, so no escaping is needed.

Nothing here can hold up a publisher: every peer has a bounded outbox drained by a task of its
own, the oldest message dropped (and counted) when a peer stops reading. A link worker whose
API process is saturated therefore keeps storing and acking; only the browsers' live view and
the commands (which come from the API anyway) wait. The record is the database, not the stream.
"""

from __future__ import annotations

import asyncio
import logging
import os
from collections import deque
from contextlib import suppress
from pathlib import Path
from typing import Final

from backend.link.live import OUTBOX_MESSAGES, Deliver

logger = logging.getLogger(__name__)

MAX_LINE_BYTES: Final = 8 * 1024 * 1024
"""Longest message accepted (a live telemetry message of one chunk is a few kB)."""
RECONNECT_MAX_S: Final = 2.0


class _Peer:
    """One connected process: a bounded outbox written to its stream by a task."""

    def __init__(self, writer: asyncio.StreamWriter, outbox: int) -> None:
        self.writer = writer
        self._outbox: deque[bytes] = deque(maxlen=outbox)
        self._ready = asyncio.Event()
        self.dropped = 0
        self.task = asyncio.get_running_loop().create_task(self._drain(), name="ipc-peer-writer")

    def offer(self, line: bytes) -> None:
        if len(self._outbox) == self._outbox.maxlen:
            self.dropped += 1
        self._outbox.append(line)
        self._ready.set()

    async def _drain(self) -> None:
        while True:
            if not self._outbox:
                self._ready.clear()
                await self._ready.wait()
                continue
            lines = list(self._outbox)
            self._outbox.clear()
            self.writer.write(b"".join(lines))
            await self.writer.drain()

    async def close(self) -> None:
        self.task.cancel()
        with suppress(asyncio.CancelledError, Exception):
            await self.task
        self.writer.close()
        with suppress(Exception):
            await self.writer.wait_closed()


def _line(channel: str, text: str) -> bytes:
    return f"{channel}\t{text}\n".encode()


def _split(raw: bytes) -> tuple[str, str] | None:
    channel, sep, text = raw.decode("utf-8", errors="replace").rstrip("\n").partition("\t")
    if not sep:
        return None
    return channel, text


class IpcBroker:
    """The broker of one process: the listener (``serve=True``, the API process) or a client
    (a link worker). Same contract as ``RedisBroker``: ``publish_nowait`` never blocks, and a
    lost peer costs live messages only.

    Args:
        path: the Unix socket (its directory should be private to the service's user).
        serve: listen on ``path`` (removing a stale socket) instead of connecting to it.
    """

    distributed = True

    def __init__(self, path: Path, *, serve: bool, outbox: int = OUTBOX_MESSAGES) -> None:
        self.path = path
        self.serve = serve
        self.outbox = outbox
        self._deliver: Deliver | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._peers: set[_Peer] = set()
        self._server: asyncio.AbstractServer | None = None
        self._client_task: asyncio.Task[None] | None = None
        self._pending: deque[bytes] = deque(maxlen=outbox)
        """A client's messages published while it is not connected."""
        self._connected = asyncio.Event()
        self.dropped = 0

    @property
    def peers(self) -> int:
        return len(self._peers)

    async def start(self, deliver: Deliver) -> None:
        self._deliver = deliver
        self._loop = asyncio.get_running_loop()
        self._connected = asyncio.Event()
        if self.serve:
            with suppress(FileNotFoundError):
                self.path.unlink()
            self._server = await asyncio.start_unix_server(
                self._accept, path=str(self.path), limit=MAX_LINE_BYTES
            )
            os.chmod(self.path, 0o600)
            return
        self._client_task = self._loop.create_task(self._client_forever(), name="ipc-client")
        with suppress(TimeoutError):
            await asyncio.wait_for(self._connected.wait(), timeout=5.0)
        if not self._connected.is_set():
            logger.warning("the API process at %s does not answer yet; retrying", self.path)

    async def close(self) -> None:
        if self._client_task is not None:
            self._client_task.cancel()
            with suppress(asyncio.CancelledError):
                await self._client_task
            self._client_task = None
        if self._server is not None:
            self._server.close()
            with suppress(Exception):
                await self._server.wait_closed()
            self._server = None
            with suppress(FileNotFoundError):
                self.path.unlink()
        for peer in list(self._peers):
            await peer.close()
        self._peers.clear()

    def publish_nowait(self, channel: str, text: str) -> None:
        """Deliver here at once and forward to every other process (any thread)."""
        if self._deliver is not None:
            self._deliver(channel, text)
        loop = self._loop
        if loop is None or loop.is_closed():
            return
        line = _line(channel, text)
        try:
            running = asyncio.get_running_loop()
        except RuntimeError:
            running = None
        if running is loop:
            self._forward(line, source=None)
        else:
            loop.call_soon_threadsafe(self._forward, line, None)

    def _forward(self, line: bytes, source: _Peer | None) -> None:
        if not self.serve and not self._peers:
            if len(self._pending) == self._pending.maxlen:
                self.dropped += 1
            self._pending.append(line)
            return
        for peer in self._peers:
            if peer is not source:
                peer.offer(line)

    async def _read(self, reader: asyncio.StreamReader, source: _Peer) -> None:
        while True:
            try:
                raw = await reader.readuntil(b"\n")
            except asyncio.IncompleteReadError:
                return
            except asyncio.LimitOverrunError:
                logger.warning("ipc: a message above %s bytes: closing that peer", MAX_LINE_BYTES)
                return
            parsed = _split(raw)
            if parsed is None:
                continue
            if self.serve:
                self._forward(raw, source)  # relay between link workers
            if self._deliver is not None:
                try:
                    self._deliver(*parsed)
                except Exception:
                    logger.exception("ipc: delivering a message on %s failed", parsed[0])

    async def _accept(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        peer = _Peer(writer, self.outbox)
        self._peers.add(peer)
        try:
            await self._read(reader, peer)
        finally:
            self._peers.discard(peer)
            self.dropped += peer.dropped
            await peer.close()

    async def _client_forever(self) -> None:
        delay_s = 0.05
        while True:
            try:
                reader, writer = await asyncio.open_unix_connection(
                    str(self.path), limit=MAX_LINE_BYTES
                )
            except OSError:
                await asyncio.sleep(delay_s)
                delay_s = min(RECONNECT_MAX_S, delay_s * 2)
                continue
            delay_s = 0.05
            peer = _Peer(writer, self.outbox)
            while self._pending:
                peer.offer(self._pending.popleft())
            self._peers.add(peer)
            self._connected.set()
            try:
                await self._read(reader, peer)
            finally:
                self._peers.discard(peer)
                self.dropped += peer.dropped
                await peer.close()
            logger.warning("ipc: the API process at %s went away; reconnecting", self.path)
