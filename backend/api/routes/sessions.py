"""Training sessions: plan, list (filtered, paginated), read, summary, status and robot changes.

Who may do what: every signed-in role reads sessions (they are pseudonymous: a subject code,
never an identity); admins and the subject's care team plan and change them, and any admin or
therapist may halt one (pause, complete, abort: stopping a robot never waits for a
permission). Each read and change is audited. Status changes follow
:data:`backend.schemas.sessions.SESSION_TRANSITIONS`; the robot reports its own through
``POST /robot/sessions/{id}/events`` (``backend.api.routes.events``), through the same
:func:`apply_status`.

A planned session is validated by the controller's own ``SessionSpec`` and, when its robot has
reported its device (geometry and hard limits, from the link's ``hello``), against those caps
and the robot's reach; when the robot's latest status says where the pedal stands, the
approach from there to the path's start is planned and checked too (``controller.approach``)
and stored with the plan (``program.approach``): a start the pedal cannot reach safely is
refused with 422 naming ``trajectory``.
"""

from __future__ import annotations

import datetime as dt
import logging
import math
from collections.abc import Callable
from functools import partial
from typing import TYPE_CHECKING, Annotated, Any

import sqlalchemy as sa
from fastapi import APIRouter, Depends, Query, status
from sqlalchemy.orm import Session
from starlette.requests import HTTPConnection

from backend.api.deps import (
    ClinicalUser,
    ClockDep,
    CurrentUser,
    IdPath,
    Pagination,
    QueryFlag,
    QueryTime,
    SessionDep,
    query_time_bound,
)
from backend.audit import Actor, record_audit
from backend.care_team import require_care_team, require_session_care_team
from backend.errors import Conflict, Forbidden, InvalidInput, NotFound
from backend.models import (
    Questionnaire,
    Robot,
    SessionMode,
    SessionStatus,
    Subject,
    TrainingSession,
)
from backend.patient_view import revoke_session_tokens
from backend.schemas.sessions import (
    ENDED_STATUSES,
    SESSION_TRANSITIONS,
    SessionCreate,
    SessionPublic,
    SessionsPublic,
    SessionSummaryPublic,
    SessionUpdate,
    TargetStatus,
    approach_json,
    program_json,
    session_spec,
    trajectory_json,
)
from backend.session_leg import plan_leg, replan_leg
from controller.device import DeviceConfig, DeviceError, parse_device
from controller.kinematics import Vec3
from controller.session import LegSpec, SessionLimitError, SessionSpec

if TYPE_CHECKING:
    from backend.link.hub import LinkHub

logger = logging.getLogger(__name__)

router = APIRouter(prefix="/sessions", tags=["sessions"])

#: Status changes that halt a session: any admin or therapist may make them.
_HALTING: tuple[TargetStatus, ...] = ("paused", "completed", "aborted", "fault")


# --- Shared by the session, event, telemetry, questionnaire and export routes ----------------


def get_session_or_404(db: Session, session_id: int) -> TrainingSession:
    """The session row, or :class:`NotFound` naming the id."""
    row = db.get(TrainingSession, session_id)
    if row is None:
        raise NotFound(f"no session with id {session_id}")
    return row


def get_robot_session(db: Session, robot: Robot, session_id: int) -> TrainingSession:
    """The session, if it is assigned to ``robot``; otherwise :class:`Forbidden`.

    A session that does not exist gets the same answer, so a robot token learns nothing about
    other robots' sessions.
    """
    row = db.get(TrainingSession, session_id)
    if row is None or row.robot_id != robot.id:
        raise Forbidden(f"session {session_id} is not assigned to robot {robot.name!r}")
    return row


def robot_device(robot: Robot) -> DeviceConfig | None:
    """The device the robot reported in its ``hello`` (None before it has).

    Raises:
        Conflict: the stored report does not parse (the robot must reconnect).
    """
    if robot.device is None:
        return None
    try:
        return parse_device(robot.device, source=f"robot {robot.name!r} device report", report=True)
    except DeviceError as exc:
        raise Conflict(f"robot {robot.name!r} reported an unusable device: {exc}") from exc


