"""Whether a session's stored telemetry is whole: every tick from first to last once, seqs from 0,
agreeing with the controller's summary; the session checksum and the seal at the summary."""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Final

import sqlalchemy as sa
from sqlalchemy.orm import Session

from backend.models import TelemetryChunk, TrainingSession
from backend.telemetry.codec import (
    _YIELD_PER_CHUNKS,
    MAX_REPORTED_PROBLEMS,
    TelemetryCorruptError,
    decode_stored,
    session_checksum,
)

logger = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class ChunkMeta:
    """What a completeness check needs of a stored chunk (no payload)."""

    seq: int
    first_tick: int
    n_samples: int
    checksum: str

    @property
    def last_tick(self) -> int:
        return self.first_tick + self.n_samples - 1


@dataclass(frozen=True, slots=True)
class Expected:
    """What the controller's summary says it sent (each optional)."""

    first_tick: int | None = None
    last_tick: int | None = None
    n_samples: int | None = None


@dataclass(frozen=True, slots=True)
class Completeness:
    """Result of checking a session's chunks: coverage, gaps, overlaps and the session checksum.

    ``gaps`` and ``overlaps`` list up to ``MAX_REPORTED_PROBLEMS`` tick ranges ``(first, last)``,
    inclusive; ``n_gaps``/``n_overlaps`` count all of them, ``missing_ticks`` the ticks missing
    between the first and the last and ``missing_seqs`` the absent chunk numbers below the
    highest. ``problems`` says in words why the session is incomplete.
    ``deep`` says whether every chunk's payload was re-read and checked; ``corrupt_chunks``
    lists the seqs that failed.
    """

    n_chunks: int
    n_samples: int
    first_tick: int | None
    last_tick: int | None
    complete: bool
    checksum: str | None
    n_gaps: int = 0
    n_overlaps: int = 0
    missing_ticks: int = 0
    missing_seqs: int = 0
    gaps: tuple[tuple[int, int], ...] = ()
    overlaps: tuple[tuple[int, int], ...] = ()
    problems: tuple[str, ...] = field(default_factory=tuple)
    deep: bool = False
    corrupt_chunks: tuple[int, ...] = ()


def check_completeness(
    chunks: Sequence[ChunkMeta], expected: Expected | None = None
) -> Completeness:
    """Check that chunks in seq order cover first..last tick exactly once.

    Input: the session's chunk metadata (any order; sorted by seq here) and, optionally, what
    the controller reported. Output: :class:`Completeness`. No chunks is incomplete.
    """
    ordered = sorted(chunks, key=lambda chunk: chunk.seq)
    expected = expected or Expected()
    problems: list[str] = []
    if not ordered:
        return Completeness(
            n_chunks=0,
            n_samples=0,
            first_tick=None,
            last_tick=None,
            complete=False,
            checksum=None,
            problems=("no telemetry stored",),
        )
    gaps: list[tuple[int, int]] = []
    overlaps: list[tuple[int, int]] = []
    n_gaps = n_overlaps = missing = 0
    next_tick = ordered[0].first_tick
    for chunk in ordered:
        if chunk.first_tick > next_tick:
            n_gaps += 1
            missing += chunk.first_tick - next_tick
            if len(gaps) < MAX_REPORTED_PROBLEMS:
                gaps.append((next_tick, chunk.first_tick - 1))
        elif chunk.first_tick < next_tick:
            # In seq order a chunk must start where the previous one ended: starting earlier
            # means ticks sent twice (or chunks numbered out of tick order).
            n_overlaps += 1
            if len(overlaps) < MAX_REPORTED_PROBLEMS:
                overlaps.append((chunk.first_tick, min(next_tick - 1, chunk.last_tick)))
        next_tick = max(next_tick, chunk.last_tick + 1)
    first_tick = min(chunk.first_tick for chunk in ordered)
    last_tick = max(chunk.last_tick for chunk in ordered)
    n_samples = sum(chunk.n_samples for chunk in ordered)
    # The controller numbers a session's chunks from 0 without gaps, so a missing number is a
    # lost chunk even where the ticks happen to join up (e.g. the first chunk).
    missing_seqs = ordered[-1].seq + 1 - len(ordered)
    if missing_seqs:
        present = {chunk.seq for chunk in ordered}
        absent = [seq for seq in range(ordered[-1].seq + 1) if seq not in present]
        listed = ", ".join(str(seq) for seq in absent[:MAX_REPORTED_PROBLEMS])
        more = ", …" if len(absent) > MAX_REPORTED_PROBLEMS else ""
        problems.append(f"{missing_seqs} chunk seq(s) missing: {listed}{more}")
    if n_gaps:
        problems.append(f"{n_gaps} gap(s), {missing} tick(s) missing")
    if n_overlaps:
        problems.append(f"{n_overlaps} overlap(s) in seq order")
    if expected.first_tick is not None and expected.first_tick != first_tick:
        problems.append(
            f"first tick is {first_tick}, the controller reported {expected.first_tick}"
        )
    if expected.last_tick is not None and expected.last_tick != last_tick:
        problems.append(f"last tick is {last_tick}, the controller reported {expected.last_tick}")
    if expected.n_samples is not None and expected.n_samples != n_samples:
        problems.append(f"{n_samples} samples stored, the controller reported {expected.n_samples}")
    return Completeness(
        n_chunks=len(ordered),
        n_samples=n_samples,
        first_tick=first_tick,
        last_tick=last_tick,
        complete=not problems,
        checksum=session_checksum(chunk.checksum for chunk in ordered),
        n_gaps=n_gaps,
        n_overlaps=n_overlaps,
        missing_ticks=missing,
        missing_seqs=missing_seqs,
        gaps=tuple(gaps),
        overlaps=tuple(overlaps),
        problems=tuple(problems),
    )


