"""The robot-link WebSocket ``/api/v1/robot/link`` (DESIGN.md §3): one socket per controller.

Handshake: ``Authorization: Bearer hlr_…`` (the robot's token). A missing, unknown or
non-robot credential is accepted and closed at once with 1008 and the reason.

Then, on every frame (JSON, ``controller.link.messages``):

- ``hello`` first: a protocol version other than ``PROTOCOL_VERSION`` closes with 1002, a device
  report that does not parse as a device file closes with 1007; otherwise the robot row gets the
  device report, software version and ``last_seen_at``, and the link is registered with the hub
  (a previous link of the robot is closed: one live link per robot).
- ``telemetry``: stored idempotently (``backend.telemetry_store.ingest_chunk``) and answered with
  ``ack`` — cumulative: the highest seq up to which every chunk of the session is stored, so a
  resend is acked again and nothing is ever acked that is not stored. New chunks are decimated
  to ≤ 60 Hz for the session's live stream. A chunk for a session still planned marks it running
  (the controller runs it).
- ``event``: a state change moves the session's status (running → running, paused → paused,
  stopped → completed, fault → fault, estop → aborted; idle/ready change no session); an applied
  parameter change is stored with its source, before/after and who made it; a safety event is
  stored with kind, value, threshold and message. Each is stored once (a resend is recognised
  by tick and kind) and acked by its seq; it also confirms waiting commands and goes to the
  live stream.
- ``summary``: stored with the telemetry the controller says it sent, completeness and checksum
  checked and recorded (``seal_session``), the session marked by its final state (stopped →
  completed, fault → fault, anything else → aborted) unless it has already ended; acked with
  stream ``summary``, seq 0.
- ``status``: presence and the UI's robot status (``last_seen_at`` written at most every 30 s).
- ``error``: the controller refused a command; the waiting request gets the reason.

A malformed or refused message is answered with ``error`` naming the reason, and the connection
stays open. An unforeseen failure (say the database is down) closes the socket with 1011, so
that the controller reconnects and resends what is not acknowledged. When the socket closes,
the hub starts the grace period of the robot's running sessions.
"""

from __future__ import annotations

import asyncio
import logging
import secrets
import time
from collections.abc import Callable
from contextlib import suppress
from dataclasses import dataclass, field
from typing import Any, Final, TypeVar

import numpy as np
import sqlalchemy as sa
from fastapi import APIRouter, WebSocket
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session, sessionmaker
from starlette.concurrency import run_in_threadpool
from starlette.websockets import WebSocketDisconnect

from backend.api.routes.sessions import apply_status
from backend.audit import Actor, record_audit
from backend.errors import ApiError
from backend.link.hub import LinkHub, RobotLink, get_hub
from backend.link.live import live_every, telemetry_message
from backend.models import (
    ParameterChange,
    Robot,
    SafetyEvent,
    SessionStatus,
    TelemetryChunk,
    TrainingSession,
    User,
)
from backend.program_events import ProgramEventError, public_event, store_program_event
from backend.schemas.events import SafetyTextPublic
from backend.schemas.sessions import ENDED_STATUSES, SESSION_TRANSITIONS, TargetStatus
from backend.security import Clock, hash_token, token_kind
from backend.session_summary import SummaryConflict, store_summary, with_times
from backend.telemetry_store import (
    SENT_KEY,
    Expected,
    IngestResult,
    RawChunk,
    ingest_chunk,
    ingest_chunks,
    seal_session,
)
from controller.device import DEVICE_SCHEMA, DeviceError, parse_device
from controller.link.messages import (
    PROTOCOL_VERSION,
    Ack,
    ControllerMessage,
    Error,
    Event,
    Hello,
    LinkProtocolError,
    Status,
    Summary,
    Telemetry,
    encode,
    parse_controller_message,
)
from controller.telemetry import TELEMETRY_COLUMNS
from controller.telemetry import TelemetryChunk as TelemetryChunkMessage

logger = logging.getLogger(__name__)
T = TypeVar("T")

router = APIRouter(tags=["robot link"])

LINK_PATH: Final = "/robot/link"
LAST_SEEN_WRITE_S: Final = 30.0
MAX_BATCH: Final = 16
"""Telemetry frames stored in one transaction at most."""
INBOX_FRAMES: Final = 256
"""Frames read ahead of their handling (then the socket waits: TCP back-pressure)."""
"""``robots.last_seen_at`` is written at most this often from status messages."""
DEFAULT_PERIOD_S: Final = 0.002