def pedal_now(hub: LinkHub, robot: Robot) -> Vec3 | None:
    """Where the robot's pedal stands by its latest status over the link, {O-XYZ} mm (None
    while it is offline or has sent no usable status)."""
    presence = hub.presence(robot.id)
    if presence is None or not presence.online or not presence.status:
        return None
    value = presence.status.get("pedal_mm")
    if not isinstance(value, list | tuple) or len(value) != 3:
        return None
    if not all(isinstance(c, int | float) and math.isfinite(c) for c in value):
        return None
    return (float(value[0]), float(value[1]), float(value[2]))


PedalReader = Callable[[Robot], "Vec3 | None"]
"""Where a robot's pedal stands now (``pedal_now`` on the application's hub)."""


def get_pedal_reader(connection: HTTPConnection) -> PedalReader:
    """The request's ``PedalReader``."""
    # backend.link.hub imports this module (apply_status): reach it when a request comes.
    from backend.link.hub import get_hub  # noqa: PLC0415

    return partial(pedal_now, get_hub(connection))


PedalDep = Annotated[PedalReader, Depends(get_pedal_reader)]


def check_against_robot(
    spec: SessionSpec,
    robot: Robot | None,
    pedal: Vec3 | None = None,
    *,
    now: dt.datetime | None = None,
) -> dict[str, Any] | None:
    """Validate a session spec against the robot's hard caps and reach, when it reported them,
    and (given where its ``pedal`` stands, {O-XYZ} mm) plan the approach from there.

    Returns the approach as ``program.approach`` stores it, or None when the robot has not
    reported its device or the pedal's position.

    Raises:
        InvalidInput: naming the session field beyond a cap, the unreachable trajectory, or the
            path's start that the pedal cannot reach safely (``trajectory``).
    """
    if robot is None:
        return None
    device = robot_device(robot)
    if device is None:
        return None
    try:
        spec.validate_for(device)
        plan = None if pedal is None else spec.plan_approach(device, pedal)
    except SessionLimitError as exc:
        raise InvalidInput(
            exc.field, f"{str(exc).removeprefix(exc.field + ': ')} (robot {robot.name!r})"
        ) from exc
    if plan is None:
        return None
    return approach_json(plan, now if now is not None else dt.datetime.now(dt.UTC))


def apply_status(
    db: Session,
    row: TrainingSession,
    new_status: TargetStatus,
    *,
    now: dt.datetime,
    actor: Actor,
    reason: str | None = None,
) -> bool:
    """Move a session to ``new_status`` (flushed, audited, not committed).

    Sets ``started_at`` on the first start and ``ended_at`` on an end. Returns False (nothing
    changed, nothing audited) when the session already has that status.

    Raises:
        Conflict: a transition the table does not allow, naming both states.
    """
    old: SessionStatus = row.status
    if old == new_status:
        return False
    if new_status not in SESSION_TRANSITIONS[old]:
        allowed = ", ".join(sorted(SESSION_TRANSITIONS[old])) or "none (it has ended)"
        raise Conflict(
            f"status: session {row.id} cannot go from {old} to {new_status}; allowed: {allowed}"
        )
    row.status = new_status
    if new_status == "running" and row.started_at is None:
        row.started_at = now
    if new_status in ENDED_STATUSES:
        row.ended_at = now
        # The patient's screen shows a live session only: its tokens end with it.
        revoke_session_tokens(db, row.id, now=now, reason=f"session {new_status}")
    record_audit(
        db,
        actor=actor,
        action="session.status",
        object_type="session",
        object_id=row.id,
        detail={"from": old, "to": new_status, "reason": reason},
    )
    logger.info("session %s: %s -> %s (%s)", row.id, old, new_status, reason or "no reason")
    return True


