"""The patient's screen: a therapist issues and revokes it; the screen reads one session's live
stream with its view-only token, and may ask for a stop.

- ``POST /sessions/{id}/patient-view`` (admins and the subject's care team): a new token, its
  page address and the address as a QR code. Audited ``patient_view.issue``.
- ``DELETE /sessions/{id}/patient-view`` (admins and therapists): revoke the session's live
  tokens; open screens close within :data:`REVALIDATE_S`. Audited ``patient_view.revoke``. The
  session's end revokes them as well (``backend.patient_view``).
- ``WS /patient-view/live``: the token travels as a WebSocket subprotocol beside
  ``helrr.patient-view`` (``new WebSocket(url, ["helrr.patient-view", token])``), so it is in
  no URL and no log. First message ``hello`` (the session's plan: mode, FPVC parameters,
  targets, status; whether the stop request is offered; when the link expires), then the
  session's ``telemetry`` (only the columns the screen draws), ``session``, ``status`` and
  ``robot`` messages. A refusal (no, unknown, revoked or expired token, an ended session) is
  a close with code 1008 and the reason; the token is checked again every
  :data:`REVALIDATE_S`. Opening is audited ``patient_view.open`` (actor ``patient-view:<id>``).
- ``POST /patient-view/stop`` (``Authorization: Bearer hlp_…``): the patient's stop request,
  carried out as the controlled stop of ``POST /sessions/{id}/stop`` under the issuing
  therapist's authority. Audited ``patient_view.stop`` (actor ``patient-view:<id>``, with the
  issuer) and then ``session.stop``.
"""

from __future__ import annotations

import asyncio
import json
import logging
from contextlib import suppress
from typing import Any, Final

from fastapi import APIRouter, Request, WebSocket
from sqlalchemy.orm import Session, sessionmaker
from starlette.concurrency import run_in_threadpool
from starlette.websockets import WebSocketDisconnect, WebSocketState

from backend.api.deps import ClinicalUser, ClockDep, IdPath, SessionDep, SettingsDep
from backend.api.routes.session_control import stop_on_behalf
from backend.api.routes.sessions import get_session_or_404
from backend.audit import record_audit
from backend.care_team import require_session_care_team
from backend.errors import ApiError, Conflict, Forbidden, Unauthorized
from backend.link.hub import LinkHubDep, get_hub
from backend.link.live import encode_live, live_every, session_channel
from backend.models import PatientViewToken, TrainingSession, User
from backend.patient_view import (
    actor_of,
    issue_token,
    page_url,
    qr_svg_data_uri,
    revoke_session_tokens,
    verify_token,
)
from backend.schemas.patient_view import (
    PatientStopPublic,
    PatientViewCreate,
    PatientViewPublic,
    PatientViewsRevoked,
)

logger = logging.getLogger(__name__)

router = APIRouter(tags=["patient view"])

SUBPROTOCOL: Final = "helrr.patient-view"
REVALIDATE_S: Final = 2.0
"""How often an open patient screen re-checks its token (revoked, expired, session ended)."""
CLOSE_POLICY: Final = 1008
SCREEN_COLUMNS: Final = ("tick", "t_s", "mcf_filtered_n", "v_t_mm_s", "cycles", "phase")
"""The telemetry the screen draws: effort, pedal speed, cycles, phase."""
FORWARDED: Final = frozenset({"telemetry", "session", "status", "robot", "dropped"})
DEFAULT_PERIOD_S: Final = 0.002


def _origin(request: Request, settings: SettingsDep) -> str:
    """Where the therapist's page is served from (the screen opens the same origin), else the
    address this request came to."""
    origin = (request.headers.get("origin") or "").strip().rstrip("/")
    host = request.headers.get("host", "").strip().lower()
    if origin and origin != "null":
        netloc = origin.split("://", 1)[-1].lower()
        allowed = {o.lower().rstrip("/") for o in settings.allowed_origins}
        if netloc == host or origin.lower() in allowed:
            return origin
    return str(request.base_url).rstrip("/")


