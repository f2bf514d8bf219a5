"""Telemetry: the robot's chunk upload and end-of-session summary, and the users' reads.

- ``POST /robot/sessions/{id}/telemetry`` (the session's robot): one chunk (``seq``,
  ``first_tick``, ``n_samples``, ``columns`` base64). 201 ``stored``; 200 ``duplicate`` for a
  byte-identical resend; 409 for other data under a stored seq or overlapping ticks; 422
  naming the field (``columns.<name>`` …) for a malformed chunk. The response is the ack.
- ``POST /robot/sessions/{id}/summary``: the session's features and what telemetry was sent;
  the backend checks completeness, stores the session checksum and answers with what is missing.
- ``GET /sessions/{id}/telemetry?from_tick&to_tick&every&columns``: columnar JSON, at most
  :data:`MAX_WINDOW_SAMPLES` samples (without ``every`` the decimation is chosen to fit; an
  explicit ``every`` that would exceed it is a 422 naming ``every``).
- ``GET /sessions/{id}/telemetry/verify?deep=true``: completeness, gaps, overlaps, the
  computed and stored checksums, and (deep) every chunk's payload re-checked.

Storage is ``backend.telemetry_store`` (codec, checksums and completeness are defined there).
A chunk that fails its checksum on read answers 500 naming the session and chunk.
"""

from __future__ import annotations

import logging
from typing import Annotated, Any, Final

from fastapi import APIRouter, Query, Response, status

from backend.api.deps import (
    CurrentRobot,
    CurrentUser,
    IdPath,
    QueryFlag,
    SessionDep,
)
from backend.api.routes.sessions import get_robot_session, get_session_or_404
from backend.audit import record_audit
from backend.errors import Conflict, ErrorBody
from backend.schemas.sessions import SessionSummaryIn
from backend.schemas.telemetry import (
    TelemetryChunkIn,
    TelemetryIngestPublic,
    TelemetryVerificationPublic,
    TelemetryWindowPublic,
)
from backend.session_summary import store_summary, with_times
from backend.telemetry_store import (
    MAX_TICK,
    SENT_KEY,
    Expected,
    RawChunk,
    expected_from_summary,
    ingest_chunk,
    read_window,
    seal_session,
    verify_session,
)

logger = logging.getLogger(__name__)

router = APIRouter(tags=["telemetry"])

MAX_WINDOW_SAMPLES: Final = 20_000
"""Most samples one ``GET …/telemetry`` returns (40 s at 500 Hz undecimated, ~5 MB of JSON)."""

_CORRUPT: Final[dict[int | str, dict[str, Any]]] = {
    500: {"model": ErrorBody, "description": "a stored chunk failed its checksum"}
}


@router.post(
    "/robot/sessions/{session_id}/telemetry",
    response_model=TelemetryIngestPublic,
    status_code=status.HTTP_201_CREATED,
    responses={
        200: {"model": TelemetryIngestPublic, "description": "duplicate: already stored"},
        409: {"model": ErrorBody, "description": "other data under this seq or these ticks"},
    },
)
def ingest_telemetry(
    session_id: IdPath,
    body: TelemetryChunkIn,
    robot: CurrentRobot,
    db: SessionDep,
    response: Response,
) -> TelemetryIngestPublic:
    """Store one telemetry chunk of a session assigned to this robot (idempotent on seq)."""
    row = get_robot_session(db, robot, session_id)
    result = ingest_chunk(
        db=db,
        session=row,
        chunk=RawChunk(
            seq=body.seq,
            first_tick=body.first_tick,
            n_samples=body.n_samples,
            columns=body.columns,
        ),
    )
    if result.status == "duplicate":
        response.status_code = status.HTTP_200_OK
    return TelemetryIngestPublic(
        session_id=row.id,
        seq=result.seq,
        status=result.status,
        checksum=result.checksum,
        session_n_samples=result.session_n_samples,
    )