def session_public(db: Session, row: TrainingSession) -> SessionPublic:
    """The public view of one session (looks up the subject code and robot name)."""
    code = db.scalar(sa.select(Subject.code).where(Subject.id == row.subject_id))
    robot_name = (
        None
        if row.robot_id is None
        else db.scalar(sa.select(Robot.name).where(Robot.id == row.robot_id))
    )
    answered = db.scalar(sa.select(sa.func.count()).where(Questionnaire.session_id == row.id))
    return SessionPublic.build(
        row, subject_code=code or "", robot_name=robot_name, has_questionnaire=bool(answered)
    )


# --- Routes ------------------------------------------------------------------------------------


def planned_spec(body: SessionCreate, leg: LegSpec | None) -> SessionSpec:
    """The controller's spec of a plan with the patient's completed ``leg``, its path checked
    against the leg's range of motion here (with a robot, ``check_against_robot`` checks the
    approach too).

    Raises:
        InvalidInput: naming ``trajectory``, the joint, the angle and where on the path.
    """
    data = body.model_dump(exclude={"session_id", "subject_id", "robot_id", "synthetic", "leg"})
    spec = SessionSpec.model_validate({**data, "session_id": "plan", "leg": leg})
    try:
        spec.validate_rom()
    except SessionLimitError as exc:
        raise InvalidInput(exc.field, str(exc).removeprefix(exc.field + ": ")) from exc
    return spec


def with_subject_spasm_response(body: SessionCreate, subject: Subject) -> SessionCreate:
    """The plan with the subject's spasm response, unless its ``safety`` names one itself."""
    if "spasm_response" in body.safety.model_fields_set:
        return body
    safety = body.safety.model_copy(update={"spasm_response": subject.spasm_response})
    return body.model_copy(update={"safety": safety})


def _assignable_robot(db: Session, robot_id: int | None) -> Robot | None:
    if robot_id is None:
        return None
    robot = db.get(Robot, robot_id)
    if robot is None:
        raise NotFound(f"robot_id: no robot with id {robot_id}")
    return robot


@router.post("", response_model=SessionPublic, status_code=status.HTTP_201_CREATED)
def create_session(
    body: SessionCreate, user: ClinicalUser, db: SessionDep, pedal_of: PedalDep, clock: ClockDep
) -> SessionPublic:
    """Plan a session for a subject (admin, therapist). 422 names the field at fault,
    including values beyond the robot's reported hard caps and a path's start that the pedal
    cannot reach safely from where the robot's latest status says it stands."""
    subject = db.get(Subject, body.subject_id)
    if subject is None:
        raise NotFound(f"subject_id: no subject with id {body.subject_id}")
    require_care_team(db, user=user, subject=subject, action="session.create",
                      doing="plan a session for")  # fmt: skip
    if subject.erased_at is not None:
        raise Conflict(f"subject_id: subject {subject.code} has been erased")
    body = with_subject_spasm_response(body, subject)
    robot = _assignable_robot(db, body.robot_id)
    device = None if robot is None else robot_device(robot)
    leg = plan_leg(subject, body.leg, device)
    spec = planned_spec(body, leg)
    pedal = None if robot is None else pedal_of(robot)
    approach = check_against_robot(spec, robot, pedal, now=clock())
    params = body.params.model_dump(mode="json")
    row = TrainingSession(
        subject_id=subject.id,
        robot_id=None if robot is None else robot.id,
        therapist_id=user.id,
        mode=body.mode,
        trajectory=trajectory_json(body.trajectory),
        direction=body.direction if body.mode == "motomed" else None,
        program=program_json(
            body.program, body.safety, body.period_s, approach, leg, segments=body.segments
        ),
        params_at_start=params,
        params_current=dict(params),
        duration_target_s=body.total_duration_s(),
        cycle_target=body.cycle_target,
        status="planned",
        synthetic=body.synthetic,
    )
    db.add(row)
    db.flush()
    record_audit(
        db,
        actor=user,
        action="session.create",
        object_type="session",
        object_id=row.id,
        detail={"subject_id": subject.id, "robot_id": row.robot_id, "mode": row.mode},
    )
    db.commit()
    return session_public(db, row)


