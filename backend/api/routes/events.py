"""Session events: live parameter changes, parameter-change and safety-event lists, and the
robot's event reports.

- ``POST /sessions/{id}/parameters`` (admin, therapist): a live FPVC parameter change, validated
  by ``FPVCParams`` and against the robot's hard caps, stored with before/after and who made it.
  Relaying it to the controller is the live-session layer's job; the controller's report of
  applying it comes back as a ``parameters`` event (source ``controller``).
- ``POST /robot/sessions/{id}/events`` (the session's robot): state changes, applied parameter
  changes and safety triggers, in batches; a resent batch stores nothing twice.

The tick and time of a change made through the API are the session's latest stored telemetry
tick and the wall-clock time since the session started (0 before it started): the backend does
not know the controller's tick at that moment; the controller's own event gives the exact one.
"""

from __future__ import annotations

import logging
from typing import Any

import sqlalchemy as sa
from fastapi import APIRouter, status
from fastapi.exceptions import RequestValidationError
from pydantic import ValidationError
from sqlalchemy.orm import Session

from backend.api.deps import (
    ClinicalUser,
    ClockDep,
    CurrentPrincipal,
    CurrentRobot,
    CurrentUser,
    IdPath,
    Pagination,
    SessionDep,
)
from backend.api.routes.session_control import relay_parameter_change
from backend.api.routes.sessions import (
    apply_status,
    check_against_robot,
    get_robot_session,
    get_session_or_404,
)
from backend.audit import record_audit
from backend.care_team import require_session_care_team
from backend.errors import Conflict
from backend.link.hub import LinkHubDep
from backend.models import ParameterChange, ParameterSource, Robot, SafetyEvent, TrainingSession
from backend.program_events import session_program_events, store_program_row
from backend.schemas.common import model_json_type_problems
from backend.schemas.events import (
    DirectionEventIn,
    ParametersAppliedIn,
    ProgramEventsPublic,
    RobotEventsIn,
    RobotEventsResult,
    SafetyEventIn,
    SafetyEventPublic,
    SafetyEventsPublic,
    SegmentEventIn,
    StateEventIn,
)
from backend.schemas.sessions import (
    ENDED_STATUSES,
    LIVE_STATUSES,
    ParameterChangeIn,
    ParameterChangePublic,
    ParameterChangesPublic,
    session_spec,
)
from controller.fpvc import PRESETS, FPVCParams

logger = logging.getLogger(__name__)

router = APIRouter(tags=["events"])


def _validated_params(
    row: TrainingSession, body: ParameterChangeIn, robot: Robot | None
) -> FPVCParams:
    """The session's parameters after the change; a bad value is a 422 naming
    ``params.<field>``, like any request validation error."""
    wrong_types = list(model_json_type_problems(body.params, FPVCParams))
    if wrong_types:
        raise RequestValidationError(
            [{"loc": ("body", "params", *loc), "msg": msg, "type": "json_type"}
             for loc, msg in wrong_types]
        )  # fmt: skip
    merged: dict[str, Any] = dict(row.params_current)
    if body.preset is not None:
        merged = PRESETS[body.preset].model_dump(mode="json")
    merged.update(body.params)
    try:
        params = FPVCParams.model_validate(merged)
    except ValidationError as exc:
        raise RequestValidationError(
            [{**error, "loc": ("body", "params", *error["loc"])} for error in exc.errors()]
        ) from exc
    check_against_robot(session_spec(row, params=params.model_dump(mode="json")), robot)
    return params


