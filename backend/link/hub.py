"""The registry of connected robots: one live link per robot, commands with their answers,
robot presence for the UI, live publishing, and the grace period of a lost link.

- A controller's link (``backend.link.endpoint``) attaches a :class:`RobotLink`; a second
  connection of the same robot replaces the first (the old socket is closed), so there is never
  more than one live link per robot.
- :meth:`LinkHub.command` sends a backend → controller message and waits for its outcome: the
  controller's ``error`` naming the request (refused), or the effect it asked for — the state it
  expects reported by a state event or a status message, or, for ``set_params``, the applied
  parameter change carrying the request id — within the timeout. With Redis, a command for a
  robot linked to another worker travels ``robot.<id>.command`` and the outcome comes back on
  ``reply.<worker>``.
- Presence (online, last status, view port) is published on the ``robots`` channel by the
  worker holding the link, and every worker keeps the table from that channel; a remote entry
  not refreshed within ``PRESENCE_TTL_S`` counts as offline.
- When a link drops while its robot has a running or paused session, the session's stream is
  told (``robot`` offline, with the deadline) and, unless the robot is back within
  ``settings.link_grace_s``, the session is marked aborted with the telemetry stored so far
  (completeness and checksum recorded). The same holds at start-up for sessions left running.

Thread and loop safety: state is guarded by a lock, futures are resolved on their own loop and
a link's socket is written only on its own loop, so callers may live on any event loop (the
test client runs each socket on a loop of its own). Background work (Redis, grace timers) runs
on the loop that started the hub.

Its parts live beside it: commands and their outcomes (``backend.link.commands``), one link's
socket and waiting commands (``backend.link.robot_link``), presence (``backend.link.presence``),
the telemetry writer (``backend.link.ingest``), the channels and fan-out
(``backend.link.live``, ``backend.link.ipc``).
"""

from __future__ import annotations

import asyncio
import datetime as dt
import json
import logging
import secrets
import threading
import time
from collections.abc import AsyncIterator, Awaitable, Callable, Mapping
from contextlib import asynccontextmanager, suppress
from dataclasses import asdict
from functools import partial
from pathlib import Path
from typing import Annotated, Any, Final, Literal, TypeVar

import anyio.from_thread
import sqlalchemy as sa
from fastapi import Depends
from pydantic import BaseModel
from sqlalchemy.orm import Session, sessionmaker
from starlette.requests import HTTPConnection

from backend.api.routes.sessions import apply_status
from backend.audit import SYSTEM_ACTOR
from backend.link.commands import (
    CommandRefused,
    CommandResult,
    CommandTimeout,
    Expectation,
    LinkError,
    RobotOffline,
    _Pending,
    _resolve_on,
    new_request_id,
)
from backend.link.ingest import THREAD_DRAIN_S, GroupCommitWriter, GroupJob
from backend.link.ipc import IpcBroker
from backend.link.live import (
    ROBOTS_CHANNEL,
    SESSIONS_CHANNEL,
    LiveFanOut,
    LocalBroker,
    RedisBroker,
    encode_live,
    session_channel,
)
from backend.link.presence import PRESENCE_TTL_S, RobotPresence
from backend.link.robot_link import RobotLink
from backend.models import TrainingSession
from backend.security import Clock
from backend.settings import Settings
from backend.telemetry_store import expected_from_summary, seal_session
from controller.fpvc import FPVCParams
from controller.link.messages import SetParams, Status, encode, parse_backend_message


def make_broker(
    redis_url: str | None,
    prefix: str,
    *,
    ipc_socket: Path | None = None,
    ipc_serve: bool = True,
) -> LocalBroker | RedisBroker | IpcBroker:
    """Redis when ``redis_url`` is set; otherwise the local socket between the API process and
    its link workers when ``ipc_socket`` is set; otherwise in-process."""
    if redis_url:
        return RedisBroker(redis_url, prefix)
    if ipc_socket is not None:
        return IpcBroker(ipc_socket, serve=ipc_serve)
    return LocalBroker()


__all__ = [
    "CommandRefused",
    "CommandResult",
    "CommandTimeout",
    "Expectation",
    "GroupCommitWriter",
    "GroupJob",
    "LinkError",
    "LinkHub",
    "LinkHubDep",
    "RobotLink",
    "RobotOffline",
    "RobotPresence",
    "get_hub",
    "new_request_id",
    "relay_set_params",
]