@router.post(
    "/robot/sessions/{session_id}/summary",
    response_model=TelemetryVerificationPublic,
)
def robot_summary(
    session_id: IdPath, body: SessionSummaryIn, robot: CurrentRobot, db: SessionDep
) -> TelemetryVerificationPublic:
    """Store the controller's end-of-session summary, check the telemetry's completeness
    against what it says it sent, and record the session checksum. The summary is written
    once: the same summary again is accepted (and re-checks the telemetry), a different one is
    409 and audited. The answer lists what is missing, for the controller to resend."""
    row = get_robot_session(db, robot, session_id)
    if row.status == "planned":
        raise Conflict(f"session {row.id} has not started: it has nothing to summarise")
    sent = Expected(first_tick=body.first_tick, last_tick=body.last_tick,
                    n_samples=body.n_samples)  # fmt: skip
    features: dict[str, Any] = body.model_dump(exclude={"first_tick", "last_tick", "n_samples"})
    features[SENT_KEY] = {
        "first_tick": body.first_tick,
        "last_tick": body.last_tick,
        "n_samples": body.n_samples,
    }
    features = with_times(features)
    store_summary(db, row=row, features=features, actor=robot)
    # Telemetry may have arrived since the first summary: the seal is decided afresh.
    row.telemetry_complete = None
    result = seal_session(db=db, session=row, expected=sent)
    record_audit(
        db,
        actor=robot,
        action="session.summary",
        object_type="session",
        object_id=row.id,
        detail={"complete": result.complete, "n_samples": result.n_samples,
                "problems": list(result.problems)},
    )  # fmt: skip
    db.commit()
    return TelemetryVerificationPublic.build(
        row.id, result, stored_checksum=row.checksum, telemetry_complete=row.telemetry_complete
    )


def _column_list(values: list[str] | None) -> list[str] | None:
    if not values:
        return None
    return [name.strip() for value in values for name in value.split(",") if name.strip()]


@router.get(
    "/sessions/{session_id}/telemetry", response_model=TelemetryWindowPublic, responses=_CORRUPT
)
def read_telemetry(
    *,
    session_id: IdPath,
    user: CurrentUser,
    db: SessionDep,
    from_tick: Annotated[int | None, Query(ge=0, le=MAX_TICK)] = None,
    to_tick: Annotated[int | None, Query(ge=0, le=MAX_TICK)] = None,
    every: Annotated[
        int | None,
        Query(ge=1, le=MAX_TICK, description="keep every k-th tick; omitted: chosen to fit"),
    ] = None,
    columns: Annotated[
        list[str] | None,
        Query(description="column names (repeat or comma-separate); default all"),
    ] = None,
) -> TelemetryWindowPublic:
    """A session's samples in ``from_tick..to_tick`` (inclusive), decimated to every k-th tick
    on the grid anchored at ``from_tick`` (or the first stored tick), as columnar arrays."""
    row = get_session_or_404(db, session_id)
    window = read_window(
        db=db,
        session_id=row.id,
        tick_from=from_tick,
        tick_to=to_tick,
        every=every,
        columns=_column_list(columns),
        max_samples=MAX_WINDOW_SAMPLES,
    )
    record_audit(
        db,
        actor=user,
        action="telemetry.read",
        object_type="session",
        object_id=row.id,
        detail={"from_tick": from_tick, "to_tick": to_tick, "every": window.every,
                "n_samples": window.n_samples},
    )  # fmt: skip
    db.commit()
    return TelemetryWindowPublic(
        session_id=row.id,
        from_tick=from_tick,
        to_tick=to_tick,
        every=window.every,
        n_samples=window.n_samples,
        columns=window.columns,
    )


@router.get("/sessions/{session_id}/telemetry/verify", response_model=TelemetryVerificationPublic)
def verify_telemetry(
    session_id: IdPath,
    user: CurrentUser,
    db: SessionDep,
    deep: Annotated[
        QueryFlag, Query(description="re-read every chunk and re-verify its checksum")
    ] = True,
) -> TelemetryVerificationPublic:
    """Check a session's stored telemetry: completeness (against what the controller's summary
    said it sent, when it has arrived), gaps, overlaps, checksums. Never changes the record."""
    row = get_session_or_404(db, session_id)
    expected = None if row.summary is None else expected_from_summary(row.summary)
    result = verify_session(db=db, session_id=row.id, expected=expected, deep=deep)
    record_audit(
        db,
        actor=user,
        action="telemetry.verify",
        object_type="session",
        object_id=row.id,
        outcome="ok" if result.complete else "error",
        detail={"complete": result.complete, "deep": deep,
                "corrupt_chunks": list(result.corrupt_chunks)},
    )  # fmt: skip
    db.commit()
    return TelemetryVerificationPublic.build(
        row.id, result, stored_checksum=row.checksum, telemetry_complete=row.telemetry_complete
    )