@router.post(
    "/sessions/{session_id}/parameters",
    response_model=ParameterChangePublic,
    status_code=status.HTTP_201_CREATED,
)
def change_parameters(
    *,
    session_id: IdPath,
    body: ParameterChangeIn,
    principal: CurrentPrincipal,
    _clinical: ClinicalUser,
    db: SessionDep,
    clock: ClockDep,
    hub: LinkHubDep,
) -> ParameterChangePublic:
    """Change a planned, running or paused session's FPVC parameters (admin, therapist).

    A planned session's starting parameters change with it. A running or paused session's
    change is relayed to its robot and stored once the loop applied it (409 when the robot is
    offline or refuses, 504 without an answer). 409 for an ended session; 422 names a
    parameter out of range or beyond the robot's cap.
    """
    row = get_session_or_404(db, session_id)
    require_session_care_team(db, user=principal.user, session=row, action="session.parameters",
                              doing="change the parameters of sessions of")  # fmt: skip
    if row.status not in LIVE_STATUSES:
        raise Conflict(f"session {row.id} is {row.status}: its parameters can no longer change")
    robot = None if row.robot_id is None else db.get(Robot, row.robot_id)
    params = _validated_params(row, body, robot)
    after = params.model_dump(mode="json")
    before = dict(row.params_current)
    now = clock()
    elapsed_s = 0.0 if row.started_at is None else (now - row.started_at).total_seconds()
    source: ParameterSource = "web" if principal.via == "cookie" else "api"
    if row.status != "planned" and robot is not None:
        return relay_parameter_change(
            db, hub, row=row, robot=robot, params=params, source=source, user=principal.user
        )
    change = ParameterChange(
        session_id=row.id,
        tick=row.last_tick or 0,
        time_s=max(0.0, elapsed_s),
        before=before,
        after=after,
        source=source,
        changed_by_id=principal.user.id,
        created_at=now,
    )
    db.add(change)
    row.params_current = after
    if row.status == "planned":
        row.params_at_start = dict(after)
    db.flush()
    changed = sorted(key for key in after if before.get(key) != after[key])
    record_audit(
        db,
        actor=principal.user,
        action="session.parameters",
        object_type="session",
        object_id=row.id,
        detail={"change_id": change.id, "fields": changed, "source": source},
    )
    db.commit()
    return ParameterChangePublic.model_validate(change)


@router.get("/sessions/{session_id}/parameter-changes", response_model=ParameterChangesPublic)
def list_parameter_changes(
    session_id: IdPath, user: CurrentUser, db: SessionDep, page: Pagination
) -> ParameterChangesPublic:
    """A session's parameter changes in the order they happened (by tick, then as stored)."""
    row = get_session_or_404(db, session_id)
    where = ParameterChange.session_id == row.id
    count = db.scalar(sa.select(sa.func.count()).select_from(ParameterChange).where(where))
    changes = db.scalars(
        sa.select(ParameterChange)
        .where(where)
        .order_by(ParameterChange.tick, ParameterChange.id)
        .limit(page.limit)
        .offset(page.offset)
    ).all()
    record_audit(db, actor=user, action="session.parameter_changes.read",
                 object_type="session", object_id=row.id)  # fmt: skip
    db.commit()
    return ParameterChangesPublic(
        items=[ParameterChangePublic.model_validate(change) for change in changes],
        count=count or 0,
    )


@router.get("/sessions/{session_id}/safety-events", response_model=SafetyEventsPublic)
def list_safety_events(
    session_id: IdPath, user: CurrentUser, db: SessionDep, page: Pagination
) -> SafetyEventsPublic:
    """A session's safety events in the order they happened."""
    row = get_session_or_404(db, session_id)
    where = SafetyEvent.session_id == row.id
    count = db.scalar(sa.select(sa.func.count()).select_from(SafetyEvent).where(where))
    events = db.scalars(
        sa.select(SafetyEvent)
        .where(where)
        .order_by(SafetyEvent.tick, SafetyEvent.id)
        .limit(page.limit)
        .offset(page.offset)
    ).all()
    record_audit(db, actor=user, action="session.safety_events.read", object_type="session",
                 object_id=row.id)  # fmt: skip
    db.commit()
    return SafetyEventsPublic(
        items=[SafetyEventPublic.model_validate(event) for event in events], count=count or 0
    )


@router.get("/sessions/{session_id}/events", response_model=ProgramEventsPublic)
def list_program_events(
    session_id: IdPath, user: CurrentUser, db: SessionDep
) -> ProgramEventsPublic:
    """A session's program events in tick order: the start of each segment (type "segment")
    and each change of direction (type "direction", with who asked and why)."""
    row = get_session_or_404(db, session_id)
    items = session_program_events(db, row.id)
    record_audit(db, actor=user, action="session.events.read", object_type="session",
                 object_id=row.id)  # fmt: skip
    db.commit()
    return ProgramEventsPublic.model_validate({"items": items, "count": len(items)})


