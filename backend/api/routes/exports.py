"""Exports (formats in ``backend.exports``): a session's telemetry CSV and record JSON, and a
subject's zip bundle, for every signed-in role (exports are pseudonymous by construction).

Every stored chunk sent is verified against its checksum; corrupt telemetry is never sent as a
silently damaged file. JSON, Parquet and zip re-verify every chunk involved before the first
byte: corrupt telemetry answers **500** with a ``detail`` naming the session and chunk (audited
as an error). The CSV verifies each chunk as it reads it for formatting (one pass, not two):
corruption in the first block of rows (``CSV_BLOCK_ROWS``) still answers 500 before anything is
sent; later, the stream is cut off — the chunked response ends without its final chunk, which
every HTTP client reports as an incomplete transfer — and the failure is logged and audited as
an error naming the chunk. A CSV download is complete only if the transfer completed.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator
from typing import Any, Final

import sqlalchemy as sa
from fastapi import APIRouter
from fastapi.responses import Response, StreamingResponse
from sqlalchemy.orm import Session

from backend.api.deps import ClockDep, CurrentUser, IdPath, SessionDep, SettingsDep
from backend.api.routes.sessions import get_session_or_404
from backend.api.routes.subjects import get_subject
from backend.audit import record_audit
from backend.care_team import access_of
from backend.errors import ErrorBody
from backend.exports import (
    csv_filename,
    dumps,
    iter_csv,
    iter_subject_zip,
    json_filename,
    safe_name,
    session_record,
)
from backend.fhir import subject_bundle
from backend.fhir_records import load_parts
from backend.models import Robot, Subject, TelemetryChunk, TrainingSession, User
from backend.parquet_export import iter_parquet, parquet_filename, session_metadata
from backend.telemetry_store import TelemetryCorruptError, check_intact

logger = logging.getLogger(__name__)

router = APIRouter(tags=["exports"])

_CORRUPT: Final[dict[int | str, dict[str, Any]]] = {
    500: {"model": ErrorBody, "description": "stored telemetry failed its checksum"}
}


def _attachment(filename: str) -> dict[str, str]:
    return {"Content-Disposition": f'attachment; filename="{filename}"'}


def _verified(
    db: Session, *, user: User, action: str, object_type: str, object_id: int,
    session_ids: list[int],
) -> int:  # fmt: skip
    """Re-verify the sessions' chunks; on corruption audit the failed export and re-raise."""
    n_chunks = 0
    try:
        for session_id in session_ids:
            n_chunks += check_intact(db=db, session_id=session_id)
    except TelemetryCorruptError as exc:
        _audit_corrupt(db, user=user, action=action, object_type=object_type,
                       object_id=object_id, exc=exc)  # fmt: skip
        raise
    return n_chunks


def _audit_corrupt(
    db: Session, *, user: User, action: str, object_type: str, object_id: int,
    exc: TelemetryCorruptError,
) -> None:  # fmt: skip
    db.rollback()
    detail = {"session_id": exc.session_id, "seq": exc.seq}
    record_audit(db, actor=user, action=action, object_type=object_type, object_id=object_id,
                 outcome="error", detail=detail)  # fmt: skip
    db.commit()


def _streamed(chunks: Iterator[bytes], session_id: int) -> Iterator[bytes]:
    try:
        yield from chunks
    except TelemetryCorruptError:
        logger.exception("export of session %s cut off: corrupt chunk", session_id)
        raise


def _checked_csv(
    first: list[bytes], rest: Iterator[bytes], *, db: Session, user: User, session_id: int
) -> Iterator[bytes]:
    """The CSV's pieces; a chunk failing its checksum mid-stream is logged and audited, then
    raised so that the server cuts the response off (no final chunk: an incomplete transfer)."""
    yield from first
    try:
        yield from rest
    except TelemetryCorruptError as exc:
        logger.error("CSV export of session %s cut off, the client gets an incomplete transfer: "
                     "%s", session_id, exc)  # fmt: skip
        _audit_corrupt(db, user=user, action="export.csv", object_type="session",
                       object_id=session_id, exc=exc)  # fmt: skip
        raise


def _chunk_count(db: Session, session_id: int) -> int:
    return int(
        db.scalar(
            sa.select(sa.func.count())
            .select_from(TelemetryChunk)
            .where(TelemetryChunk.session_id == session_id)
        )
        or 0
    )


@router.get(
    "/sessions/{session_id}/export.csv",
    response_class=StreamingResponse,
    responses={200: {"content": {"text/csv": {}}, "description": "the telemetry"}, **_CORRUPT},
)
def export_csv(session_id: IdPath, user: CurrentUser, db: SessionDep) -> StreamingResponse:
    """The session's telemetry, one row per sample (format: ``backend.exports``). Each chunk is
    verified as it is formatted: a corrupt one answers 500 if it is in the first block of rows,
    else cuts the transfer off (see the module text)."""
    row = get_session_or_404(db, session_id)
    detail = {"n_chunks": _chunk_count(db, row.id), "n_samples": row.n_samples}
    record_audit(db, actor=user, action="export.csv", object_type="session", object_id=row.id,
                 detail=detail)  # fmt: skip
    db.commit()
    pieces = iter_csv(db=db, session_id=row.id)
    try:
        first = [next(pieces), next(pieces, b"")]  # the header and the first block of rows
    except TelemetryCorruptError as exc:  # the generator that raised is finished
        _audit_corrupt(db, user=user, action="export.csv", object_type="session",
                       object_id=row.id, exc=exc)  # fmt: skip
        raise
    return StreamingResponse(
        _checked_csv(first, pieces, db=db, user=user, session_id=row.id),
        media_type="text/csv; charset=utf-8",
        headers=_attachment(csv_filename(row.id)),
    )


