"""Session commands relayed to the robot's controller, and the robots' link status.

``POST /sessions/{id}/start|pause|resume|stop|reverse|estop|reset`` send the command over the
robot's link (``backend.link.hub``) and answer once the controller confirms it — it reports the
state asked for (``start`` → running for this session, ``pause`` → paused, ``resume`` →
running, ``stop`` → stopped, ``estop`` → estop, ``reset`` → idle or ready; ``reverse``: the
change of direction carrying its request id) — with the session as stored then. The session's
status follows the controller's own events (``backend.link.endpoint``); a confirmed command
also settles it here in case the event is still on its way: start → running, pause → paused,
resume → running, stop → completed, estop → aborted (a session that never started keeps its
status; a reversal changes none).

Refusals, each with a ``detail`` naming the reason:
- **409** the session's status forbids the command, it has no robot, the robot is offline, busy
  with another session or latched in fault/estop (start), has nothing to reset, or the
  controller refused the command (its reason is quoted);
- **504** the controller did not confirm within ``settings.link_command_timeout_s``.

Who: admins and therapists for every command; an emergency stop is accepted from any signed-in
user (stopping the robot is never withheld for a role). Every command, confirmed or not, is
audited (``session.<command>`` / ``robot.<command>``, with the outcome).

``POST /robots/{id}/estop|reset`` do the same for a robot, whatever its session;
``GET /robots/{id}/link`` and ``GET /link/robots`` report the robots' presence (online, state,
last status, whether a 3-D view is available).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any, Final, Literal

import sqlalchemy as sa
from fastapi import APIRouter
from pydantic import BaseModel, ValidationError
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from backend.api.deps import ClinicalUser, ClockDep, CurrentUser, IdPath, SessionDep
from backend.api.routes.sessions import (
    apply_status,
    check_against_robot,
    get_session_or_404,
    pedal_now,
    session_public,
)
from backend.audit import record_audit, record_denied
from backend.care_team import check_care_team
from backend.errors import ApiError, Conflict, NotFound
from backend.link.hub import (
    CommandResult,
    Expectation,
    LinkHub,
    LinkHubDep,
    RobotOffline,
    RobotPresence,
    new_request_id,
    relay_set_params,
)
from backend.models import (
    ParameterChange,
    ParameterSource,
    Robot,
    Subject,
    TrainingSession,
    User,
)
from backend.schemas.common import ResponseModel
from backend.schemas.sessions import (
    ENDED_STATUSES,
    ParameterChangePublic,
    SessionPublic,
    TargetStatus,
    session_spec,
)
from controller.fpvc import FPVCParams
from controller.link.messages import EStop, Pause, Reset, Resume, Reverse, Start, Stop

logger = logging.getLogger(__name__)

router = APIRouter(tags=["session control"])

SessionCommand = Literal["start", "pause", "resume", "stop", "reverse", "estop", "reset"]
RobotCommand = Literal["estop", "reset"]

LATCHED_STATES: Final = frozenset({"fault", "estop"})
BUSY_STATES: Final = frozenset({"running", "paused"})
RESETTABLE_STATES: Final = frozenset({"fault", "estop", "stopped"})
_LIVE: Final = frozenset({"running", "paused"})

#: The status a session may have for each command (None: any).
_REQUIRED: Final[dict[SessionCommand, frozenset[str] | None]] = {
    "start": frozenset({"planned"}),
    "pause": frozenset({"running"}),
    "resume": frozenset({"paused"}),
    "stop": _LIVE,
    "reverse": frozenset({"running"}),
    "estop": None,
    "reset": None,
}
#: What the controller must report to confirm each command.
_CONFIRMS: Final[dict[SessionCommand, frozenset[str]]] = {
    "start": frozenset({"running"}),
    "pause": frozenset({"paused"}),
    "resume": frozenset({"running"}),
    "stop": frozenset({"stopped"}),
    "reverse": frozenset(),  # confirmed by the direction event carrying its request id
    "estop": frozenset({"estop"}),
    "reset": frozenset({"idle", "ready"}),
}
#: How a confirmed command settles the session's status (from the statuses listed).
_SETTLES: Final[dict[SessionCommand, tuple[frozenset[str], TargetStatus] | None]] = {
    "start": (frozenset({"planned"}), "running"),
    "pause": (frozenset({"running"}), "paused"),
    "resume": (frozenset({"paused"}), "running"),
    "stop": (_LIVE, "completed"),
    "reverse": None,
    "estop": (_LIVE, "aborted"),
    "reset": None,
}


class SessionCommandPublic(ResponseModel):
    """A confirmed command: what the controller reported, and the session as stored now."""

    command: SessionCommand
    request_id: str
    robot_id: int
    robot_state: str | None
    session: SessionPublic


class RobotCommandPublic(ResponseModel):
    command: RobotCommand
    request_id: str
    robot_id: int
    robot_state: str | None
    sessions: list[int]


class RobotLinkPublic(ResponseModel):
    """A robot's link as the backend sees it now."""

    robot_id: int
    name: str
    online: bool
    state: str | None = None
    session_id: str | None = None
    software_version: str | None = None
    connected_at: str | None = None
    view_available: bool = False
    status: dict[str, Any] | None = None