def _store_parameters(db: Session, row: TrainingSession, event: ParametersAppliedIn) -> bool:
    after = event.after.model_dump(mode="json")
    exists = db.scalar(
        sa.select(ParameterChange.id).where(
            ParameterChange.session_id == row.id,
            ParameterChange.source == "controller",
            ParameterChange.tick == event.tick,
        )
    )
    if exists is not None:
        return False
    db.add(
        ParameterChange(
            session_id=row.id,
            tick=event.tick,
            time_s=event.time_s,
            before=event.before.model_dump(mode="json"),
            after=after,
            source="controller",
            changed_by_id=None,
        )
    )
    row.params_current = after
    return True


def _store_safety(db: Session, row: TrainingSession, event: SafetyEventIn) -> bool:
    exists = db.scalar(
        sa.select(SafetyEvent.id).where(
            SafetyEvent.session_id == row.id,
            SafetyEvent.tick == event.tick,
            SafetyEvent.kind == event.kind,
        )
    )
    if exists is not None:
        return False
    db.add(
        SafetyEvent(
            session_id=row.id,
            tick=event.tick,
            time_s=event.time_s,
            kind=event.kind,
            value=event.value,
            threshold=event.threshold,
            message=event.message,
        )
    )
    logger.warning("session %s safety event %s at tick %s: %s", row.id, event.kind,
                   event.tick, event.message)  # fmt: skip
    return True


@router.post("/robot/sessions/{session_id}/events", response_model=RobotEventsResult)
def robot_events(
    session_id: IdPath, body: RobotEventsIn, robot: CurrentRobot, db: SessionDep, clock: ClockDep
) -> RobotEventsResult:
    """Record a batch of the controller's events for a session assigned to this robot.

    Events apply in order; the batch is one transaction (a refused state change, 409, stores
    none of it). A state change to the session's current state, a controller parameter change
    already stored at that tick and a safety event already stored at that tick with that kind
    count as duplicates, as do a segment or direction event already stored at that tick. A state
    change of a session that has already ended is ignored (and counted): the first end stands.
    """
    row = get_robot_session(db, robot, session_id)
    stored = duplicates = ignored = 0
    kinds: dict[str, int] = {}
    for event in body.events:
        if isinstance(event, StateEventIn):
            if row.status in ENDED_STATUSES and event.status != row.status:
                # The session was ended here (e.g. a therapist aborted it) before the
                # controller's own end arrived: keep the first end, do not refuse the batch.
                logger.info("session %s is %s: ignoring the controller's %s at tick %s",
                            row.id, row.status, event.status, event.tick)  # fmt: skip
                ignored += 1
                continue
            new = apply_status(
                db, row, event.status, now=clock(), actor=robot,
                reason=event.reason or f"controller at tick {event.tick}",
            )  # fmt: skip
        elif isinstance(event, ParametersAppliedIn):
            new = _store_parameters(db, row, event)
        elif isinstance(event, SegmentEventIn):
            detail = event.model_dump(mode="json", include={"index", "training", "direction",
                                                            "label"})  # fmt: skip
            new = store_program_row(db, row.id, "segment", event.tick, event.time_s, detail, None)
        elif isinstance(event, DirectionEventIn):
            detail = event.model_dump(mode="json", include={"direction", "cause"})
            new = store_program_row(db, row.id, "direction", event.tick, event.time_s, detail,
                                    event.by)  # fmt: skip
        else:
            new = _store_safety(db, row, event)
        db.flush()
        if new:
            stored += 1
            kinds[event.type] = kinds.get(event.type, 0) + 1
        else:
            duplicates += 1
    record_audit(
        db,
        actor=robot,
        action="session.events",
        object_type="session",
        object_id=row.id,
        detail={"stored": kinds, "duplicates": duplicates, "ignored": ignored},
    )
    db.commit()
    return RobotEventsResult(
        session_id=row.id,
        stored=stored,
        duplicates=duplicates,
        ignored=ignored,
        status=row.status,
    )
