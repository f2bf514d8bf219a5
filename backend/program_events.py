"""A session's program events (``program_events``): the start of each segment of a segmented
program and each change of a MOTomed session's direction, as the controller reports them over
the link (``controller.link.messages.Event`` kinds "segment" and "direction").

Stored once per (session, tick, kind): an event resent after a reconnect is a duplicate.
``public_event`` gives the flat form the API and the live stream use (the contract's
``{"type": "segment", "tick", "time_s", "index", "training", "direction", "label"}`` and
``{"type": "direction", "tick", "time_s", "direction", "by", "cause"}``).
"""

from __future__ import annotations

import logging
from typing import Any

import sqlalchemy as sa
from sqlalchemy.orm import Session

from backend.models import ProgramEvent, ProgramEventKind
from controller.link.messages import Event

logger = logging.getLogger(__name__)


class ProgramEventError(ValueError):
    """A segment or direction event without its fields."""


def event_detail(event: Event) -> tuple[ProgramEventKind, dict[str, Any], str | None]:
    """The kind, the ``detail`` and the ``by`` a link event is stored with.

    Raises ProgramEventError for a segment or direction event that lacks its report."""
    if event.kind == "segment":
        if event.segment is None:
            raise ProgramEventError("a segment event needs segment")
        return "segment", event.segment.model_dump(mode="json"), None
    if event.kind == "direction":
        if event.direction is None:
            raise ProgramEventError("a direction event needs direction")
        detail = event.direction.model_dump(mode="json", exclude={"request_id"})
        return "direction", detail, event.by
    raise ProgramEventError(f"a {event.kind} event is not a program event")


def store_program_event(db: Session, session_id: int, event: Event) -> bool:
    """Store a segment or direction event of session ``session_id`` from the link (not
    committed); returns False for a duplicate. Raises ProgramEventError for one without its
    fields."""
    kind, detail, by = event_detail(event)
    return store_program_row(db, session_id, kind, event.tick, event.time_s, detail, by)


def store_program_row(  # noqa: PLR0917 - the row's fields
    db: Session,
    session_id: int,
    kind: ProgramEventKind,
    tick: int,
    time_s: float,
    detail: dict[str, Any],
    by: str | None,
) -> bool:
    """Store one program event (not committed); False when one of that kind is already stored
    at that tick (a resent event)."""
    existing = db.scalar(
        sa.select(ProgramEvent.id).where(
            ProgramEvent.session_id == session_id,
            ProgramEvent.tick == tick,
            ProgramEvent.kind == kind,
        )
    )
    if existing is not None:
        return False
    db.add(ProgramEvent(session_id=session_id, tick=tick, time_s=time_s, kind=kind,
                        detail=detail, by=by))  # fmt: skip
    logger.info("session %s: %s event at tick %s: %s", session_id, kind, tick, detail)
    return True


def public_event(kind: str, tick: int, time_s: float, detail: dict[str, Any],
                 by: str | None) -> dict[str, Any]:  # fmt: skip
    """The flat public form of a program event (``backend.schemas.events.ProgramEventPublic``)."""
    data: dict[str, Any] = {"type": kind, "tick": tick, "time_s": time_s, **detail}
    if kind == "direction":
        data["by"] = by
    return data


def session_program_events(db: Session, session_id: int) -> list[dict[str, Any]]:
    """The session's program events in tick order, in their public form."""
    rows = db.scalars(
        sa.select(ProgramEvent)
        .where(ProgramEvent.session_id == session_id)
        .order_by(ProgramEvent.tick, ProgramEvent.id)
    )
    return [public_event(r.kind, r.tick, r.time_s, r.detail, r.by) for r in rows]