@router.post(
    "/sessions/{session_id}/patient-view", response_model=PatientViewPublic, status_code=201
)
def issue_patient_view(  # noqa: PLR0917 - FastAPI's dependencies are parameters
    session_id: IdPath,
    body: PatientViewCreate,
    request: Request,
    user: ClinicalUser,
    db: SessionDep,
    clock: ClockDep,
    settings: SettingsDep,
) -> PatientViewPublic:
    """A view-only link (and QR code) for the patient's screen of a planned or live session."""
    row = get_session_or_404(db, session_id)
    require_session_care_team(
        db, user=user, session=row, action="patient_view.issue", doing="open a patient screen of"
    )
    token, token_row = issue_token(
        db, session=row, user=user, minutes=body.minutes, allow_stop=body.allow_stop, now=clock()
    )
    db.commit()
    url = page_url(_origin(request, settings), token)
    return PatientViewPublic(
        session_id=row.id,
        token_id=token_row.id,
        token=token,
        url=url,
        qr_svg=qr_svg_data_uri(url),
        expires_at=token_row.expires_at,
        allow_stop=token_row.allow_stop,
    )


@router.delete("/sessions/{session_id}/patient-view", response_model=PatientViewsRevoked)
def revoke_patient_views(
    session_id: IdPath, user: ClinicalUser, db: SessionDep, clock: ClockDep
) -> PatientViewsRevoked:
    """Close every patient screen of the session (their tokens stop working at once)."""
    row = get_session_or_404(db, session_id)
    count = revoke_session_tokens(
        db, row.id, now=clock(), reason=f"closed by {user.username}", actor=user
    )
    db.commit()
    return PatientViewsRevoked(session_id=row.id, revoked=count)


def _bearer(request: Request) -> str:
    scheme, _, value = request.headers.get("authorization", "").partition(" ")
    if scheme.lower() != "bearer" or not value.strip():
        raise Unauthorized("patient-screen token required: send 'Authorization: Bearer hlp_...'")
    return value.strip()


@router.post("/patient-view/stop", response_model=PatientStopPublic)
async def patient_stop(
    request: Request, db: SessionDep, hub: LinkHubDep, clock: ClockDep
) -> PatientStopPublic:
    """The patient asks to stop: a controlled stop of the token's session, audited."""
    token = _bearer(request)

    def prepare() -> tuple[int, User]:
        row = verify_token(db, token, now=clock())
        if not row.allow_stop:
            raise Forbidden("this patient screen was opened without a stop request")
        issuer = None if row.issued_by_id is None else db.get(User, row.issued_by_id)
        if issuer is None or not issuer.active:
            raise Conflict("the therapist who opened this screen can no longer stop the session")
        record_audit(
            db, actor=actor_of(row), action="patient_view.stop", object_type="session",
            object_id=row.session_id, detail={"token_id": row.id, "issued_by": issuer.username},
        )  # fmt: skip
        db.commit()
        return row.session_id, issuer

    session_id, issuer = await run_in_threadpool(prepare)
    answer = await stop_on_behalf(session_id=session_id, user=issuer, db=db, hub=hub, clock=clock)
    return PatientStopPublic(session_id=session_id, status=answer.session.status)


# --- the screen's live stream ---


class _Refused(Exception):  # noqa: N818 - reads as the condition
    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


def _check(websocket: WebSocket, token: str) -> PatientViewToken:
    factory: sessionmaker[Session] = websocket.app.state.session_factory
    with factory() as db:
        try:
            return verify_token(db, token, now=websocket.app.state.clock())
        except ApiError as exc:
            raise _Refused(exc.detail) from exc


def _hello(websocket: WebSocket, token: str) -> tuple[int, dict[str, Any]]:
    factory: sessionmaker[Session] = websocket.app.state.session_factory
    hub = get_hub(websocket)
    with factory() as db:
        try:
            token_row = verify_token(db, token, now=websocket.app.state.clock())
        except ApiError as exc:
            raise _Refused(exc.detail) from exc
        row = db.get(TrainingSession, token_row.session_id)
        assert row is not None  # verify_token read its status
        record_audit(
            db, actor=actor_of(token_row), action="patient_view.open", object_type="session",
            object_id=row.id, detail={"token_id": token_row.id},
        )  # fmt: skip
        db.commit()
        program = row.program or {}
        period = program.get("period_s", DEFAULT_PERIOD_S)
        period_s = float(period) if isinstance(period, int | float) and period > 0 else 0.002
        presence = None if row.robot_id is None else hub.presence(row.robot_id)
        return row.id, {
            "type": "hello",
            "session": {
                "id": row.id,
                "status": row.status,
                "mode": row.mode,
                "direction": row.direction,
                "params_current": row.params_current,
                "duration_target_s": row.duration_target_s,
                "cycle_target": row.cycle_target,
                "program": {k: program.get(k) for k in ("warmup_s", "cooldown_s")},
                "spasm_threshold_n": (program.get("safety") or {}).get("spasm_threshold_n"),
                "period_s": period_s,
                "last_tick": row.last_tick,
            },
            "robot": None
            if presence is None
            else {"type": "robot", "online": presence.online, "state": presence.state},
            "allow_stop": token_row.allow_stop,
            "expires_at": token_row.expires_at.isoformat(),
            "columns": list(SCREEN_COLUMNS),
            "every": live_every(period_s),
        }