class RobotLinksPublic(ResponseModel):
    items: list[RobotLinkPublic]
    count: int


def _link_public(robot_id: int, name: str, presence: RobotPresence | None) -> RobotLinkPublic:
    if presence is None or not presence.online:
        return RobotLinkPublic(robot_id=robot_id, name=name, online=False)
    return RobotLinkPublic(
        robot_id=robot_id,
        name=name,
        online=True,
        state=presence.state,
        session_id=presence.session_id,
        software_version=presence.software_version,
        connected_at=presence.connected_at,
        view_available=presence.view_port is not None,
        status=presence.status,
    )


@dataclass(frozen=True, slots=True)
class _Plan:
    robot_id: int
    robot_label: str
    message: BaseModel
    expect: Expectation


def _online_presence(hub: LinkHub, robot: Robot) -> RobotPresence:
    presence = hub.presence(robot.id)
    if presence is None or not presence.online:
        raise RobotOffline(f"robot {robot.name!r} is offline: it has no link to the backend")
    return presence


def _plan_session_command(
    db: Session, hub: LinkHub, command: SessionCommand, session_id: int, user: User
) -> _Plan:
    row = get_session_or_404(db, session_id)
    if command in ("start", "resume", "reverse"):
        # Each sets the patient's leg moving in a way the therapy plan chose; pausing,
        # stopping and the e-stop are open to any clinician (they only ever bring it to rest).
        # A refusal is audited by the caller, like every other refusal here.
        subject = db.get(Subject, row.subject_id)
        assert subject is not None
        check_care_team(db, user=user, subject=subject, doing=f"{command} sessions of")
    required = _REQUIRED[command]
    if required is not None and row.status not in required:
        raise Conflict(
            f"session {row.id} is {row.status}: {command} needs a session that is "
            f"{' or '.join(sorted(required))}"
        )
    if row.robot_id is None:
        raise Conflict(
            f"session {row.id} has no robot: assign one (PATCH /api/v1/sessions/{row.id} "
            "with robot_id) before running it"
        )
    robot = db.get(Robot, row.robot_id)
    if robot is None:
        raise Conflict(f"session {row.id}: its robot no longer exists")
    presence = _online_presence(hub, robot)
    request_id = new_request_id()
    label = f"robot {robot.name!r}"
    sid = str(row.id)
    message: BaseModel
    if command == "start":
        if presence.state in BUSY_STATES:
            raise Conflict(
                f"{label} is {presence.state} with session {presence.session_id}: stop it first"
            )
        if presence.state in LATCHED_STATES:
            raise Conflict(f"{label} is in {presence.state}: reset it before starting a session")
        try:
            spec = session_spec(row)
        except ValidationError as exc:
            raise Conflict(f"session {row.id}'s stored plan no longer validates: {exc}") from exc
        check_against_robot(spec, robot, pedal_now(hub, robot))  # the approach from there
        message = Start(request_id=request_id, spec=spec)
        return _Plan(robot.id, label, message, Expectation(_CONFIRMS[command], session_id=sid))
    if command == "reverse":
        if row.mode != "motomed":
            raise Conflict(
                f"session {row.id} is {row.mode}: only a MOTomed session changes direction "
                "(the patient's push sets a CPM session's heading)"
            )
        message = Reverse(request_id=request_id, session_id=sid, by=user.username)
        return _Plan(robot.id, label, message, Expectation(direction=True))
    if command == "reset":
        if presence.state not in RESETTABLE_STATES:
            raise Conflict(f"{label} is {presence.state}: there is nothing to reset")
        message = Reset(request_id=request_id, session_id=sid, by=user.username)
    else:
        kinds: dict[str, type[Pause | Resume | Stop | EStop]] = {
            "pause": Pause, "resume": Resume, "stop": Stop, "estop": EStop,
        }  # fmt: skip
        message = kinds[command](request_id=request_id, session_id=sid, by=user.username)
    return _Plan(robot.id, label, message, Expectation(_CONFIRMS[command]))