CLOSE_POLICY: Final = 1008
CLOSE_PROTOCOL: Final = 1002
CLOSE_BAD_DATA: Final = 1007
CLOSE_INTERNAL: Final = 1011
CLOSE_TRY_AGAIN: Final = 1013
DB_PATIENCE_S: Final = 120.0
"""How long a link's own database work (events, summary, hello) retries a database that is
locked, busy or gone before the link is closed (1011) for the controller to reconnect."""

#: Controller state → session status; states not listed (idle, ready) change no session.
STATE_TO_STATUS: Final[dict[str, TargetStatus]] = {
    "running": "running",
    "paused": "paused",
    "stopped": "completed",
    "fault": "fault",
    "estop": "aborted",
}
#: A summary's final controller state → the session's end status (others: aborted).
FINAL_STATE_TO_STATUS: Final[dict[str, TargetStatus]] = {
    "stopped": "completed",
    "fault": "fault",
    "estop": "aborted",
}


class LinkRefused(Exception):  # noqa: N818 - reads as the condition
    """The handshake or hello is refused; the socket closes with ``code`` and the reason."""

    def __init__(self, code: int, reason: str) -> None:
        super().__init__(reason)
        self.code = code
        self.reason = reason


class LinkMessageError(Exception):
    """A message that is refused (answered with ``error``; the connection stays)."""


@dataclass(slots=True)
class _Outcome:
    """What handling one message produced, for the loop side to send and publish."""

    ack: Ack | None = None
    live: list[dict[str, Any]] = field(default_factory=list)
    status: tuple[int, SessionStatus, str] | None = None
    parameter_change: tuple[str, int] | None = None
    error: Exception | None = None


@dataclass(frozen=True, slots=True)
class _Stored:
    """A chunk handled inside a batch (before the commit)."""

    session_id: int
    chunk: TelemetryChunkMessage
    new: bool
    started: bool
    period_s: float


async def _patiently(fn: Callable[..., T], *args: Any) -> T:
    """``fn(*args)`` in the thread pool, retried while the database cannot take it
    (``OperationalError``: SQLite's write lock held elsewhere, a full disk, a lost server), for
    up to ``DB_PATIENCE_S``: a busy database makes a robot's answers wait, it never drops its
    link mid-session."""
    deadline = time.monotonic() + DB_PATIENCE_S
    pause_s = 0.05
    while True:
        try:
            return await run_in_threadpool(fn, *args)
        except OperationalError as exc:
            if time.monotonic() + pause_s > deadline:
                raise
            logger.info("database busy (%s): retrying in %.2f s", str(exc).splitlines()[0][:120],
                        pause_s)  # fmt: skip
            await asyncio.sleep(pause_s)
            pause_s = min(1.0, pause_s * 2)


def _bearer(websocket: WebSocket) -> str | None:
    header = websocket.headers.get("authorization")
    if header is None:
        return None
    scheme, _, value = header.partition(" ")
    if scheme.lower() != "bearer" or not value.strip():
        return None
    return value.strip()


def _authenticate(factory: sessionmaker[Session], token: str | None) -> tuple[int, str]:
    if token is None:
        raise LinkRefused(
            CLOSE_POLICY, "robot token required: send 'Authorization: Bearer hlr_...'"
        )
    if token_kind(token) != "robot":
        raise LinkRefused(CLOSE_POLICY, "the robot link takes robot tokens only")
    with factory() as db:
        row = db.execute(
            sa.select(Robot.id, Robot.name).where(Robot.token_hash == hash_token(token))
        ).one_or_none()
    if row is None:
        raise LinkRefused(CLOSE_POLICY, "unknown robot token")
    return int(row.id), str(row.name)


def _device_document(hello: Hello) -> dict[str, Any]:
    """The robot's device report as a device-file document (what ``parse_device`` reads)."""
    return {"schema": DEVICE_SCHEMA, **hello.device.model_dump(mode="json")}