logger = logging.getLogger(__name__)

REMOTE_MARGIN_S: Final = 1.0
"""Extra wait for a command relayed to another worker (two hops)."""
LIVE_SESSION_STATUSES: Final = ("running", "paused")
"""Controller states that hold the robot until a reset."""
MAX_TRACKED_SESSIONS: Final = 10_000
"""Sessions whose live progress is remembered (the oldest is forgotten first)."""
INTEREST_CHANNEL: Final = "interest"
INTEREST_REFRESH_S: Final = 2.0
"""A worker with watched sessions repeats which ones this often."""
INTEREST_TTL_S: Final = 3 * INTEREST_REFRESH_S
"""Another worker's interest not repeated within this long is forgotten (it died)."""

T = TypeVar("T")
_Waiting = tuple[asyncio.AbstractEventLoop, asyncio.Future[CommandResult]]


class LinkHub:
    """One per backend process: links, presence, commands, live fan-out and grace timers.

    Args:
        settings: timeouts, grace period and the Redis URL/prefix.
        session_factory: database sessions (the grace timer marks sessions aborted).
        clock: aware UTC "now".
    """

    def __init__(
        self,
        *,
        settings: Settings,
        session_factory: sessionmaker[Session],
        clock: Clock,
        worker_id: str | None = None,
    ) -> None:
        self.settings = settings
        self.session_factory = session_factory
        self.clock = clock
        self.worker_id = worker_id or secrets.token_hex(4)
        self.live = LiveFanOut(on_change=self._watch_changed)
        self.broker: LocalBroker | RedisBroker | IpcBroker = make_broker(
            settings.redis_url,
            settings.redis_prefix,
            ipc_socket=settings.link_ipc_socket,
            ipc_serve=settings.link_ipc_serve,
        )
        if isinstance(self.broker, LocalBroker):
            self.broker.bind(self._dispatch)
        self._lock = threading.Lock()
        self._links: dict[int, RobotLink] = {}
        self._presence: dict[int, RobotPresence] = {}
        self._remote: dict[str, _Waiting] = {}
        self._grace: dict[int, asyncio.Task[None]] = {}
        self._live_ticks: dict[int, int] = {}
        self._interest: dict[str, tuple[frozenset[int], float]] = {}
        """Other workers' watched sessions: worker id → (session ids, when heard, monotonic s)."""
        self.ingest = GroupCommitWriter(session_factory)
        self._home: asyncio.AbstractEventLoop | None = None
        self._tasks: set[asyncio.Task[Any]] = set()
        self._threads: set[asyncio.Future[Any]] = set()
        self._starts = 0

    # --- lifecycle ----------------------------------------------------------------------------

    async def start(self) -> None:
        """Start the broker and arm grace timers for sessions left running (idempotent: each
        call must be matched by :meth:`close`)."""
        with self._lock:
            self._starts += 1
            first = self._starts == 1
        if not first:
            return
        self._home = asyncio.get_running_loop()
        await self.broker.start(self._dispatch)
        self._spawn(self._arm_orphaned_sessions())
        if self.broker.distributed:
            self._spawn(self._repeat_interest())
            self.publish(INTEREST_CHANNEL, {"type": "interest_query", "worker": self.worker_id})

    async def close(self) -> None:
        with self._lock:
            self._starts -= 1
            last = self._starts == 0
        if not last:
            return
        for task in list(self._grace.values()) + list(self._tasks):
            task.cancel()
        self._grace.clear()
        self._tasks.clear()
        # A cancelled task leaves its database work running in a thread: let it finish before
        # the application disposes of the engine, or its connection would leak.
        loop = asyncio.get_running_loop()
        with self._lock:
            working = [future for future in self._threads if future.get_loop() is loop]
        if working:
            await asyncio.wait(working, timeout=THREAD_DRAIN_S)
        await self.broker.close()
        await asyncio.to_thread(self.ingest.close)
        self._home = None

    @asynccontextmanager
    async def running(self) -> AsyncIterator[LinkHub]:
        """``async with hub.running():`` for the application's lifespan."""
        await self.start()
        try:
            yield self
        finally:
            await self.close()

    async def _in_thread(self, fn: Callable[..., T], *args: Any) -> T:
        """Run blocking (database) work in a worker thread; :meth:`close` waits for it."""
        future = asyncio.get_running_loop().run_in_executor(None, partial(fn, *args))
        with self._lock:
            self._threads.add(future)

        def forget(done: asyncio.Future[T]) -> None:
            with self._lock:
                self._threads.discard(done)

        future.add_done_callback(forget)
        return await asyncio.shield(future)

    def _spawn(self, coro: Awaitable[Any]) -> None:
        async def run() -> None:
            try:
                await coro
            except asyncio.CancelledError:
                raise
            except Exception:
                logger.exception("link hub background task failed")

        def create() -> None:
            task = asyncio.get_running_loop().create_task(run())
            self._tasks.add(task)
            task.add_done_callback(self._tasks.discard)

        self._on_home(create)

    def _on_home(self, fn: Callable[..., None], *args: Any) -> None:
        """Run ``fn`` on the hub's home loop (or the current loop when not started)."""
        home = self._home
        try:
            running: asyncio.AbstractEventLoop | None = asyncio.get_running_loop()
        except RuntimeError:
            running = None
        if home is None or home.is_closed() or home is running:
            if running is None:
                logger.warning("link hub: no event loop to run %s on", fn)
                return
            fn(*args)
        else:
            home.call_soon_threadsafe(fn, *args)

    # --- publishing ---------------------------------------------------------------------------

    def publish(self, channel: str, message: Mapping[str, Any]) -> None:
        """Publish a live message to every worker's subscribers of ``channel``; never blocks."""
        self.broker.publish_nowait(channel, encode_live(message))

    def publish_session(self, session_id: int, message: Mapping[str, Any]) -> None:
        self.publish(session_channel(session_id), message)

    def publish_session_status(
        self, session_id: int, status: str, *, reason: str | None = None, **extra: Any
    ) -> None:
        """Tell a session's viewers, and every page listing sessions, its new status
        (``session`` message on the session's channel and on ``sessions``)."""
        message = {"type": "session", "session_id": session_id, "status": status,
                   "reason": reason, **extra}  # fmt: skip
        self.publish_session(session_id, message)
        self.publish(SESSIONS_CHANNEL, message)

    def _dispatch(self, channel: str, text: str) -> None:
        """Every message published anywhere arrives here (per worker)."""
        if channel == ROBOTS_CHANNEL:
            self._on_presence(text)
        elif channel == INTEREST_CHANNEL:
            self._on_interest(text)
            return
        elif channel.startswith("robot.") and channel.endswith(".command"):
            self._on_remote_command(channel, text)
        elif channel == f"reply.{self.worker_id}":
            self._on_remote_reply(text)
        self.live.deliver(channel, text)

    # --- viewer interest ----------------------------------------------------------------------
    # Building a chunk's live message (decimation, JSON) and carrying it to the API process is
    # most of a link worker's work per chunk: it is done only for sessions someone watches. The
    # worker holding a browser's socket tells the others which sessions its browsers watch, at
    # once when that changes and every INTEREST_REFRESH_S; the record never depends on it.

    def _watch_changed(self, channel: str) -> None:
        if channel.startswith("session.") and self.broker.distributed:
            self._publish_interest()

    def _publish_interest(self) -> None:
        self.publish(
            INTEREST_CHANNEL,
            {"type": "interest", "worker": self.worker_id,
             "sessions": self.live.watched_sessions()},
        )  # fmt: skip

    async def _repeat_interest(self) -> None:
        while True:
            await asyncio.sleep(INTEREST_REFRESH_S)
            if self.live.watched_sessions():
                self._publish_interest()

    def _on_interest(self, text: str) -> None:
        try:
            data = json.loads(text)
            worker = str(data["worker"])
            if worker == self.worker_id:
                return
            if data["type"] == "interest_query":
                if self.live.watched_sessions():
                    self._publish_interest()
                return
            sessions = frozenset(int(session_id) for session_id in data["sessions"])
        except (ValueError, KeyError, TypeError) as exc:
            logger.warning("ignoring a malformed interest message: %s", exc)
            return
        with self._lock:
            if sessions:
                self._interest[worker] = (sessions, time.monotonic())
            else:
                self._interest.pop(worker, None)

    # --- presence -----------------------------------------------------------------------------

    def _publish_presence(self, link: RobotLink, *, online: bool) -> None:
        presence = RobotPresence(
            robot_id=link.robot_id,
            name=link.robot_name,
            online=online,
            worker=self.worker_id,
            state=link.state if online else None,
            session_id=link.session_id if online else None,
            software_version=link.software_version,
            view_port=link.view_port if online else None,
            connected_at=link.connected_at.isoformat() if online else None,
            status=link.last_status if online else None,
            cause=link.cause if online else None,
        )
        self.publish(ROBOTS_CHANNEL, presence.message())

    def _on_presence(self, text: str) -> None:
        try:
            data = json.loads(text)
            robot_id = int(data["robot_id"])
            presence = RobotPresence(
                robot_id=robot_id,
                name=str(data["name"]),
                online=bool(data["online"]),
                worker=str(data["worker"]),
                state=data.get("state"),
                session_id=data.get("session_id"),
                software_version=data.get("software_version"),
                view_port=data.get("view_port"),
                connected_at=data.get("connected_at"),
                status=data.get("status"),
                cause=data.get("cause"),
                seen_monotonic_s=time.monotonic(),
            )
        except (ValueError, KeyError, TypeError) as exc:
            logger.warning("ignoring a malformed presence message: %s", exc)
            return
        with self._lock:
            current = self._presence.get(robot_id)
            # An offline notice from a worker that no longer holds the link (the robot moved to
            # another worker) must not hide the live link elsewhere.
            if (
                not presence.online
                and current is not None
                and current.online
                and (current.worker != presence.worker)
            ):
                return
            self._presence[robot_id] = presence
        if presence.online:
            self._on_home(self._cancel_grace, robot_id, True)
            self._close_if_superseded(presence)

    def _close_if_superseded(self, presence: RobotPresence) -> None:
        """A robot now linked to another worker (it reconnected there, and the kernel gave its
        new connection to another link worker) has no business on an older link here, which
        may be half-open: close it, as a second connection to the same worker would be."""
        if presence.worker == self.worker_id or presence.connected_at is None:
            return
        local = self.link(presence.robot_id)
        if local is None or presence.connected_at <= local.connected_at.isoformat():
            return

        async def replace() -> None:
            logger.warning("%s connected again to worker %s: closing its older link here",
                           local.label, presence.worker)  # fmt: skip
            local.fail_all(f"{local.label} reconnected to another worker")
            with suppress(Exception):
                await local.close(4000, "replaced by a newer connection of this robot")

        self._spawn(replace())

    def link(self, robot_id: int) -> RobotLink | None:
        """This worker's live link of the robot, if it holds one."""
        with self._lock:
            return self._links.get(robot_id)

    def presence(self, robot_id: int) -> RobotPresence | None:
        """The robot's presence as this worker knows it (online computed now), or None when
        the robot has not connected since this worker started."""
        with self._lock:
            link = self._links.get(robot_id)
            known = self._presence.get(robot_id)
        if link is not None:
            return RobotPresence(
                robot_id=robot_id,
                name=link.robot_name,
                online=True,
                worker=self.worker_id,
                state=link.state,
                session_id=link.session_id,
                software_version=link.software_version,
                view_port=link.view_port,
                connected_at=link.connected_at.isoformat(),
                status=link.last_status,
                cause=link.cause,
                seen_monotonic_s=time.monotonic(),
            )
        if known is None:
            return None
        online = (
            known.online
            and known.worker != self.worker_id
            and time.monotonic() - known.seen_monotonic_s < PRESENCE_TTL_S
        )
        return RobotPresence(**{**asdict(known), "online": online})

    def presences(self) -> list[RobotPresence]:
        with self._lock:
            ids = set(self._presence) | set(self._links)
        found = (self.presence(robot_id) for robot_id in sorted(ids))
        return [presence for presence in found if presence is not None]

    def link_count(self) -> int:
        """How many robots hold a live link to this worker."""
        with self._lock:
            return len(self._links)

    def is_online(self, robot_id: int) -> bool:
        presence = self.presence(robot_id)
        return presence is not None and presence.online

    # --- links --------------------------------------------------------------------------------

    async def attach(self, link: RobotLink) -> None:
        """Register a robot's new link; an older link of the same robot is closed."""
        with self._lock:
            previous = self._links.get(link.robot_id)
            self._links[link.robot_id] = link
        if previous is not None:
            logger.warning("%s connected again: closing its previous link", link.label)
            previous.fail_all(f"{link.label} reconnected before it confirmed")
            with suppress(Exception):
                await previous.close(4000, "replaced by a newer connection of this robot")
        self._publish_presence(link, online=True)
        self._on_home(self._cancel_grace, link.robot_id, True)
        logger.info("%s is online (software %s)", link.label, link.software_version)

    def detach(self, link: RobotLink) -> None:
        """Forget a closed link (if it is still the robot's current one) and start the grace
        period of its running sessions."""
        link.fail_all(f"the link of {link.label} closed before it confirmed")
        with self._lock:
            current = self._links.get(link.robot_id) is link
            if current:
                del self._links[link.robot_id]
        if not current:
            return
        self._publish_presence(link, online=False)
        logger.warning("%s went offline", link.label)
        self._on_home(self._start_grace, link.robot_id, link.robot_name)

    def update_status(self, link: RobotLink, status: Status) -> None:
        """Record a status message: confirms commands, refreshes presence, feeds the UI."""
        link.last_status = status.model_dump(mode="json", exclude={"type"})
        link.session_id = status.session_id
        link.observe_executed(status.executed, status.state)
        link.observe_state(status.state, status.session_id)
        self._publish_presence(link, online=True)
        if (
            status.session_id is not None
            and status.session_id.isdigit()
            and self.has_viewers(int(status.session_id))
        ):
            self.publish_session(
                int(status.session_id),
                {"type": "status", "robot_id": link.robot_id, "status": link.last_status},
            )

    def update_presence(self, link: RobotLink) -> None:
        """Publish the link's presence now (e.g. after a state event)."""
        self._publish_presence(link, online=True)

    def advance_live(self, session_id: int, last_tick: int) -> bool:
        """Whether a chunk ending at ``last_tick`` is new to the session's live stream (and
        remember it): chunks resent after a reconnect are not streamed again."""
        with self._lock:
            if last_tick <= self._live_ticks.get(session_id, -1):
                return False
            self._live_ticks[session_id] = last_tick
            if len(self._live_ticks) > MAX_TRACKED_SESSIONS:
                self._live_ticks.pop(next(iter(self._live_ticks)))
            return True

    def has_viewers(self, session_id: int) -> bool:
        """Whether anyone watches the session's stream: a local subscriber, or one on another
        worker that said so within ``INTEREST_TTL_S``."""
        if self.live.subscribers(session_channel(session_id)) > 0:
            return True
        if not self.broker.distributed:
            return False
        now = time.monotonic()
        with self._lock:
            return any(
                session_id in sessions and now - heard <= INTEREST_TTL_S
                for sessions, heard in self._interest.values()
            )

    # --- commands -----------------------------------------------------------------------------

    async def command(
        self,
        robot_id: int,
        message: BaseModel,
        expect: Expectation,
        *,
        robot_label: str | None = None,
        timeout_s: float | None = None,
    ) -> CommandResult:
        """Send ``message`` (a backend → controller message with a ``request_id``) to the
        robot's controller and wait for its outcome (never raises for the outcome itself)."""
        request_id = str(getattr(message, "request_id", ""))
        if not request_id:
            raise ValueError("command: the message needs a request_id")
        timeout = timeout_s if timeout_s is not None else self.settings.link_command_timeout_s
        label = robot_label or f"robot {robot_id}"
        link = self.link(robot_id)
        if link is not None:
            return await self._run_local(link, message, expect, timeout)
        if self.broker.distributed and self.is_online(robot_id):
            return await self._run_remote(
                robot_id, request_id=request_id, message=message, expect=expect,
                timeout_s=timeout, label=label,
            )  # fmt: skip
        return CommandResult(
            request_id, "offline", reason=f"{label} is offline: it has no link to the backend"
        )

    async def _run_local(
        self, link: RobotLink, message: BaseModel, expect: Expectation, timeout_s: float
    ) -> CommandResult:
        request_id = str(getattr(message, "request_id", ""))
        loop = asyncio.get_running_loop()
        future: asyncio.Future[CommandResult] = loop.create_future()
        link.add_pending(_Pending(request_id, expect, loop, future))
        try:
            try:
                await link.send(message)
            except Exception as exc:  # a socket that just closed, whatever it says
                logger.info("sending %s to %s failed: %s", request_id, link.label, exc)
                return CommandResult(
                    request_id, "offline", reason=f"{link.label} went offline ({exc})"
                )
            try:
                return await asyncio.wait_for(future, timeout_s)
            except TimeoutError:
                return CommandResult(
                    request_id,
                    "timeout",
                    reason=f"{link.label} did not confirm within {timeout_s:g} s",
                )
        finally:
            link.remove_pending(request_id)

    async def _run_remote(
        self,
        robot_id: int,
        *,
        request_id: str,
        message: BaseModel,
        expect: Expectation,
        timeout_s: float,
        label: str,
    ) -> CommandResult:
        loop = asyncio.get_running_loop()
        future: asyncio.Future[CommandResult] = loop.create_future()
        with self._lock:
            self._remote[request_id] = (loop, future)
        try:
            self.publish(
                f"robot.{robot_id}.command",
                {"type": "command", "reply_to": self.worker_id, "request_id": request_id,
                 "message": encode(message), "expect": expect.to_json(), "timeout_s": timeout_s},
            )  # fmt: skip
            try:
                return await asyncio.wait_for(future, timeout_s + REMOTE_MARGIN_S)
            except TimeoutError:
                return CommandResult(
                    request_id,
                    "timeout",
                    reason=f"{label} did not confirm within {timeout_s:g} s (relayed)",
                )
        finally:
            with self._lock:
                self._remote.pop(request_id, None)

    def _on_remote_command(self, channel: str, text: str) -> None:
        try:
            robot_id = int(channel.split(".")[1])
        except ValueError:
            return
        link = self.link(robot_id)
        if link is None:
            return
        try:
            data = json.loads(text)
            message = parse_backend_message(data["message"])
            expect = Expectation.from_json(data["expect"])
            reply_to = str(data["reply_to"])
            timeout_s = float(data["timeout_s"])
        except (ValueError, KeyError, TypeError) as exc:
            logger.warning("ignoring a malformed relayed command: %s", exc)
            return

        async def serve() -> None:
            result = await self._run_local(link, message, expect, timeout_s)
            self.publish(f"reply.{reply_to}", {"type": "reply", "result": asdict(result)})

        self._spawn(serve())

    def _on_remote_reply(self, text: str) -> None:
        try:
            result = CommandResult(**json.loads(text)["result"])
        except (ValueError, KeyError, TypeError) as exc:
            logger.warning("ignoring a malformed command reply: %s", exc)
            return
        with self._lock:
            waiting = self._remote.pop(result.request_id, None)
        if waiting is not None:
            _resolve_on(waiting[0], waiting[1], result)

    # --- lost links ---------------------------------------------------------------------------

    def _cancel_grace(self, robot_id: int, announce: bool) -> None:
        task = self._grace.pop(robot_id, None)
        if task is None:
            return
        task.cancel()
        logger.info("robot %s is back: its sessions keep their status", robot_id)
        if announce:
            self._spawn(self._announce_back(robot_id))

    async def _announce_back(self, robot_id: int) -> None:
        sessions = await self._in_thread(self._live_sessions_of, robot_id)
        for session_id in sessions:
            self.publish_session(
                session_id, {"type": "robot", "robot_id": robot_id, "online": True}
            )

    def _start_grace(self, robot_id: int, robot_name: str) -> None:
        if self.link(robot_id) is not None or robot_id in self._grace:
            return
        task = asyncio.get_running_loop().create_task(self._grace_then_abort(robot_id, robot_name))
        self._grace[robot_id] = task
        task.add_done_callback(lambda done: self._grace_done(robot_id, done))

    def _grace_done(self, robot_id: int, task: asyncio.Task[None]) -> None:
        if self._grace.get(robot_id) is task:
            del self._grace[robot_id]
        if not task.cancelled() and task.exception() is not None:
            logger.error("grace timer of robot %s failed", robot_id, exc_info=task.exception())

    def grace_pending(self, robot_id: int) -> bool:
        """Whether the robot's sessions are waiting out a grace period."""
        return robot_id in self._grace

    async def _grace_then_abort(self, robot_id: int, robot_name: str) -> None:
        grace_s = self.settings.link_grace_s
        sessions = await self._in_thread(self._live_sessions_of, robot_id)
        if not sessions:
            return
        deadline = self.clock() + dt.timedelta(seconds=grace_s)
        for session_id in sessions:
            self.publish_session(
                session_id,
                {"type": "robot", "robot_id": robot_id, "online": False, "grace_s": grace_s,
                 "abort_at": deadline.isoformat()},
            )  # fmt: skip
        logger.warning(
            "robot %r is offline with session(s) %s: aborting them in %g s unless it returns",
            robot_name, sessions, grace_s,
        )  # fmt: skip
        await asyncio.sleep(grace_s)
        if self.is_online(robot_id):
            return
        reason = f"robot {robot_name!r} stayed offline for more than {grace_s:g} s"
        aborted = await self._in_thread(self._abort_sessions, robot_id, reason)
        for session_id, extra in aborted:
            self.publish_session_status(session_id, "aborted", reason=reason, **extra)

    async def _arm_orphaned_sessions(self) -> None:
        robots = await self._in_thread(self._robots_with_live_sessions)
        for robot_id, robot_name in robots:
            if not self.is_online(robot_id):
                self._on_home(self._start_grace, robot_id, robot_name)

    def _robots_with_live_sessions(self) -> list[tuple[int, str]]:
        from backend.models import Robot  # noqa: PLC0415 - keeps the import graph flat

        with self.session_factory() as db:
            rows = db.execute(
                sa.select(Robot.id, Robot.name)
                .join(TrainingSession, TrainingSession.robot_id == Robot.id)
                .where(TrainingSession.status.in_(LIVE_SESSION_STATUSES))
                .distinct()
            ).all()
        return [(row.id, row.name) for row in rows]

    def _live_sessions_of(self, robot_id: int) -> list[int]:
        with self.session_factory() as db:
            return list(
                db.scalars(
                    sa.select(TrainingSession.id).where(
                        TrainingSession.robot_id == robot_id,
                        TrainingSession.status.in_(LIVE_SESSION_STATUSES),
                    )
                )
            )

    def _abort_sessions(self, robot_id: int, reason: str) -> list[tuple[int, dict[str, Any]]]:
        aborted: list[tuple[int, dict[str, Any]]] = []
        with self.session_factory() as db:
            rows = db.scalars(
                sa.select(TrainingSession).where(
                    TrainingSession.robot_id == robot_id,
                    TrainingSession.status.in_(LIVE_SESSION_STATUSES),
                )
            ).all()
            for row in rows:
                apply_status(
                    db, row, "aborted", now=self.clock(), actor=SYSTEM_ACTOR, reason=reason
                )
                expected = expected_from_summary(row.summary or {})
                result = seal_session(db=db, session=row, expected=expected)
                aborted.append(
                    (row.id, {"n_samples": result.n_samples, "checksum": result.checksum,
                              "telemetry_complete": result.complete})
                )  # fmt: skip
            db.commit()
        for session_id, _extra in aborted:
            logger.warning("session %s aborted: %s", session_id, reason)
        return aborted