def _settle_session(
    db: Session,
    hub: LinkHub,
    *,
    command: SessionCommand,
    session_id: int,
    user: User,
    plan: _Plan,
    result: CommandResult,
    now: Any,
) -> SessionPublic:
    """Audit the outcome; on success settle the session's status. Raises the outcome's error."""
    db.rollback()  # a fresh transaction sees what the link stored meanwhile
    row = get_session_or_404(db, session_id)
    detail = {
        "request_id": result.request_id,
        "robot_id": plan.robot_id,
        "outcome": result.outcome,
        "reason": result.reason,
        "state": result.state,
    }
    outcome: Literal["ok", "denied", "error"] = {"done": "ok", "refused": "denied"}.get(
        result.outcome, "error"
    )  # type: ignore[assignment]
    settled: TargetStatus | None = None
    settles = _SETTLES[command]
    if result.outcome == "done" and settles is not None and row.status in settles[0]:
        settled = settles[1]
        apply_status(db, row, settled, now=now, actor=user,
                     reason=f"{command} confirmed by the robot")  # fmt: skip
    record_audit(db, actor=user, action=f"session.{command}", object_type="session",
                 object_id=row.id, outcome=outcome, detail=detail)  # fmt: skip
    db.commit()
    if settled is not None:
        hub.publish_session_status(row.id, settled, reason=f"{command} by {user.username}")
    result.raise_for_outcome(plan.robot_label)
    return session_public(db, row)


async def _session_command(
    command: SessionCommand,
    *,
    session_id: int,
    user: User,
    db: Session,
    hub: LinkHub,
    clock: ClockDep,
) -> SessionCommandPublic:
    try:
        plan = await run_in_threadpool(_plan_session_command, db, hub, command, session_id, user)
    except ApiError as exc:
        reason = exc.detail
        await run_in_threadpool(
            lambda: record_denied(db, actor=user, action=f"session.{command}",
                                  object_type="session", object_id=session_id,
                                  detail={"reason": reason})
        )  # fmt: skip
        raise
    await run_in_threadpool(db.rollback)
    result = await hub.command(plan.robot_id, plan.message, plan.expect,
                               robot_label=plan.robot_label)  # fmt: skip
    logger.info("session %s: %s -> %s (%s)", session_id, command, result.outcome,
                result.reason or result.state)  # fmt: skip
    session = await run_in_threadpool(
        lambda: _settle_session(db, hub, command=command, session_id=session_id, user=user,
                                plan=plan, result=result, now=clock())
    )  # fmt: skip
    return SessionCommandPublic(
        command=command,
        request_id=result.request_id,
        robot_id=plan.robot_id,
        robot_state=result.state,
        session=session,
    )


@router.post("/sessions/{session_id}/start", response_model=SessionCommandPublic)
async def start_session(
    session_id: IdPath, user: ClinicalUser, db: SessionDep, hub: LinkHubDep, clock: ClockDep
) -> SessionCommandPublic:
    """Start a planned session on its robot (the plan is checked against the robot's caps)."""
    return await _session_command(
        "start", session_id=session_id, user=user, db=db, hub=hub, clock=clock
    )


@router.post("/sessions/{session_id}/pause", response_model=SessionCommandPublic)
async def pause_session(
    session_id: IdPath, user: ClinicalUser, db: SessionDep, hub: LinkHubDep, clock: ClockDep
) -> SessionCommandPublic:
    """Pause a running session (the robot ramps to rest and holds)."""
    return await _session_command(
        "pause", session_id=session_id, user=user, db=db, hub=hub, clock=clock
    )


@router.post("/sessions/{session_id}/resume", response_model=SessionCommandPublic)
async def resume_session(
    session_id: IdPath, user: ClinicalUser, db: SessionDep, hub: LinkHubDep, clock: ClockDep
) -> SessionCommandPublic:
    """Resume a paused session."""
    return await _session_command(
        "resume", session_id=session_id, user=user, db=db, hub=hub, clock=clock
    )


@router.post("/sessions/{session_id}/stop", response_model=SessionCommandPublic)
async def stop_session(
    session_id: IdPath, user: ClinicalUser, db: SessionDep, hub: LinkHubDep, clock: ClockDep
) -> SessionCommandPublic:
    """End a running or paused session with a controlled stop (status completed)."""
    return await _session_command(
        "stop", session_id=session_id, user=user, db=db, hub=hub, clock=clock
    )