class LinkConnection:
    """One controller's socket: reads frames in order, handles each, answers."""

    def __init__(self, websocket: WebSocket, hub: LinkHub) -> None:
        self.websocket = websocket
        self.hub = hub
        self.factory: sessionmaker[Session] = websocket.app.state.session_factory
        self.clock: Clock = websocket.app.state.clock
        self.robot_id = 0
        self.robot_name = ""
        self.actor = ""
        self.link: RobotLink | None = None
        self._telemetry_acked: dict[int, int] = {}
        self._telemetry_seen: dict[int, int] = {}
        self._event_next: dict[int, int] = {}
        self._periods: dict[int, float] = {}
        self._started: set[int] = set()
        """Sessions this transaction moved from planned to running (reported once)."""
        self._last_seen_written = 0.0

    # --- socket -------------------------------------------------------------------------------

    async def send_text(self, text: str) -> None:
        await self.websocket.send_text(text)

    async def close(self, code: int, reason: str) -> None:
        await self.websocket.close(code=code, reason=reason[:120])

    async def send_error(self, reason: str, request_id: str | None = None) -> None:
        message = Error(reason=reason[:1000], request_id=request_id)
        if self.link is not None:
            await self.link.send(message)
        else:
            await self.send_text(encode(message))

    async def run(self) -> None:
        await self.websocket.accept()
        try:
            self.robot_id, self.robot_name = await _patiently(
                _authenticate, self.factory, _bearer(self.websocket)
            )
        except LinkRefused as exc:
            logger.info("robot link refused: %s", exc.reason)
            await self.close(exc.code, exc.reason)
            return
        self.actor = f"robot:{self.robot_name}"
        if getattr(self.websocket.app.state, "link_supervisor", None) is not None:
            logger.warning(
                "robot %r dialled the API port: its link shares the API's CPU; point its "
                "--backend at the link port for link workers of its own", self.robot_name,
            )  # fmt: skip
        try:
            await self._read_frames()
        except LinkRefused as exc:
            logger.warning("robot %r link closed: %s", self.robot_name, exc.reason)
            await self.send_error(exc.reason)
            await self.close(exc.code, exc.reason)
        except WebSocketDisconnect:
            pass
        except Exception:
            error_id = secrets.token_hex(6)
            logger.exception("robot %r link failed (error %s)", self.robot_name, error_id)
            try:
                await self.close(CLOSE_INTERNAL, f"internal error {error_id}: reconnect")
            except Exception as exc:  # the socket may be gone already
                logger.debug("closing a failed link: %s", exc)
        finally:
            if self.link is not None:
                self.hub.detach(self.link)
                await _patiently(self._record_disconnect)

    async def _read_frames(self) -> None:
        inbox: asyncio.Queue[str | bytes] = asyncio.Queue(maxsize=INBOX_FRAMES)
        receiver = asyncio.create_task(self._receive(inbox))
        try:
            held: str | bytes | None = None
            while True:
                if held is not None:
                    message = await self._parse(held)
                    held = None
                    if message is None:
                        continue
                else:
                    message = await self._next(inbox, receiver)
                    if message is None:
                        return
                if isinstance(message, Telemetry) and self.link is not None:
                    # Frames already waiting are stored in one transaction: one fsync for all
                    # (group commit), which is what keeps up when many robots stream at once.
                    batch = [message]
                    while len(batch) < MAX_BATCH and not inbox.empty():
                        frame = inbox.get_nowait()
                        try:
                            following = parse_controller_message(frame)
                        except LinkProtocolError:
                            following = None
                        if not isinstance(following, Telemetry):
                            held = frame  # handled (or refused) after the batch, in order
                            break
                        batch.append(following)
                    await self._telemetry_frames(self.link, batch)
                    continue
                try:
                    await self._handle(message)
                except (LinkMessageError, ApiError, LinkProtocolError) as exc:
                    await self._refused(message.type, exc)
        finally:
            receiver.cancel()
            with suppress(asyncio.CancelledError):
                await receiver

    async def _receive(self, inbox: asyncio.Queue[str | bytes]) -> None:
        while True:
            frame = await self.websocket.receive()
            if frame["type"] == "websocket.disconnect":
                return
            data = frame.get("text")
            if data is None:
                data = frame.get("bytes") or b""
            await inbox.put(data)

    async def _next(
        self, inbox: asyncio.Queue[str | bytes], receiver: asyncio.Task[None]
    ) -> ControllerMessage | None:
        """The next valid message (malformed frames are answered and skipped), or None once
        the socket has closed and every frame received before is handled."""
        while True:
            if inbox.empty():
                if receiver.done():
                    if not receiver.cancelled() and receiver.exception() is not None:
                        raise WebSocketDisconnect(code=CLOSE_INTERNAL)
                    return None
                getter = asyncio.ensure_future(inbox.get())
                await asyncio.wait({getter, receiver}, return_when=asyncio.FIRST_COMPLETED)
                if not getter.done():
                    getter.cancel()
                    continue
                frame = getter.result()
            else:
                frame = inbox.get_nowait()
            message = await self._parse(frame)
            if message is not None:
                return message

    async def _parse(self, frame: str | bytes) -> ControllerMessage | None:
        try:
            return parse_controller_message(frame)
        except LinkProtocolError as exc:
            await self.send_error(f"malformed message: {exc}")
            return None

    async def _refused(self, kind: str, exc: Exception) -> None:
        reason = exc.detail if isinstance(exc, ApiError) else str(exc)
        logger.info("robot %r: %s refused: %s", self.robot_name, kind, reason)
        await self.send_error(f"{kind}: {reason}")

    async def _handle(self, message: ControllerMessage) -> None:
        if isinstance(message, Hello):
            await self._hello(message)
            return
        if self.link is None:
            raise LinkMessageError("send hello first")
        link = self.link
        if isinstance(message, Status):
            self.hub.update_status(link, message)
            if time.monotonic() - self._last_seen_written >= LAST_SEEN_WRITE_S:
                self._last_seen_written = time.monotonic()
                await _patiently(self._touch_last_seen)
            return
        if isinstance(message, Error):
            if message.request_id is None or not link.observe_error(
                message.request_id, message.reason
            ):
                logger.warning("robot %r reports an error: %s", self.robot_name, message.reason)
            return
        if isinstance(message, Telemetry):
            await self._telemetry_frames(link, [message])
            return
        if isinstance(message, Event):
            outcome = await _patiently(self._event, message)
            self._observe_event(link, message, outcome)
        else:
            outcome = await _patiently(self._summary, message)
        await self._finish(link, outcome)

    async def _telemetry_frames(self, link: RobotLink, messages: list[Telemetry]) -> None:
        job = _TelemetryJob(self, messages)
        outcomes = await asyncio.wrap_future(self.hub.ingest.submit(job))
        for message, outcome in zip(messages, outcomes, strict=True):
            if outcome.error is not None:
                await self._refused(message.type, outcome.error)
            else:
                await self._finish(link, outcome)

    async def _finish(self, link: RobotLink, outcome: _Outcome) -> None:
        if outcome.ack is not None:
            await link.send(outcome.ack)
        for live in outcome.live:
            self.hub.publish_session(int(live["session_id"]), live)
        if outcome.status is not None:
            session_id, status, reason = outcome.status
            self.hub.publish_session_status(session_id, status, reason=reason)

    def _observe_event(self, link: RobotLink, event: Event, outcome: _Outcome) -> None:
        latch_changed = link.observe_latch(event)
        if event.kind == "state" and event.state is not None:
            link.observe_state(event.state, event.session_id)
            self.hub.update_presence(link)
        elif latch_changed:
            self.hub.update_presence(link)
        if outcome.parameter_change is not None:
            request_id, change_id = outcome.parameter_change
            link.observe_parameter_change(request_id, change_id)
        if event.direction is not None and event.direction.request_id is not None:
            link.observe_direction(event.direction.request_id)

    # --- hello --------------------------------------------------------------------------------

    async def _hello(self, hello: Hello) -> None:
        if self.link is not None:
            raise LinkMessageError("hello was already received on this connection")
        if hello.protocol_version != PROTOCOL_VERSION:
            raise LinkRefused(
                CLOSE_PROTOCOL,
                f"protocol version {hello.protocol_version} is not supported: this backend "
                f"speaks version {PROTOCOL_VERSION}; update the controller or the backend",
            )
        document = _device_document(hello)
        try:
            parse_device(document, source="hello.device", report=True)
        except DeviceError as exc:
            raise LinkRefused(CLOSE_BAD_DATA, str(exc)) from exc
        if hello.session_id is None and not self.hub.ingest.admits_new_links():
            # The database is behind: turn a robot away at connect rather than take one more
            # and fall further behind the robots in session (one in session always comes in).
            backlog = self.hub.ingest.backlog_s()
            raise LinkRefused(
                CLOSE_TRY_AGAIN,
                f"the database is {backlog:.0f} s behind storing telemetry: try again later",
            )
        await _patiently(self._record_hello, hello, document)
        self._last_seen_written = time.monotonic()
        self.link = RobotLink(
            robot_id=self.robot_id,
            robot_name=self.robot_name,
            send_text=self.send_text,
            close=self.close,
            software_version=hello.software_version,
            view_port=hello.view_port,
            state=hello.state,
            session_id=hello.session_id,
            connected_at=self.clock(),
        )
        await self.hub.attach(self.link)

    def _record_hello(self, hello: Hello, document: dict[str, Any]) -> None:
        with self.factory() as db:
            robot = db.get(Robot, self.robot_id)
            if robot is None:
                raise LinkRefused(CLOSE_POLICY, "this robot was deleted")
            robot.device = document
            robot.software_version = hello.software_version[:64]
            robot.last_seen_at = self.clock()
            record_audit(
                db,
                actor=robot,
                action="robot.link.connect",
                object_type="robot",
                object_id=robot.id,
                detail={
                    "software_version": hello.software_version[:64],
                    "state": hello.state,
                    "session_id": hello.session_id,
                    "unfinished_sessions": hello.unfinished_sessions[:20],
                },
            )
            db.commit()

    def _touch_last_seen(self) -> None:
        with self.factory() as db:
            db.execute(
                sa.update(Robot).where(Robot.id == self.robot_id).values(last_seen_at=self.clock())
            )
            db.commit()

    def _record_disconnect(self) -> None:
        try:
            with self.factory() as db:
                robot = db.get(Robot, self.robot_id)
                if robot is None:
                    return
                robot.last_seen_at = self.clock()
                record_audit(
                    db,
                    actor=robot,
                    action="robot.link.disconnect",
                    object_type="robot",
                    object_id=robot.id,
                )
                db.commit()
        except Exception:
            logger.exception("recording the disconnect of robot %r failed", self.robot_name)

    # --- sessions -----------------------------------------------------------------------------

    def _session(self, db: Session, session_id: str) -> TrainingSession:
        """The session of ``session_id`` if it is assigned to this robot (otherwise the same
        refusal whether it exists or not)."""
        row = db.get(TrainingSession, int(session_id)) if session_id.isdigit() else None
        if row is None or row.robot_id != self.robot_id:
            raise LinkMessageError(
                f"session {session_id} is not assigned to robot {self.robot_name!r}"
            )
        return row

    def _move(
        self,
        db: Session,
        row: TrainingSession,
        status: TargetStatus,
        reason: str,
        actor: Actor | None = None,
    ) -> TargetStatus | None:
        """Move the session toward ``status`` (via running when it never started), audited as
        ``actor`` (default: this robot); returns the new status, or None when nothing changed
        or the table forbids it (logged)."""
        actor = self.actor if actor is None else actor
        if row.status == status:
            return None
        if row.status in ENDED_STATUSES:
            logger.info("session %s is %s: ignoring the controller's %s (%s)",
                        row.id, row.status, status, reason)  # fmt: skip
            return None
        if row.status == "planned" and status not in SESSION_TRANSITIONS["planned"]:
            apply_status(db, row, "running", now=self.clock(), actor=actor, reason=reason)
        if status not in SESSION_TRANSITIONS[row.status]:
            logger.warning("session %s: the controller reports %s while it is %s; kept",
                           row.id, status, row.status)  # fmt: skip
            return None
        apply_status(db, row, status, now=self.clock(), actor=actor, reason=reason)
        return status

    def _requester(self, db: Session, by: str | None) -> tuple[Actor | None, str]:
        """Whom a state change is audited as, and what its reason adds: the user the controller
        names (``by``: who pressed pause, stop or e-stop, in the web UI or the 3-D view) acting
        through this robot; None (the robot itself) when nobody asked or the name is unknown."""
        if not by:
            return None, ""
        user = db.scalar(sa.select(User).where(User.username == by))
        if user is None:
            logger.warning("robot %r names an unknown user %r as the cause of a state change",
                           self.robot_name, by)  # fmt: skip
            return None, f", asked by {by!r} (no such user)"
        return user, f", asked by {by} through robot {self.robot_name!r}"

    # --- telemetry ----------------------------------------------------------------------------

    def telemetry_alone(self, messages: list[Telemetry]) -> list[_Outcome]:
        """Store chunks one transaction each (when a shared transaction failed)."""
        outcomes: list[_Outcome] = []
        for message in messages:
            with self.factory() as db:
                stored = [self.store_chunk(db, message, commit=True)]
                outcomes.extend(self.answers(db, [message], stored))
        return outcomes

    def store_chunk(
        self, db: Session, message: Telemetry, *, commit: bool = False
    ) -> _Stored | Exception:
        """One chunk in a transaction of its own (``commit=True``) or the caller's."""
        try:
            chunk = message.to_chunk()
            row = self._running_session(db, message.session_id, chunk.first_tick)
            result = ingest_chunk(db=db, session=row, chunk=_raw(chunk), commit=commit)
        except (LinkMessageError, ApiError, LinkProtocolError) as exc:
            return exc
        return self._stored(row, chunk, result)

    def store_chunks(self, db: Session, messages: list[Telemetry]) -> list[_Stored | Exception]:
        """Several chunks in the caller's transaction (flushed, not committed), each judged as
        :meth:`store_chunk` judges it, with the statements batched per session."""
        stored: list[_Stored | Exception | None] = [None] * len(messages)
        sessions: dict[str, list[tuple[int, TelemetryChunkMessage]]] = {}
        for index, message in enumerate(messages):
            try:
                sessions.setdefault(message.session_id, []).append((index, message.to_chunk()))
            except LinkProtocolError as exc:
                stored[index] = exc
        for session_id, chunks in sessions.items():
            try:
                row = self._running_session(db, session_id, chunks[0][1].first_tick)
            except (LinkMessageError, ApiError) as exc:
                for index, _chunk in chunks:
                    stored[index] = exc
                continue
            results = ingest_chunks(
                db=db, session=row, chunks=[_raw(chunk) for _index, chunk in chunks]
            )
            for (index, chunk), result in zip(chunks, results, strict=True):
                stored[index] = (
                    self._stored(row, chunk, result) if isinstance(result, IngestResult)
                    else result
                )  # fmt: skip
        return [item for item in stored if item is not None]

    def _running_session(self, db: Session, session_id: str, first_tick: int) -> TrainingSession:
        row = self._session(db, session_id)
        if row.status == "planned":
            # Telemetry proves the controller runs the session, even if its state event has
            # not arrived (yet).
            apply_status(db, row, "running", now=self.clock(), actor=self.actor,
                         reason=f"telemetry from tick {first_tick}")  # fmt: skip
            self._started.add(row.id)
        return row

    def _stored(
        self, row: TrainingSession, chunk: TelemetryChunkMessage, result: IngestResult
    ) -> _Stored:
        started = row.id in self._started
        self._started.discard(row.id)
        return _Stored(
            session_id=row.id,
            chunk=chunk,
            new=result.status == "stored",
            started=started,
            period_s=self._period_s(row),
        )

    def answers(
        self, db: Session, messages: list[Telemetry], stored: list[_Stored | Exception]
    ) -> list[_Outcome]:
        outcomes = [_Outcome() for _ in messages]
        last_of_session: dict[int, int] = {}
        for index, item in enumerate(stored):
            outcome = outcomes[index]
            if isinstance(item, Exception):
                outcome.error = item
                continue
            if item.started:
                outcome.status = (item.session_id, "running", "telemetry arrived")
            acked = self._acked_upto(db, item.session_id, item.chunk.seq)
            if acked >= 0:
                outcome.ack = Ack(
                    session_id=messages[index].session_id, stream="telemetry", seq=acked
                )
                last_of_session[item.session_id] = index
            else:
                logger.warning("session %s: chunk %s stored, but chunk 0 is still missing",
                               item.session_id, item.chunk.seq)  # fmt: skip
            if item.new:
                live = self._live_telemetry(
                    item.session_id, item.chunk.seq, item.chunk.columns, item.chunk.last_tick,
                    item.period_s,
                )  # fmt: skip
                if live is not None:
                    outcome.live.append(live)
        # Acks are cumulative: the last one of each session in the batch says it all.
        keep = set(last_of_session.values())
        for index, outcome in enumerate(outcomes):
            if index not in keep:
                outcome.ack = None
        return outcomes

    def _acked_upto(self, db: Session, session_id: int, seq: int) -> int:
        """The highest seq s such that every chunk 0..s of the session is stored."""
        acked = self._telemetry_acked.get(session_id, -1)
        seen = max(self._telemetry_seen.get(session_id, -1), seq)
        self._telemetry_seen[session_id] = seen
        if seq <= acked:
            return acked
        if seq == acked + 1 and seen == seq:
            self._telemetry_acked[session_id] = seq
            return seq
        count = db.scalar(
            sa.select(sa.func.count())
            .select_from(TelemetryChunk)
            .where(TelemetryChunk.session_id == session_id, TelemetryChunk.seq <= seen)
        )
        if count == seen + 1:
            acked = seen
        else:
            stored = db.scalars(
                sa.select(TelemetryChunk.seq)
                .where(TelemetryChunk.session_id == session_id)
                .order_by(TelemetryChunk.seq)
            )
            acked = -1
            for stored_seq in stored:
                if stored_seq != acked + 1:
                    break
                acked = stored_seq
        self._telemetry_acked[session_id] = acked
        return acked

    def _period_s(self, row: TrainingSession) -> float:
        period = self._periods.get(row.id)
        if period is None:
            value = (row.program or {}).get("period_s", DEFAULT_PERIOD_S)
            period = (
                float(value) if isinstance(value, int | float) and value > 0 else (DEFAULT_PERIOD_S)
            )
            self._periods[row.id] = period
        return period

    def _live_telemetry(
        self,
        session_id: int,
        seq: int,
        columns: Any,
        last_tick: int,
        period_s: float,
    ) -> dict[str, Any] | None:
        # Chunks resent after a reconnect were live long ago: stream only what is new.
        if not self.hub.advance_live(session_id, last_tick):
            return None
        if not self.hub.has_viewers(session_id):
            return None
        arrays = {
            column.name: np.frombuffer(columns[column.name], dtype=column.dtype)
            for column in TELEMETRY_COLUMNS
        }
        return telemetry_message(
            session_id=session_id,
            seq=seq,
            columns=arrays,
            period_s=period_s,
            every=live_every(period_s),
        )

    # --- events -------------------------------------------------------------------------------

    def _event(self, event: Event) -> _Outcome:
        outcome = _Outcome()
        if event.session_id is None:
            if event.kind != "state":
                logger.info("robot %r: a %s event outside any session, not stored",
                            self.robot_name, event.kind)  # fmt: skip
            return outcome
        with self.factory() as db:
            row = self._session(db, event.session_id)
            self._check_event_seq(row.id, event.seq)
            if event.kind == "state":
                target = STATE_TO_STATUS.get(event.state or "")
                if target == "completed" and self._shut_down(db, row):
                    target = "aborted"
                    reason = f"controller shutdown: {event.previous_state} -> stopped at tick " \
                             f"{event.tick}"  # fmt: skip
                    moved = self._move(db, row, target, reason)
                    if moved is not None:
                        outcome.status = (row.id, moved, reason)
                elif target is not None:
                    actor, asked = self._requester(db, event.by)
                    reason = f"controller: {event.previous_state} -> {event.state} at tick " \
                             f"{event.tick}{asked}"  # fmt: skip
                    moved = self._move(db, row, target, reason, actor)
                    if moved is not None:
                        outcome.status = (row.id, moved, reason)
            elif event.kind == "parameter_change":
                outcome.parameter_change = self._store_parameter_change(db, row, event)
            elif event.kind in ("segment", "direction"):
                try:
                    store_program_event(db, row.id, event)
                except ProgramEventError as exc:
                    raise LinkMessageError(str(exc)) from exc
            else:
                self._store_safety(db, row, event)
            db.commit()
            session_id = row.id
        outcome.ack = Ack(session_id=event.session_id, stream="event", seq=event.seq)
        live: dict[str, Any] = {
            "type": "event",
            "session_id": session_id,
            "event": event.model_dump(mode="json", exclude={"type"}),
        }
        if event.safety is not None:  # the plain words the UI shows (controller.safety_texts)
            live["text"] = SafetyTextPublic.of(event.safety.kind).model_dump()
        if event.kind in ("segment", "direction"):  # the flat form GET .../events gives
            detail = event.segment or event.direction
            assert detail is not None
            live["program"] = public_event(
                event.kind, event.tick, event.time_s,
                detail.model_dump(mode="json", exclude={"request_id"}), event.by,
            )  # fmt: skip
        outcome.live.append(live)
        return outcome

    def _check_event_seq(self, session_id: int, seq: int) -> None:
        expected = self._event_next.get(session_id)
        if expected is not None and seq > expected:
            logger.warning("session %s: event seq %s follows %s: %s event(s) never arrived",
                           session_id, seq, expected - 1, seq - expected)  # fmt: skip
        self._event_next[session_id] = max(expected or 0, seq + 1)

    def _store_parameter_change(
        self, db: Session, row: TrainingSession, event: Event
    ) -> tuple[str, int] | None:
        change = event.parameter_change
        if change is None:
            raise LinkMessageError("a parameter_change event needs parameter_change")
        after = change.after.model_dump(mode="json")
        existing = db.scalar(
            sa.select(ParameterChange.id).where(
                ParameterChange.session_id == row.id,
                ParameterChange.tick == event.tick,
                ParameterChange.source == change.source,
            )
        )
        if existing is None:
            changed_by_id = None
            if change.changed_by:
                changed_by_id = db.scalar(
                    sa.select(User.id).where(User.username == change.changed_by)
                )
            stored = ParameterChange(
                session_id=row.id,
                tick=event.tick,
                time_s=event.time_s,
                before=change.before.model_dump(mode="json"),
                after=after,
                source=change.source,
                changed_by_id=changed_by_id,
            )
            db.add(stored)
            db.flush()
            existing = stored.id
            row.params_current = after
            record_audit(
                db,
                actor=self.actor,
                action="session.parameters.applied",
                object_type="session",
                object_id=row.id,
                detail={"change_id": stored.id, "source": change.source, "tick": event.tick,
                        "changed_by": change.changed_by, "request_id": change.request_id},
            )  # fmt: skip
        if change.request_id is None:
            return None
        return change.request_id, existing

    @staticmethod
    def _shut_down(db: Session, row: TrainingSession) -> bool:
        """Whether the controller recorded a ``shutdown`` safety event in this session (its
        stop is then the controller's exit, stored as aborted, never as completed)."""
        return db.scalar(
            sa.select(SafetyEvent.id).where(
                SafetyEvent.session_id == row.id, SafetyEvent.kind == "shutdown"
            ).limit(1)
        ) is not None  # fmt: skip

    def _store_safety(self, db: Session, row: TrainingSession, event: Event) -> None:
        report = event.safety
        if report is None:
            raise LinkMessageError("a safety event needs safety")
        existing = db.scalar(
            sa.select(SafetyEvent.id).where(
                SafetyEvent.session_id == row.id,
                SafetyEvent.tick == event.tick,
                SafetyEvent.kind == report.kind,
            )
        )
        if existing is not None:
            return
        db.add(
            SafetyEvent(
                session_id=row.id,
                tick=event.tick,
                time_s=event.time_s,
                kind=report.kind,
                value=report.value,
                threshold=report.threshold,
                message=report.message,
            )
        )
        logger.warning("session %s safety event %s at tick %s: %s",
                       row.id, report.kind, event.tick, report.message)  # fmt: skip

    # --- summary ------------------------------------------------------------------------------

    def _summary(self, message: Summary) -> _Outcome:
        report = message.summary
        outcome = _Outcome()
        with self.factory() as db:
            row = self._session(db, message.session_id)
            if row.status == "planned":
                raise LinkMessageError(
                    f"session {row.id} has not started: it has nothing to summarise"
                )
            sent = Expected(
                first_tick=report.first_tick,
                last_tick=report.last_tick,
                n_samples=report.n_samples,
            )
            features: dict[str, Any] = report.model_dump(
                mode="json", exclude={"first_tick", "last_tick", "n_samples"}
            )
            features[SENT_KEY] = {
                "first_tick": report.first_tick,
                "last_tick": report.last_tick,
                "n_samples": report.n_samples,
            }
            try:
                features = with_times(features)
                store_summary(db, row=row, features=features, actor=self.actor)
            except (ValueError, SummaryConflict) as exc:
                raise LinkMessageError(str(exc)) from exc
            row.telemetry_complete = None
            result = seal_session(db=db, session=row, expected=sent)
            target = FINAL_STATE_TO_STATUS.get(report.final_state, "aborted")
            if target == "completed" and self._shut_down(db, row):
                target = "aborted"  # the controller shut down: not a completed session
            reason = f"summary: {report.final_state} ({report.reason})"
            moved = self._move(db, row, target, reason)
            record_audit(
                db,
                actor=self.actor,
                action="session.summary",
                object_type="session",
                object_id=row.id,
                detail={"complete": result.complete, "n_samples": result.n_samples,
                        "problems": list(result.problems), "final_state": report.final_state},
            )  # fmt: skip
            db.commit()
            status = row.status
            session_id = row.id
        outcome.ack = Ack(session_id=message.session_id, stream="summary", seq=0)
        outcome.live.append(
            {"type": "session", "session_id": session_id, "status": status, "reason": reason,
             "summary": True, "telemetry_complete": result.complete,
             "n_samples": result.n_samples, "checksum": result.checksum,
             "problems": list(result.problems)}
        )  # fmt: skip
        if moved is not None:
            logger.info("session %s ended %s by its summary", session_id, moved)
        return outcome


