"""Storing one arriving chunk, idempotently on (session, seq): a resend is a duplicate, another
payload under a stored seq or overlapping ticks a conflict."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Final, Literal

import sqlalchemy as sa
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session
from sqlalchemy.orm.attributes import set_committed_value

from backend.models import SessionStatus, TelemetryChunk, TrainingSession, utcnow
from backend.telemetry.codec import (
    CODEC_V1,
    ChunkConflictError,
    RawChunk,
    chunk_checksum,
    encode_raw,
    validate_chunk,
)
from backend.telemetry.completeness import (
    ChunkMeta,
    expected_from_summary,
    seal_session,
)

logger = logging.getLogger(__name__)

# --- Storage -------------------------------------------------------------------------------

INGESTABLE_STATUSES: Final[frozenset[SessionStatus]] = frozenset(
    {"running", "paused", "completed", "aborted", "fault"}
)
"""A planned session takes no telemetry; an ended one still does (journal resends)."""

IngestStatus = Literal["stored", "duplicate"]


@dataclass(frozen=True, slots=True)
class IngestResult:
    """Outcome of :func:`ingest_chunk`: whether the chunk was new, its checksum, and the
    session's stored sample count afterwards."""

    status: IngestStatus
    seq: int
    checksum: str
    session_n_samples: int


def _stored_meta(db: Session, session_id: int, seq: int) -> ChunkMeta | None:
    row = db.execute(
        sa.select(
            TelemetryChunk.first_tick, TelemetryChunk.n_samples, TelemetryChunk.checksum
        ).where(TelemetryChunk.session_id == session_id, TelemetryChunk.seq == seq)
    ).one_or_none()
    if row is None:
        return None
    return ChunkMeta(
        seq=seq, first_tick=row.first_tick, n_samples=row.n_samples, checksum=row.checksum
    )


def _resend_outcome(
    session: TrainingSession, chunk: RawChunk, checksum: str, stored: ChunkMeta
) -> IngestResult:
    if (stored.checksum, stored.first_tick, stored.n_samples) != (
        checksum,
        chunk.first_tick,
        chunk.n_samples,
    ):
        raise ChunkConflictError(
            f"seq: chunk {chunk.seq} of session {session.id} is already stored with other data "
            f"(ticks {stored.first_tick}..{stored.last_tick}, checksum {stored.checksum}); "
            "a resend must be byte-identical"
        )
    return IngestResult(
        status="duplicate", seq=chunk.seq, checksum=checksum, session_n_samples=session.n_samples
    )


# Ingest runs ten times a second per robot: its statements are built once, with bound
# parameters, rather than per call (building and keying a statement costs more than running it).
_NEIGHBOUR: Final = (
    sa.select(
        TelemetryChunk.seq, TelemetryChunk.first_tick, TelemetryChunk.n_samples,
        TelemetryChunk.checksum,
    )
    .where(
        TelemetryChunk.session_id == sa.bindparam("session_id"),
        TelemetryChunk.first_tick <= sa.bindparam("last_tick"),
    )
    .order_by(TelemetryChunk.first_tick.desc())
    .limit(1)
)  # fmt: skip
_INSERT_CHUNK: Final = sa.insert(TelemetryChunk)
_COUNT_CHUNK: Final = (
    sa.update(TrainingSession)
    .where(TrainingSession.id == sa.bindparam("b_session_id"))
    .values(
        # Column arithmetic in one UPDATE, so concurrent ingests cannot lose a count.
        n_samples=TrainingSession.n_samples + sa.bindparam("b_n_samples"),
        first_tick=sa.case(
            (TrainingSession.first_tick.is_(None), sa.bindparam("b_first_tick")),
            (TrainingSession.first_tick > sa.bindparam("b_first_tick"),
             sa.bindparam("b_first_tick")),
            else_=TrainingSession.first_tick,
        ),
        last_tick=sa.case(
            (TrainingSession.last_tick.is_(None), sa.bindparam("b_last_tick")),
            (TrainingSession.last_tick < sa.bindparam("b_last_tick"),
             sa.bindparam("b_last_tick")),
            else_=TrainingSession.last_tick,
        ),
    )
    .returning(
        TrainingSession.n_samples, TrainingSession.first_tick, TrainingSession.last_tick,
        TrainingSession.summary,
    )
    .execution_options(synchronize_session=False)
)  # fmt: skip