def screen_message(text: str) -> str | None:
    """What of a session-channel message the screen gets: telemetry cut to
    :data:`SCREEN_COLUMNS`, a robot's presence cut to online and state, status and session
    changes as they are; nothing else (events, parameter changes), None for those."""
    message = json.loads(text)
    kind = message.get("type")
    if kind not in FORWARDED:
        return None
    if kind == "telemetry":
        columns = message.get("columns", {})
        message["columns"] = {name: columns.get(name, []) for name in SCREEN_COLUMNS}
        return encode_live(message)
    if kind == "robot":
        return encode_live(
            {"type": "robot", "online": message.get("online"), "state": message.get("state")}
        )
    return text


async def _refuse(websocket: WebSocket, reason: str) -> None:
    logger.info("patient screen refused: %s", reason)
    await websocket.close(code=CLOSE_POLICY, reason=reason[:120])


@router.websocket("/patient-view/live")
async def patient_live(websocket: WebSocket) -> None:
    """One session's live figures for its patient screen (see the module text)."""
    offered: list[str] = list(websocket.scope.get("subprotocols") or [])
    token = next((p for p in offered if p.startswith("hlp_")), None)
    await websocket.accept(subprotocol=SUBPROTOCOL if SUBPROTOCOL in offered else None)
    if token is None:
        await _refuse(
            websocket, f"patient-screen token required: subprotocols {SUBPROTOCOL}, hlp_..."
        )
        return
    hub = get_hub(websocket)
    try:
        first = await run_in_threadpool(_check, websocket, token)
    except _Refused as exc:
        await _refuse(websocket, exc.reason)
        return
    channel = session_channel(first.session_id)
    queue = hub.live.subscribe(channel)  # before the snapshot: nothing in between is missed
    tasks: list[asyncio.Task[Any]] = []
    try:
        try:
            _sid, hello = await run_in_threadpool(_hello, websocket, token)
        except _Refused as exc:
            await _refuse(websocket, exc.reason)
            return
        await websocket.send_text(encode_live(hello))

        async def pump() -> None:
            while True:
                text = await queue.get()
                missed = queue.take_dropped()
                if missed:
                    await websocket.send_text(encode_live({"type": "dropped", "messages": missed}))
                out = screen_message(text)
                if out is not None:
                    await websocket.send_text(out)

        async def listen() -> None:
            while True:
                message = await websocket.receive()
                if message["type"] == "websocket.disconnect":
                    return
                if message.get("text") and '"ping"' in message["text"]:
                    await websocket.send_text(encode_live({"type": "pong"}))

        async def revalidate() -> str:
            while True:
                await asyncio.sleep(REVALIDATE_S)
                try:
                    await run_in_threadpool(_check, websocket, token)
                except _Refused as exc:
                    return exc.reason

        tasks = [asyncio.create_task(pump()), asyncio.create_task(listen()),
                 asyncio.create_task(revalidate())]  # fmt: skip
        done, _pending = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        for task in done:
            if task is tasks[2] and not task.cancelled() and task.exception() is None:
                await _refuse(websocket, task.result())
            elif not task.cancelled() and task.exception() is not None:
                error = task.exception()
                if not isinstance(error, WebSocketDisconnect | RuntimeError | OSError):
                    logger.error("patient screen of %s failed", channel, exc_info=error)
    finally:
        for task in tasks:
            task.cancel()
        for task in tasks:
            with suppress(asyncio.CancelledError, Exception):
                await task
        hub.live.unsubscribe(channel, queue)
        if websocket.client_state == WebSocketState.CONNECTED:
            with suppress(Exception):
                await websocket.close()