def _raw(chunk: TelemetryChunkMessage) -> RawChunk:
    return RawChunk(
        seq=chunk.seq, first_tick=chunk.first_tick, n_samples=chunk.n_samples,
        columns=chunk.columns,
    )  # fmt: skip


class _TelemetryJob:
    """One link's waiting telemetry frames, stored in the shared group-commit transaction."""

    def __init__(self, connection: LinkConnection, messages: list[Telemetry]) -> None:
        self.connection = connection
        self.messages = messages

    @staticmethod
    def prepare_batch(db: Session, jobs: list[_TelemetryJob]) -> None:
        """Load every session the batch's chunks name in one query (each chunk then finds its
        row in the session's identity map instead of a query of its own)."""
        ids = {int(m.session_id) for job in jobs for m in job.messages if m.session_id.isdigit()}
        if ids:
            # The identity map holds rows weakly: keep them for the transaction's length.
            db.info["prefetched_sessions"] = db.scalars(
                sa.select(TrainingSession).where(TrainingSession.id.in_(ids))
            ).all()

    def store(self, db: Session) -> list[_Stored | Exception]:
        return self.connection.store_chunks(db, self.messages)

    def answer(self, db: Session, stored: list[_Stored | Exception]) -> list[_Outcome]:
        return self.connection.answers(db, self.messages, stored)

    def alone(self) -> list[_Outcome]:
        return self.connection.telemetry_alone(self.messages)


@router.websocket(LINK_PATH)
async def robot_link(websocket: WebSocket) -> None:
    """The robot link: a controller's one WebSocket to the backend (see the module text)."""
    await LinkConnection(websocket, get_hub(websocket)).run()
