"""Storing one arriving chunk, idempotently on (session, seq): a resend is a duplicate, another
payload under a stored seq or overlapping ticks a conflict."""

from __future__ import annotations

import logging
from collections.abc import Sequence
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
    ChunkInvalidError,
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
_CHUNK_META: Final = (
    TelemetryChunk.seq, TelemetryChunk.first_tick, TelemetryChunk.n_samples,
    TelemetryChunk.checksum,
)  # fmt: skip
_STARTING_IN: Final = sa.select(*_CHUNK_META).where(
    TelemetryChunk.session_id == sa.bindparam("session_id"),
    TelemetryChunk.first_tick.between(sa.bindparam("lo"), sa.bindparam("hi")),
)
_BEFORE: Final = (
    sa.select(*_CHUNK_META)
    .where(
        TelemetryChunk.session_id == sa.bindparam("session_id"),
        TelemetryChunk.first_tick < sa.bindparam("lo"),
    )
    .order_by(TelemetryChunk.first_tick.desc())
    .limit(1)
    .subquery()
)
_BY_SEQ: Final = sa.select(*_CHUNK_META).where(
    TelemetryChunk.session_id == sa.bindparam("session_id"),
    TelemetryChunk.seq.in_(sa.bindparam("seqs", expanding=True)),
)
_AROUND: Final = sa.union_all(_STARTING_IN, sa.select(*_BEFORE.c), _BY_SEQ)
"""Every stored chunk a batch spanning ticks lo..hi can meet: those starting inside the span,
the one starting last before it (stored chunks never overlap, so the only one that can reach
into the span from before), and those under the batch's seqs."""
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


def _stored_around(db: Session, session_id: int, chunks: Sequence[RawChunk]) -> list[ChunkMeta]:
    lo = min(chunk.first_tick for chunk in chunks)
    hi = max(chunk.first_tick + chunk.n_samples - 1 for chunk in chunks)
    rows = db.execute(
        _AROUND,
        {"session_id": session_id, "lo": lo, "hi": hi, "seqs": [chunk.seq for chunk in chunks]},
    ).all()
    unique = {row.seq: row for row in rows}  # a chunk may match two of the three parts
    return [
        ChunkMeta(seq=row.seq, first_tick=row.first_tick, n_samples=row.n_samples,
                  checksum=row.checksum)
        for row in unique.values()
    ]  # fmt: skip


def _neighbour_in(known: Sequence[ChunkMeta], last_tick: int) -> ChunkMeta | None:
    """Of chunks that never overlap, the one starting last at or before ``last_tick``: the only
    one that can overlap a chunk ending there (and a resend of a known chunk finds itself)."""
    best: ChunkMeta | None = None
    for meta in known:
        if meta.first_tick <= last_tick and (best is None or meta.first_tick > best.first_tick):
            best = meta
    return best


def ingest_chunks(
    *, db: Session, session: TrainingSession, chunks: Sequence[RawChunk]
) -> list[IngestResult | ChunkInvalidError | ChunkConflictError]:
    """Store several telemetry chunks of ``session`` in the caller's transaction (flushed, not
    committed), each judged exactly as :func:`ingest_chunk` judges it, in order — a chunk
    refused does not stop the others. The statements are per batch, not per chunk: one read of
    the stored chunks the batch can meet, one multi-row insert, one count update.

    Output: per chunk, its :class:`IngestResult` or the refusal (``ChunkInvalidError``,
    ``ChunkConflictError``), as a value. A seq taken concurrently by another transaction raises
    ``IntegrityError`` for the caller to roll back and retry (see :func:`ingest_chunk`).
    """
    outcomes: list[IngestResult | ChunkInvalidError | ChunkConflictError | None] = [None] * len(
        chunks
    )
    valid: list[tuple[int, RawChunk, bytes, str]] = []
    for index, chunk in enumerate(chunks):
        try:
            raw = validate_chunk(chunk)
        except ChunkInvalidError as exc:
            outcomes[index] = exc
            continue
        valid.append((index, chunk, raw, chunk_checksum(raw)))
    if valid:
        _store_valid(db, session, chunks, valid, outcomes)
    answered = [outcome for outcome in outcomes if outcome is not None]
    if len(answered) != len(chunks):
        raise RuntimeError("ingest_chunks left a chunk without an outcome")
    return answered