@router.get(
    "/sessions/{session_id}/export.json",
    response_class=Response,
    responses={200: {"content": {"application/json": {}}, "description": "the record"},
               **_CORRUPT},
)  # fmt: skip
def export_json(session_id: IdPath, user: CurrentUser, db: SessionDep, clock: ClockDep) -> Response:
    """The session's record: plan, subject (pseudonymous), parameter changes, safety events,
    questionnaire, summary features, telemetry completeness and checksum."""
    row = get_session_or_404(db, session_id)
    _verified(
        db, user=user, action="export.json", object_type="session", object_id=row.id,
        session_ids=[row.id],
    )  # fmt: skip
    free_text = access_of(db, user=user, subject_id=row.subject_id) == "full"
    body = dumps(session_record(db=db, row=row, free_text=free_text, now=clock()))
    record_audit(db, actor=user, action="export.json", object_type="session", object_id=row.id)
    db.commit()
    return Response(body, media_type="application/json", headers=_attachment(json_filename(row.id)))


@router.get(
    "/sessions/{session_id}/export.parquet",
    response_class=StreamingResponse,
    responses={200: {"content": {"application/vnd.apache.parquet": {}},
                     "description": "the telemetry as Apache Parquet"}, **_CORRUPT},
)  # fmt: skip
def export_parquet(session_id: IdPath, user: CurrentUser, db: SessionDep) -> StreamingResponse:
    """The session's telemetry as Apache Parquet: typed columns with their units, the coded
    columns as named categories, the session's identifiers, plan, parameters and checksum in
    the file's metadata (format: ``backend.parquet_export``)."""
    row = get_session_or_404(db, session_id)
    n_chunks = _verified(
        db, user=user, action="export.parquet", object_type="session", object_id=row.id,
        session_ids=[row.id],
    )  # fmt: skip
    subject = db.get(Subject, row.subject_id)
    assert subject is not None  # a RESTRICT foreign key
    robot = db.get(Robot, row.robot_id) if row.robot_id is not None else None
    metadata = session_metadata(row=row, subject=subject, robot=robot)
    detail = {"n_chunks": n_chunks, "n_samples": row.n_samples}
    record_audit(db, actor=user, action="export.parquet", object_type="session",
                 object_id=row.id, detail=detail)  # fmt: skip
    db.commit()
    return StreamingResponse(
        _streamed(iter_parquet(db=db, session_id=row.id, metadata=metadata), row.id),
        media_type="application/vnd.apache.parquet",
        headers=_attachment(parquet_filename(row.id)),
    )


@router.get(
    "/subjects/{subject_id}/export.zip",
    response_class=StreamingResponse,
    responses={200: {"content": {"application/zip": {}}, "description": "the bundle"},
               **_CORRUPT},
)  # fmt: skip
def export_subject_zip(
    subject_id: IdPath, user: CurrentUser, db: SessionDep, clock: ClockDep, settings: SettingsDep
) -> StreamingResponse:
    """All of a subject's sessions, each as CSV and JSON, with the subject's pseudonymous
    record and its FHIR R4 bundle (``fhir-bundle.json``), in one zip streamed as it is
    written."""
    subject = get_subject(db=db, subject_id=subject_id)
    sessions = list(
        db.scalars(
            sa.select(TrainingSession)
            .where(TrainingSession.subject_id == subject.id)
            .order_by(TrainingSession.id)
        )
    )
    session_ids = [row.id for row in sessions]
    n_chunks = _verified(
        db, user=user, action="export.zip", object_type="subject", object_id=subject.id,
        session_ids=session_ids,
    )  # fmt: skip
    record_audit(db, actor=user, action="export.zip", object_type="subject",
                 object_id=subject.id,
                 detail={"session_ids": session_ids, "n_chunks": n_chunks})  # fmt: skip
    db.commit()
    now = clock()
    free_text = access_of(db, user=user, subject_id=subject.id) == "full"
    fhir = subject_bundle(
        settings.fhir_system, subject, load_parts(db, sessions), identity=None,
        free_text=free_text, now=now,
    )  # fmt: skip
    stream = iter_subject_zip(
        db=db, subject=subject, sessions=sessions, free_text=free_text, now=now,
        extra_members=[("fhir-bundle.json", json.dumps(fhir, ensure_ascii=False).encode())],
    )  # fmt: skip
    return StreamingResponse(
        stream,
        media_type="application/zip",
        headers=_attachment(f"subject-{safe_name(subject.code)}.zip"),
    )