def _neighbour(db: Session, session_id: int, chunk: RawChunk) -> ChunkMeta | None:
    """The stored chunk starting last at or before ``chunk``'s last tick.

    Stored chunks never overlap, so it is the only one that can overlap ``chunk``, and a resend
    of a stored chunk finds itself.
    """
    last_tick = chunk.first_tick + chunk.n_samples - 1
    row = db.execute(_NEIGHBOUR, {"session_id": session_id, "last_tick": last_tick}).one_or_none()
    if row is None:
        return None
    return ChunkMeta(
        seq=row.seq, first_tick=row.first_tick, n_samples=row.n_samples, checksum=row.checksum
    )


def ingest_chunk(
    *, db: Session, session: TrainingSession, chunk: RawChunk, commit: bool = True
) -> IngestResult:
    """Store one telemetry chunk of ``session``, idempotently on ``(session_id, seq)``; commits.

    With ``commit=False`` the chunk is only flushed, so that a caller can store several chunks
    in one transaction (one fsync); a seq taken concurrently then raises ``IntegrityError`` for
    the caller to roll back and retry chunk by chunk.

    Input: the session row and the chunk as received. Output: :class:`IngestResult` —
    ``"stored"`` for a new chunk, ``"duplicate"`` for a byte-identical resend (nothing stored).
    A late chunk of a session whose summary arrived re-runs the completeness check.

    Raises:
        ChunkInvalidError: a malformed chunk (names the field).
        ChunkConflictError: other data under the same seq, ticks overlapping a stored chunk,
            a session still planned, or telemetry already sealed complete.
    """
    raw = validate_chunk(chunk)
    checksum = chunk_checksum(raw)
    last_tick = chunk.first_tick + chunk.n_samples - 1
    # Three statements and a commit per new chunk: this runs ten times a second per robot.
    neighbour = _neighbour(db, session.id, chunk)
    if neighbour is not None and neighbour.seq == chunk.seq:
        return _resend_outcome(session, chunk, checksum, neighbour)
    if session.status not in INGESTABLE_STATUSES:
        raise ChunkConflictError(
            f"session {session.id} is {session.status}: it takes telemetry once it has started"
        )
    if session.telemetry_complete:
        raise ChunkConflictError(
            f"seq: the telemetry of session {session.id} is complete and sealed (checksum "
            f"{session.checksum}); chunk {chunk.seq} is not part of it"
        )
    if neighbour is not None and neighbour.last_tick >= chunk.first_tick:
        # Only if overlapping chunks were ever stored (two requests racing) can a resend miss
        # itself above; look it up by seq before calling it a conflict.
        stored = _stored_meta(db, session.id, chunk.seq)
        if stored is not None:
            return _resend_outcome(session, chunk, checksum, stored)
        raise ChunkConflictError(
            f"first_tick: chunk {chunk.seq} (ticks {chunk.first_tick}..{last_tick}) overlaps "
            f"stored chunk {neighbour.seq} (ticks {neighbour.first_tick}..{neighbour.last_tick})"
            f" of session {session.id}"
        )
    try:
        db.execute(
            _INSERT_CHUNK,
            {
                "session_id": session.id,
                "seq": chunk.seq,
                "first_tick": chunk.first_tick,
                "n_samples": chunk.n_samples,
                "codec": CODEC_V1,
                "data": encode_raw(raw),
                "checksum": checksum,
                "received_at": utcnow(),
            },
        )
    except IntegrityError:
        if not commit:
            raise
        # The seq is taken, by a chunk elsewhere in the session or by a concurrent request:
        # answer as a resend of what is stored.
        db.rollback()
        stored = _stored_meta(db, session.id, chunk.seq)
        if stored is None:
            raise
        return _resend_outcome(session, chunk, checksum, stored)
    counters = db.execute(
        _COUNT_CHUNK,
        {
            "b_session_id": session.id,
            "b_n_samples": chunk.n_samples,
            "b_first_tick": chunk.first_tick,
            "b_last_tick": last_tick,
        },
    ).one()
    for name in ("n_samples", "first_tick", "last_tick", "summary"):
        set_committed_value(session, name, getattr(counters, name))
    if counters.summary is not None:
        seal_session(db=db, session=session, expected=expected_from_summary(counters.summary))
    if commit:
        db.commit()
    logger.debug("session %s: stored chunk %s (%s samples)", session.id, chunk.seq, chunk.n_samples)
    return IngestResult(
        status="stored", seq=chunk.seq, checksum=checksum, session_n_samples=counters.n_samples
    )