def _store_valid(
    db: Session,
    session: TrainingSession,
    chunks: Sequence[RawChunk],
    valid: list[tuple[int, RawChunk, bytes, str]],
    outcomes: list[IngestResult | ChunkInvalidError | ChunkConflictError | None],
) -> None:
    known = _stored_around(db, session.id, [chunk for _i, chunk, _r, _c in valid])
    by_seq = {meta.seq: meta for meta in known}
    rows: list[dict[str, object]] = []
    new: list[int] = []
    for index, chunk, raw, checksum in valid:
        try:
            meta = _judge(session, chunk, checksum, known, by_seq)
        except ChunkConflictError as exc:
            outcomes[index] = exc
            continue
        if isinstance(meta, IngestResult):
            outcomes[index] = meta
            continue
        known.append(meta)
        by_seq[meta.seq] = meta
        new.append(index)
        rows.append({
            "session_id": session.id, "seq": chunk.seq, "first_tick": chunk.first_tick,
            "n_samples": chunk.n_samples, "codec": CODEC_V1, "data": encode_raw(raw),
            "checksum": checksum, "received_at": utcnow(),
        })  # fmt: skip
    if not rows:
        return
    # One row as a plain statement: a one-row executemany costs a pipeline round of its own.
    db.execute(_INSERT_CHUNK, rows[0] if len(rows) == 1 else rows)
    stored = [chunks[index] for index in new]
    counters = db.execute(
        _COUNT_CHUNK,
        {
            "b_session_id": session.id,
            "b_n_samples": sum(chunk.n_samples for chunk in stored),
            "b_first_tick": min(chunk.first_tick for chunk in stored),
            "b_last_tick": max(chunk.first_tick + chunk.n_samples - 1 for chunk in stored),
        },
    ).one()
    for name in ("n_samples", "first_tick", "last_tick", "summary"):
        set_committed_value(session, name, getattr(counters, name))
    if counters.summary is not None:
        seal_session(db=db, session=session, expected=expected_from_summary(counters.summary))
    for index in new:
        chunk = chunks[index]
        outcomes[index] = IngestResult(
            status="stored", seq=chunk.seq, checksum=by_seq[chunk.seq].checksum,
            session_n_samples=counters.n_samples,
        )  # fmt: skip
    logger.debug("session %s: stored %s chunk(s)", session.id, len(rows))


def _judge(
    session: TrainingSession,
    chunk: RawChunk,
    checksum: str,
    known: Sequence[ChunkMeta],
    by_seq: dict[int, ChunkMeta],
) -> IngestResult | ChunkMeta:
    """A resend's outcome, or the new chunk's metadata when it may be stored; raises
    ``ChunkConflictError``."""
    last_tick = chunk.first_tick + chunk.n_samples - 1
    neighbour = _neighbour_in(known, last_tick)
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
    stored = by_seq.get(chunk.seq)
    if stored is not None:
        return _resend_outcome(session, chunk, checksum, stored)
    if neighbour is not None and neighbour.last_tick >= chunk.first_tick:
        raise ChunkConflictError(
            f"first_tick: chunk {chunk.seq} (ticks {chunk.first_tick}..{last_tick}) overlaps "
            f"stored chunk {neighbour.seq} (ticks {neighbour.first_tick}..{neighbour.last_tick})"
            f" of session {session.id}"
        )
    return ChunkMeta(
        seq=chunk.seq, first_tick=chunk.first_tick, n_samples=chunk.n_samples, checksum=checksum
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
    try:
        (outcome,) = ingest_chunks(db=db, session=session, chunks=[chunk])
    except IntegrityError:
        if not commit:
            raise
        # The seq was taken by a concurrent request: answer as a resend of what is stored.
        db.rollback()
        stored = _stored_meta(db, session.id, chunk.seq)
        if stored is None:
            raise
        return _resend_outcome(session, chunk, chunk_checksum(validate_chunk(chunk)), stored)
    if not isinstance(outcome, IngestResult):
        raise outcome
    if commit:
        db.commit()
    return outcome