@router.get("", response_model=SessionsPublic)
def list_sessions(
    *,
    user: CurrentUser,
    db: SessionDep,
    page: Pagination,
    subject_id: Annotated[int | None, Query(ge=1, le=2**31 - 1)] = None,
    robot_id: Annotated[int | None, Query(ge=1, le=2**31 - 1)] = None,
    mode: SessionMode | None = None,
    status_: Annotated[SessionStatus | None, Query(alias="status")] = None,
    synthetic: QueryFlag | None = None,
    date_from: Annotated[
        QueryTime | None,
        Query(
            alias="from",
            description="sessions started (or planned) at or after; a date "
            "means its start, a time without zone is UTC",
        ),
    ] = None,
    date_to: Annotated[
        QueryTime | None,
        Query(
            alias="to",
            description="sessions started (or planned) before; a date includes that whole day",
        ),
    ] = None,
) -> SessionsPublic:
    """Sessions, newest first, filtered by subject, robot, mode, status, synthetic flag and date
    (``started_at``, or ``created_at`` while planned); ``count`` is the total before paging."""
    when = sa.func.coalesce(TrainingSession.started_at, TrainingSession.created_at)
    conditions: list[sa.ColumnElement[bool]] = []
    if subject_id is not None:
        conditions.append(TrainingSession.subject_id == subject_id)
    if robot_id is not None:
        conditions.append(TrainingSession.robot_id == robot_id)
    if mode is not None:
        conditions.append(TrainingSession.mode == mode)
    if status_ is not None:
        conditions.append(TrainingSession.status == status_)
    if synthetic is not None:
        conditions.append(TrainingSession.synthetic == synthetic)
    start = None if date_from is None else query_time_bound(date_from, end=False)
    stop = None if date_to is None else query_time_bound(date_to, end=True)
    if start is not None and stop is not None and stop <= start:
        raise InvalidInput("to", "must be after from")
    if start is not None:
        conditions.append(when >= start)
    if stop is not None:
        conditions.append(when < stop)
    count = db.scalar(sa.select(sa.func.count()).select_from(TrainingSession).where(*conditions))
    answered = (
        sa.select(Questionnaire.id).where(Questionnaire.session_id == TrainingSession.id).exists()
    )
    # The page's ids first: sorting narrow rows, then loading only the page's wide ones
    # (JSON plans), is several times faster than sorting whole rows (SQLite sorts what it
    # carries).
    page_ids = (
        sa.select(TrainingSession.id)
        .where(*conditions)
        .order_by(when.desc(), TrainingSession.id.desc())
        .limit(page.limit)
        .offset(page.offset)
        .subquery()
    )
    rows = db.execute(
        sa.select(TrainingSession, Subject.code, Robot.name, answered)
        .join(page_ids, page_ids.c.id == TrainingSession.id)
        .join(Subject, Subject.id == TrainingSession.subject_id)
        .outerjoin(Robot, Robot.id == TrainingSession.robot_id)
        .order_by(when.desc(), TrainingSession.id.desc())
    ).all()
    items = [
        SessionPublic.build(row, subject_code=code, robot_name=name, has_questionnaire=has_q)
        for row, code, name, has_q in rows
    ]
    record_audit(
        db,
        actor=user,
        action="session.list",
        object_type="session",
        object_id=None,
        detail={
            "filters": {
                "subject_id": subject_id, "robot_id": robot_id, "mode": mode, "status": status_,
                "synthetic": synthetic,
                "from": None if start is None else start.isoformat(),
                "to": None if stop is None else stop.isoformat(),
            },
            "returned": len(items),
        },
    )  # fmt: skip
    db.commit()
    return SessionsPublic(items=items, count=count or 0)