def get_hub(connection: HTTPConnection) -> LinkHub:
    """The application's link hub (``app.state.link_hub``)."""
    hub: LinkHub = connection.app.state.link_hub
    return hub


LinkHubDep = Annotated[LinkHub, Depends(get_hub)]


def relay_set_params(
    hub: LinkHub,
    *,
    robot_id: int,
    robot_label: str,
    session_id: int,
    params: FPVCParams,
    source: Literal["web", "viser", "api"],
    changed_by: str | None,
) -> int:
    """Send a live parameter change to the robot's controller and wait until it is applied and
    stored (by the link endpoint, as the controller reports it); returns the id of the stored
    ``parameter_changes`` row.

    For synchronous routes: call it from the route's worker thread (it hops to the event loop).

    Raises:
        RobotOffline, CommandRefused, CommandTimeout: the change did not reach the loop.
    """
    message = SetParams(
        request_id=new_request_id(),
        session_id=str(session_id),
        params=params,
        source=source,
        changed_by=changed_by,
    )
    result: CommandResult = anyio.from_thread.run(
        partial(hub.command, robot_id, message, Expectation(parameter_change=True),
                robot_label=robot_label)
    )  # fmt: skip
    result.raise_for_outcome(robot_label)
    if result.parameter_change_id is None:
        raise CommandRefused(f"{robot_label} applied the change but it was not recorded")
    return result.parameter_change_id