def chunk_metas(*, db: Session, session_id: int) -> list[ChunkMeta]:
    """Metadata of every stored chunk of a session, in seq order (no payload is read)."""
    rows = db.execute(
        sa.select(
            TelemetryChunk.seq,
            TelemetryChunk.first_tick,
            TelemetryChunk.n_samples,
            TelemetryChunk.checksum,
        )
        .where(TelemetryChunk.session_id == session_id)
        .order_by(TelemetryChunk.seq)
    )
    return [
        ChunkMeta(
            seq=row.seq, first_tick=row.first_tick, n_samples=row.n_samples, checksum=row.checksum
        )
        for row in rows
    ]


SENT_KEY: Final = "telemetry_sent"
"""Key of the session summary holding what the controller says it sent (first/last tick, count)."""


def expected_from_summary(summary: Mapping[str, Any]) -> Expected:
    """What the controller's stored summary says it sent (see ``SENT_KEY``)."""
    sent = summary.get(SENT_KEY) or {}
    return Expected(
        first_tick=sent.get("first_tick"),
        last_tick=sent.get("last_tick"),
        n_samples=sent.get("n_samples"),
    )


def verify_session(
    *, db: Session, session_id: int, expected: Expected | None = None, deep: bool = False
) -> Completeness:
    """Check a session's telemetry for completeness and compute its checksum.

    Input: the session id; ``expected`` what the controller reported (None: nothing); ``deep``
    re-reads every chunk and re-verifies its checksum (streamed, memory bounded by a few
    chunks). Output: :class:`Completeness`; with ``deep``, corrupt chunks are listed in
    ``corrupt_chunks`` and make the session incomplete.
    """
    result = check_completeness(chunk_metas(db=db, session_id=session_id), expected)
    if not deep:
        return result
    corrupt: list[int] = []
    rows = db.execute(
        sa.select(
            TelemetryChunk.seq,
            TelemetryChunk.codec,
            TelemetryChunk.data,
            TelemetryChunk.n_samples,
            TelemetryChunk.checksum,
        )
        .where(TelemetryChunk.session_id == session_id)
        .order_by(TelemetryChunk.seq)
        .execution_options(yield_per=_YIELD_PER_CHUNKS)
    )
    try:
        for row in rows:
            try:
                decode_stored(
                    session_id=session_id,
                    seq=row.seq,
                    codec=row.codec,
                    data=row.data,
                    n_samples=row.n_samples,
                    checksum=row.checksum,
                )
            except TelemetryCorruptError as exc:
                logger.error("%s", exc)
                corrupt.append(row.seq)
    finally:
        # An abandoned server-side cursor (PostgreSQL) must be closed, not left to the GC.
        rows.close()
    if not corrupt:
        return replace(result, deep=True)
    return replace(
        result,
        deep=True,
        complete=False,
        corrupt_chunks=tuple(corrupt),
        problems=(*result.problems, f"{len(corrupt)} corrupt chunk(s): seq {corrupt[:10]}"),
    )


def seal_session(*, db: Session, session: TrainingSession, expected: Expected) -> Completeness:
    """Record the session's completeness and checksum on its row (flushed, not committed).

    The checksum is stored even when the telemetry is incomplete (it then covers what is
    stored); ``telemetry_complete`` says which. A complete session takes no new chunks.
    """
    result = verify_session(db=db, session_id=session.id, expected=expected)
    session.telemetry_complete = result.complete
    session.checksum = result.checksum
    db.flush()
    if not result.complete:
        logger.warning(
            "session %s telemetry incomplete: %s", session.id, "; ".join(result.problems)
        )
    return result