@router.get("/{session_id}", response_model=SessionPublic)
def read_session(session_id: IdPath, user: CurrentUser, db: SessionDep) -> SessionPublic:
    """One session's plan, status and telemetry bookkeeping."""
    row = get_session_or_404(db, session_id)
    record_audit(db, actor=user, action="session.read", object_type="session", object_id=row.id)
    db.commit()
    return session_public(db, row)


@router.get("/{session_id}/summary", response_model=SessionSummaryPublic)
def read_summary(session_id: IdPath, user: CurrentUser, db: SessionDep) -> SessionSummaryPublic:
    """The controller's end-of-session summary (None until it arrived) and the telemetry's
    completeness and checksum."""
    row = get_session_or_404(db, session_id)
    record_audit(
        db, actor=user, action="session.summary.read", object_type="session", object_id=row.id
    )
    db.commit()
    return SessionSummaryPublic(
        session_id=row.id,
        status=row.status,
        summary=row.summary,
        n_samples=row.n_samples,
        first_tick=row.first_tick,
        last_tick=row.last_tick,
        checksum=row.checksum,
        telemetry_complete=row.telemetry_complete,
    )


def _reassign_robot(
    db: Session,
    row: TrainingSession,
    robot_id: int | None,
    pedal_of: PedalReader,
    now: dt.datetime,
) -> dict[str, Any]:
    if row.status != "planned":
        raise Conflict(
            f"robot_id: session {row.id} is {row.status}; only a planned session can change robot"
        )
    robot = _assignable_robot(db, robot_id)
    approach = None
    program = dict(row.program)
    if robot is not None:
        subject = db.get(Subject, row.subject_id)
        if subject is None:  # pragma: no cover - a foreign key keeps it
            raise NotFound(f"no subject with id {row.subject_id}")
        # A hip placed by the previous robot's seat is placed again on this one's.
        leg = replan_leg(subject, program.get("leg"), robot_device(robot))
        spec = session_spec(row).model_copy(update={"leg": leg})
        try:
            spec.validate_rom()
        except SessionLimitError as exc:
            raise InvalidInput(exc.field, str(exc).removeprefix(exc.field + ": ")) from exc
        approach = check_against_robot(spec, robot, pedal_of(robot), now=now)
        program.pop("leg", None)
        if leg is not None:
            program["leg"] = leg.model_dump(mode="json")
    # The approach planned for the previous robot's pedal does not apply to the new one.
    program.pop("approach", None)
    row.program = program if approach is None else {**program, "approach": approach}
    before = row.robot_id
    row.robot_id = None if robot is None else robot.id
    return {"robot_id": {"from": before, "to": row.robot_id}}


@router.patch("/{session_id}", response_model=SessionPublic)
def update_session(
    session_id: IdPath,
    body: SessionUpdate,
    user: ClinicalUser,
    db: SessionDep,
    *,
    clock: ClockDep,
    pedal_of: PedalDep,
) -> SessionPublic:
    """Change a session's status (planned → running/aborted; running → paused/completed/
    aborted/fault; paused → running/completed/aborted/fault) or its robot while planned.
    409 names a transition that is not allowed."""
    row = get_session_or_404(db, session_id)
    if "robot_id" in body.model_fields_set or body.status not in (None, *_HALTING):
        require_session_care_team(db, user=user, session=row, action="session.update",
                                  doing="run or re-plan sessions of")  # fmt: skip
    if "robot_id" in body.model_fields_set:
        detail = _reassign_robot(db, row, body.robot_id, pedal_of, clock())
        record_audit(
            db,
            actor=user,
            action="session.update",
            object_type="session",
            object_id=row.id,
            detail=detail,
        )
    if body.status is not None:
        apply_status(db, row, body.status, now=clock(), actor=user, reason=body.reason)
    db.commit()
    return session_public(db, row)
