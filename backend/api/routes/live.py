"""Live WebSockets for browsers: ``/api/v1/sessions/{id}/live`` and ``/api/v1/robots/live``.

Authentication happens on the handshake, as for every route: the ``helrr_session`` cookie (or
``Authorization: Bearer`` with a personal API token, for scripts), with the ``Origin`` checked
(``backend.security.check_origin``). A refused handshake is accepted and closed at once with
code 1008 and the reason (no session, an expired one, a foreign origin, an unknown session id).
The credential is checked again every ``REVALIDATE_S``: a socket outliving its sign-in is closed
(1008) too. Opening a session's stream is audited (``session.live``).

Server → browser messages (JSON objects with ``type``):

- ``hello`` (first): ``session`` (id, status, mode, robot, period, current parameters, stored
  sample count and last tick) or ``robots`` (every registered robot with its presence), the
  telemetry ``columns`` and the live decimation ``every``.
- ``telemetry``: ``{"session_id", "seq", "period_s", "every", "n_samples", "columns": {name:
  [values]}}`` — the session's samples whose tick is a multiple of ``every`` (≤ 60 Hz), every
  column of ``controller.telemetry.TELEMETRY_COLUMNS``, non-finite values as null.
- ``event``: ``{"session_id", "event": {seq, tick, time_s, kind, state, previous_state,
  parameter_change, safety}}`` — state changes, applied parameter changes, safety events.
- ``session``: ``{"session_id", "status", "reason", ...}`` — a status change (with the
  summary's completeness when it arrived).
- ``status``: ``{"robot_id", "status": {state, phase, session_id, tick, time_s, pedal_mm,
  error_mm, speed_mm_s, mcf_n, cycles, overruns, dropped_samples}}`` (1–10 Hz).
- ``robot``: a robot's presence: ``online`` (false: the link is lost; a session stream adds
  ``grace_s`` and ``abort_at``, when the session will be aborted unless the robot returns),
  its ``state``, last ``status``, ``view_port`` and ``cause`` (while it is latched in fault or
  estop: ``{state, kind, message, session_id, time_s}`` of the safety event that latched it,
  else null). ``/robots/live`` sends one on every state change and status (1–10 Hz).
- ``session`` on ``/robots/live``: every session's status changes, as on its own stream.
- ``dropped``: ``{"messages": n}`` — this browser fell behind and missed n messages.

Browser → server: ``{"type": "ping"}`` is answered ``{"type": "pong"}``; anything else is
ignored. Each browser has a bounded queue: a slow one loses its oldest messages, never slowing
another browser or the robot's ingest.
"""

from __future__ import annotations

import asyncio
import logging
from contextlib import suppress
from typing import Any, Final

import sqlalchemy as sa
from fastapi import APIRouter, WebSocket
from sqlalchemy.orm import Session, sessionmaker
from starlette.concurrency import run_in_threadpool
from starlette.websockets import WebSocketDisconnect, WebSocketState

from backend.api.deps import MAX_ID, get_principal
from backend.audit import record_audit
from backend.errors import ApiError
from backend.link.hub import LinkHub, get_hub
from backend.link.live import (
    ROBOTS_CHANNEL,
    SESSIONS_CHANNEL,
    ClientQueue,
    encode_live,
    live_every,
    session_channel,
)
from backend.models import Robot, TrainingSession, User
from controller.telemetry import COLUMN_NAMES

logger = logging.getLogger(__name__)

router = APIRouter(tags=["live"])

REVALIDATE_S: Final = 60.0
"""How often an open stream re-checks its credential."""
CLOSE_POLICY: Final = 1008
DEFAULT_PERIOD_S: Final = 0.002


class _Refused(Exception):  # noqa: N818 - reads as the condition
    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


def _principal_user(websocket: WebSocket, db: Session) -> User:
    try:
        principal = get_principal(
            websocket, db, websocket.app.state.settings, websocket.app.state.clock
        )
    except ApiError as exc:
        raise _Refused(exc.detail) from exc
    return principal.user


def _session_id(text: str) -> int:
    if not text.isdigit() or not 1 <= int(text) <= MAX_ID:
        raise _Refused(f"session id: expected a positive integer, got {text[:20]!r}")
    return int(text)


def _session_hello(websocket: WebSocket, session_id: int, hub: LinkHub) -> dict[str, Any]:
    factory: sessionmaker[Session] = websocket.app.state.session_factory
    with factory() as db:
        user = _principal_user(websocket, db)
        row = db.get(TrainingSession, session_id)
        if row is None:
            raise _Refused(f"no session with id {session_id}")
        robot_name = (
            None
            if row.robot_id is None
            else db.scalar(sa.select(Robot.name).where(Robot.id == row.robot_id))
        )
        record_audit(db, actor=user, action="session.live", object_type="session", object_id=row.id)
        db.commit()
        period = (row.program or {}).get("period_s", DEFAULT_PERIOD_S)
        period_s = (
            float(period) if isinstance(period, int | float) and period > 0 else (DEFAULT_PERIOD_S)
        )
        presence = None if row.robot_id is None else hub.presence(row.robot_id)
        return {
            "type": "hello",
            "session": {
                "id": row.id,
                "status": row.status,
                "mode": row.mode,
                "robot_id": row.robot_id,
                "robot_name": robot_name,
                "robot_online": presence is not None and presence.online,
                "period_s": period_s,
                "params_current": row.params_current,
                "n_samples": row.n_samples,
                "last_tick": row.last_tick,
                "started_at": None if row.started_at is None else row.started_at.isoformat(),
            },
            "robot": None if presence is None else presence.message(),
            "columns": list(COLUMN_NAMES),
            "every": live_every(period_s),
        }