@router.post("/sessions/{session_id}/reverse", response_model=SessionCommandPublic)
async def reverse_session(
    session_id: IdPath, user: ClinicalUser, db: SessionDep, hub: LinkHubDep, clock: ClockDep
) -> SessionCommandPublic:
    """Reverse a running MOTomed session's direction: the robot brings the pedal to rest, turns
    the direction and goes on in the same segment; answered once the controller reports the
    new direction. 409 for a CPM session, a session that is not running, or during the
    approach to the path's start (the controller's reason). Only the subject's care team
    may reverse, as only it may start or resume."""
    return await _session_command(
        "reverse", session_id=session_id, user=user, db=db, hub=hub, clock=clock
    )


@router.post("/sessions/{session_id}/estop", response_model=SessionCommandPublic)
async def estop_session(
    session_id: IdPath, user: CurrentUser, db: SessionDep, hub: LinkHubDep, clock: ClockDep
) -> SessionCommandPublic:
    """Emergency stop of the session's robot (any signed-in user); a live session is aborted.
    The robot stays latched until a reset."""
    return await _session_command(
        "estop", session_id=session_id, user=user, db=db, hub=hub, clock=clock
    )


@router.post("/sessions/{session_id}/reset", response_model=SessionCommandPublic)
async def reset_session(
    session_id: IdPath, user: ClinicalUser, db: SessionDep, hub: LinkHubDep, clock: ClockDep
) -> SessionCommandPublic:
    """Clear the latched fault or emergency stop of the session's robot (never moves it)."""
    return await _session_command(
        "reset", session_id=session_id, user=user, db=db, hub=hub, clock=clock
    )


def _plan_robot_command(
    db: Session, hub: LinkHub, command: RobotCommand, robot_id: int, user: User
) -> tuple[_Plan, list[int]]:
    robot = db.get(Robot, robot_id)
    if robot is None:
        raise NotFound(f"no robot {robot_id}")
    presence = _online_presence(hub, robot)
    label = f"robot {robot.name!r}"
    live = list(
        db.scalars(
            sa.select(TrainingSession.id).where(
                TrainingSession.robot_id == robot.id, TrainingSession.status.in_(_LIVE)
            )
        )
    )
    request_id = new_request_id()
    message: BaseModel
    if command == "estop":
        message = EStop(request_id=request_id, by=user.username)
    else:
        if presence.state not in RESETTABLE_STATES:
            raise Conflict(f"{label} is {presence.state}: there is nothing to reset")
        message = Reset(request_id=request_id, by=user.username)
    return _Plan(robot.id, label, message, Expectation(_CONFIRMS[command])), live


def _settle_robot(
    db: Session,
    hub: LinkHub,
    *,
    command: RobotCommand,
    user: User,
    plan: _Plan,
    live: list[int],
    result: CommandResult,
    now: Any,
) -> None:
    db.rollback()
    outcome: Literal["ok", "denied", "error"] = {"done": "ok", "refused": "denied"}.get(
        result.outcome, "error"
    )  # type: ignore[assignment]
    aborted = []
    if command == "estop" and result.outcome == "done":
        for session_id in live:
            row = db.get(TrainingSession, session_id)
            if row is not None and row.status not in ENDED_STATUSES:
                apply_status(db, row, "aborted", now=now, actor=user,
                             reason="emergency stop of the robot")  # fmt: skip
                aborted.append(row.id)
    record_audit(db, actor=user, action=f"robot.{command}", object_type="robot",
                 object_id=plan.robot_id, outcome=outcome,
                 detail={"request_id": result.request_id, "outcome": result.outcome,
                         "reason": result.reason, "sessions": live})  # fmt: skip
    db.commit()
    for session_id in aborted:
        hub.publish_session_status(session_id, "aborted", reason=f"estop by {user.username}")
    result.raise_for_outcome(plan.robot_label)


async def _robot_command(
    command: RobotCommand, *, robot_id: int, user: User, db: Session, hub: LinkHub, clock: ClockDep
) -> RobotCommandPublic:
    try:
        plan, live = await run_in_threadpool(_plan_robot_command, db, hub, command, robot_id, user)
    except ApiError as exc:
        reason = exc.detail
        await run_in_threadpool(
            lambda: record_denied(db, actor=user, action=f"robot.{command}",
                                  object_type="robot", object_id=robot_id,
                                  detail={"reason": reason})
        )  # fmt: skip
        raise
    await run_in_threadpool(db.rollback)
    result = await hub.command(plan.robot_id, plan.message, plan.expect,
                               robot_label=plan.robot_label)  # fmt: skip
    await run_in_threadpool(
        lambda: _settle_robot(db, hub, command=command, user=user, plan=plan, live=live,
                              result=result, now=clock())
    )  # fmt: skip
    return RobotCommandPublic(
        command=command,
        request_id=result.request_id,
        robot_id=plan.robot_id,
        robot_state=result.state,
        sessions=live,
    )