def _robots_hello(websocket: WebSocket, hub: LinkHub) -> dict[str, Any]:
    factory: sessionmaker[Session] = websocket.app.state.session_factory
    with factory() as db:
        _principal_user(websocket, db)
        rows = db.execute(sa.select(Robot.id, Robot.name).order_by(Robot.name)).all()
    robots = []
    for row in rows:
        presence = hub.presence(row.id)
        if presence is None:
            robots.append({"type": "robot", "robot_id": row.id, "name": row.name, "online": False})
        else:
            robots.append(presence.message())
    return {"type": "hello", "robots": robots}


def _still_signed_in(websocket: WebSocket) -> None:
    factory: sessionmaker[Session] = websocket.app.state.session_factory
    with factory() as db:
        _principal_user(websocket, db)


async def _refuse(websocket: WebSocket, reason: str) -> None:
    logger.info("live stream refused: %s", reason)
    await websocket.close(code=CLOSE_POLICY, reason=reason[:120])


async def _pump(websocket: WebSocket, queue: ClientQueue) -> None:
    while True:
        text = await queue.get()
        missed = queue.take_dropped()
        if missed:
            await websocket.send_text(encode_live({"type": "dropped", "messages": missed}))
        await websocket.send_text(text)


async def _listen(websocket: WebSocket) -> None:
    while True:
        message = await websocket.receive()
        if message["type"] == "websocket.disconnect":
            return
        if message.get("text") and '"ping"' in message["text"]:
            await websocket.send_text(encode_live({"type": "pong"}))


async def _revalidate(websocket: WebSocket) -> str:
    while True:
        await asyncio.sleep(REVALIDATE_S)
        try:
            await run_in_threadpool(_still_signed_in, websocket)
        except _Refused as exc:
            return exc.reason


async def _stream(
    websocket: WebSocket, hub: LinkHub, channels: tuple[str, ...], queue: ClientQueue
) -> None:
    tasks = [
        asyncio.create_task(_pump(websocket, queue)),
        asyncio.create_task(_listen(websocket)),
        asyncio.create_task(_revalidate(websocket)),
    ]
    try:
        done, _pending = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        for task in done:
            if task is tasks[2] and not task.cancelled() and task.exception() is None:
                await _refuse(websocket, f"{task.result()}: sign in again")
            elif not task.cancelled() and task.exception() is not None:
                error = task.exception()
                if not isinstance(error, WebSocketDisconnect | RuntimeError | OSError):
                    logger.error("live stream %s failed", channels[0], exc_info=error)
    finally:
        for task in tasks:
            task.cancel()
        for task in tasks:
            with suppress(asyncio.CancelledError, Exception):
                await task
        for channel in channels:
            hub.live.unsubscribe(channel, queue)
        if websocket.client_state == WebSocketState.CONNECTED:
            with suppress(Exception):
                await websocket.close()


@router.websocket("/sessions/{session_id}/live")
async def session_live(websocket: WebSocket, session_id: str) -> None:
    """One session's live telemetry (≤ 60 Hz), events, status changes and its robot's status
    and presence (see the module text for the messages)."""
    hub = get_hub(websocket)
    await websocket.accept()
    try:
        sid = _session_id(session_id)
    except _Refused as exc:
        await _refuse(websocket, exc.reason)
        return
    channel = session_channel(sid)
    # Subscribe before the snapshot, so that nothing happening in between is missed.
    queue = hub.live.subscribe(channel)
    try:
        hello = await run_in_threadpool(_session_hello, websocket, sid, hub)
    except _Refused as exc:
        hub.live.unsubscribe(channel, queue)
        await _refuse(websocket, exc.reason)
        return
    await websocket.send_text(encode_live(hello))
    await _stream(websocket, hub, (channel,), queue)


@router.websocket("/robots/live")
async def robots_live(websocket: WebSocket) -> None:
    """Every robot's presence and status as it changes (``robot`` messages) and every
    session's status changes (``session`` messages)."""
    hub = get_hub(websocket)
    await websocket.accept()
    channels = (ROBOTS_CHANNEL, SESSIONS_CHANNEL)
    queue = hub.live.subscribe(ROBOTS_CHANNEL)
    hub.live.subscribe(SESSIONS_CHANNEL, queue=queue)
    try:
        hello = await run_in_threadpool(_robots_hello, websocket, hub)
    except _Refused as exc:
        for channel in channels:
            hub.live.unsubscribe(channel, queue)
        await _refuse(websocket, exc.reason)
        return
    await websocket.send_text(encode_live(hello))
    await _stream(websocket, hub, channels, queue)