@router.post("/robots/{robot_id}/estop", response_model=RobotCommandPublic)
async def estop_robot(
    robot_id: IdPath, user: CurrentUser, db: SessionDep, hub: LinkHubDep, clock: ClockDep
) -> RobotCommandPublic:
    """Emergency stop of a robot (any signed-in user); its live sessions are aborted."""
    return await _robot_command("estop", robot_id=robot_id, user=user, db=db, hub=hub, clock=clock)


@router.post("/robots/{robot_id}/reset", response_model=RobotCommandPublic)
async def reset_robot(
    robot_id: IdPath, user: ClinicalUser, db: SessionDep, hub: LinkHubDep, clock: ClockDep
) -> RobotCommandPublic:
    """Clear a robot's latched fault or emergency stop (admin, therapist; never moves it)."""
    return await _robot_command("reset", robot_id=robot_id, user=user, db=db, hub=hub, clock=clock)


@router.get("/robots/{robot_id}/link", response_model=RobotLinkPublic)
def robot_link_status(
    robot_id: IdPath, user: CurrentUser, db: SessionDep, hub: LinkHubDep
) -> RobotLinkPublic:
    """Whether the robot is online, its state and last status, and whether it has a view."""
    robot = db.get(Robot, robot_id)
    if robot is None:
        raise NotFound(f"no robot {robot_id}")
    return _link_public(robot.id, robot.name, hub.presence(robot.id))


@router.get("/link/robots", response_model=RobotLinksPublic)
def robot_links(user: CurrentUser, db: SessionDep, hub: LinkHubDep) -> RobotLinksPublic:
    """Every registered robot's link status, by name."""
    rows = db.execute(sa.select(Robot.id, Robot.name).order_by(Robot.name)).all()
    items = [_link_public(row.id, row.name, hub.presence(row.id)) for row in rows]
    return RobotLinksPublic(items=items, count=len(items))


def relay_parameter_change(
    db: Session,
    hub: LinkHub,
    *,
    row: TrainingSession,
    robot: Robot,
    params: FPVCParams,
    source: ParameterSource,
    user: User,
) -> ParameterChangePublic:
    """A live parameter change of a running or paused session: relayed to its controller as
    ``set_params``, applied at a tick boundary, and stored by the link as the controller reports
    it (exact tick, before/after, source, who). For the synchronous parameter route (call it
    from its worker thread); audited as ``session.parameters``.

    Raises:
        RobotOffline, CommandRefused (409), CommandTimeout (504): the change did not reach the
            loop; nothing is stored.
    """
    before = dict(row.params_current)
    session_id, robot_id, label = row.id, robot.id, f"robot {robot.name!r}"
    relayed: Literal["web", "api"] = "api" if source == "api" else "web"
    db.rollback()  # no transaction stays open while the robot answers
    change_id = relay_set_params(
        hub, robot_id=robot_id, robot_label=label, session_id=session_id, params=params,
        source=relayed, changed_by=user.username,
    )  # fmt: skip
    change = db.get(ParameterChange, change_id)
    if change is None:
        raise NotFound(f"parameter change {change_id} of session {session_id} is not stored")
    after = change.after
    record_audit(
        db, actor=user, action="session.parameters", object_type="session",
        object_id=session_id,
        detail={"change_id": change.id, "source": source, "relayed_to": robot_id,
                "fields": sorted(key for key in after if before.get(key) != after[key])},
    )  # fmt: skip
    db.commit()
    return ParameterChangePublic.model_validate(change)


async def stop_on_behalf(
    *, session_id: int, user: User, db: Session, hub: LinkHub, clock: ClockDep
) -> SessionCommandPublic:
    """A controlled stop asked for by someone acting under ``user``'s authority (the patient's
    screen, ``backend.api.routes.patient_view``): the same command, checks and audit as
    ``POST /sessions/{id}/stop`` by ``user``."""
    return await _session_command(
        "stop", session_id=session_id, user=user, db=db, hub=hub, clock=clock
    )
