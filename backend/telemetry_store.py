"""Telemetry storage: chunk codec, checksums, idempotent ingest, completeness, streaming reads.

A session's telemetry is stored as chunks of ~50 consecutive samples (``telemetry_chunks``), never
one row per sample. The per-tick layout is ``controller.telemetry.TELEMETRY_COLUMNS``; a chunk
arrives as one little-endian byte string per column (``numpy.ndarray.tobytes`` of the listed
dtype).

Codec ``zlib-columnar-v1``
    *raw* = the column byte strings concatenated in ``TELEMETRY_COLUMNS`` order (column *i* holds
    ``n_samples * itemsize_i`` bytes); *data* = ``zlib.compress(raw, 6)``. Decoding inflates and
    splits *raw* back at the column boundaries.

Checksums
    A chunk's checksum is the SHA-256 hex digest of its *raw* bytes (uncompressed), computed on
    ingest and re-verified on every read, so a flipped byte in the stored data is detected. The
    session checksum is the SHA-256 hex digest of the chunk checksums (64 lowercase hex characters
    each) concatenated as ASCII in ``seq`` order; it is stored on the session when the robot's
    summary arrives. Reproduce it with::

        hashlib.sha256("".join(chunk_checksums_in_seq_order).encode("ascii")).hexdigest()

Completeness
    A session's telemetry is complete when its chunks, taken in ``seq`` order, cover every tick
    from the first to the last exactly once (no gap, no overlap), their seqs run from 0 without
    a missing number (the controller numbers them so), and — when the controller's summary
    stated them — the first tick, last tick and sample count agree.

Ingest is idempotent on ``(session_id, seq)``: the same chunk again is a "duplicate" and stores
nothing; a different payload under a stored ``seq`` is a conflict. A chunk whose ticks overlap a
stored chunk's is a conflict too, so stored telemetry never holds a tick twice.

Corrupt stored data (a checksum that no longer matches, data that no longer inflates) raises
:class:`TelemetryCorruptError`, which the API answers with **500** and a body naming the session and
chunk: the fault is the server's storage, not the client's request, and a client must never take
a silently repaired or truncated export for the record. Streaming exports verify every chunk
before the first byte is sent, and again as each chunk is streamed.
"""

from __future__ import annotations

import hashlib
import logging
import math
import zlib
from collections.abc import Generator, Iterable, Iterator, Mapping, Sequence
from contextlib import closing
from dataclasses import dataclass, field, replace
from typing import Any, Final, Literal

import numpy as np
import numpy.typing as npt
import sqlalchemy as sa
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session
from sqlalchemy.orm.attributes import set_committed_value

from backend.errors import ApiError, Conflict, InvalidInput
from backend.models import SessionStatus, TelemetryChunk, TrainingSession, utcnow
from controller.telemetry import COLUMN_NAMES, TELEMETRY_COLUMNS

logger = logging.getLogger(__name__)

CODEC_V1: Final = "zlib-columnar-v1"
ZLIB_LEVEL: Final = 6
MAX_CHUNK_SAMPLES: Final = 4096
"""Upper bound on one chunk's sample count (8 s at 500 Hz; the controller sends ~50): the largest
chunk, base64-encoded in JSON, still fits the default 1 MiB request body limit."""
MAX_SEQ: Final = 2**31 - 1
MAX_TICK: Final = 2**62
MAX_REPORTED_PROBLEMS: Final = 20
"""How many gaps/overlaps a verification lists by name (all are counted)."""

COLUMN_DTYPES: Final[dict[str, np.dtype[np.generic]]] = {
    column.name: np.dtype(column.dtype) for column in TELEMETRY_COLUMNS
}
SAMPLE_SIZE_BYTES: Final = sum(dtype.itemsize for dtype in COLUMN_DTYPES.values())
FLOAT_COLUMNS: Final[frozenset[str]] = frozenset(
    name for name, dtype in COLUMN_DTYPES.items() if dtype.kind == "f"
)

Columns = dict[str, npt.NDArray[np.generic]]


class TelemetryError(Exception):
    """Base of the telemetry store's errors; each is also the API error it becomes.

    ::

        TelemetryError
         ├── ChunkInvalidError (InvalidInput)  a malformed chunk, naming the field → 422
         ├── ChunkConflictError (Conflict)     the seq or ticks are taken by other data → 409
         └── TelemetryCorruptError (ApiError)  stored data fails its checksum → 500
    """


class ChunkInvalidError(TelemetryError, InvalidInput):
    """An incoming chunk is malformed; ``field`` names the offending field (``columns.<name>``)."""


class ChunkConflictError(TelemetryError, Conflict):
    """A chunk contradicts stored telemetry (same seq with other bytes, overlapping ticks,
    telemetry already sealed complete, a session not started)."""


class TelemetryCorruptError(TelemetryError, ApiError):
    """Stored telemetry no longer matches its checksum or cannot be decoded (HTTP 500)."""

    status_code = 500

    def __init__(self, session_id: int, seq: int, reason: str) -> None:
        super().__init__(
            f"telemetry of session {session_id}, chunk seq {seq}, is corrupt: {reason}"
        )
        self.session_id = session_id
        self.seq = seq
        self.reason = reason


@dataclass(frozen=True, slots=True)
class RawChunk:
    """A chunk as it arrives: per-column little-endian bytes of ``n_samples`` samples."""

    seq: int
    first_tick: int
    n_samples: int
    columns: Mapping[str, bytes]


def chunk_checksum(raw: bytes) -> str:
    """SHA-256 hex digest (64 lowercase characters) of a chunk's uncompressed column bytes."""
    return hashlib.sha256(raw).hexdigest()


def session_checksum(chunk_checksums: Iterable[str]) -> str:
    """SHA-256 hex digest over the chunk checksums (hex, ASCII) concatenated in seq order."""
    digest = hashlib.sha256()
    for checksum in chunk_checksums:
        digest.update(checksum.encode("ascii"))
    return digest.hexdigest()


def validate_chunk(chunk: RawChunk) -> bytes:
    """Check an incoming chunk and return its *raw* bytes (columns in layout order).

    Every column of ``TELEMETRY_COLUMNS`` must be present with exactly ``n_samples * itemsize``
    bytes, no other column may appear, ``1 <= n_samples <= MAX_CHUNK_SAMPLES``, and the ``tick``
    column must run contiguously from ``first_tick``. Non-finite floats are data and pass.
    Raises :class:`ChunkInvalidError` naming the field.
    """
    if not 0 <= chunk.seq <= MAX_SEQ:
        raise ChunkInvalidError("seq", f"must be in 0..{MAX_SEQ}, got {chunk.seq}")
    if not 0 <= chunk.first_tick <= MAX_TICK:
        raise ChunkInvalidError("first_tick", f"must be in 0..{MAX_TICK}, got {chunk.first_tick}")
    if not 1 <= chunk.n_samples <= MAX_CHUNK_SAMPLES:
        raise ChunkInvalidError(
            "n_samples", f"must be in 1..{MAX_CHUNK_SAMPLES}, got {chunk.n_samples}"
        )
    unknown = sorted(set(chunk.columns) - set(COLUMN_NAMES))
    if unknown:
        raise ChunkInvalidError(f"columns.{unknown[0]}", "unknown column")
    parts: list[bytes] = []
    for name, dtype in COLUMN_DTYPES.items():
        data = chunk.columns.get(name)
        if data is None:
            raise ChunkInvalidError(f"columns.{name}", "missing column")
        expected = chunk.n_samples * dtype.itemsize
        if len(data) != expected:
            raise ChunkInvalidError(
                f"columns.{name}",
                f"expected {expected} bytes ({chunk.n_samples} samples of {dtype.str}), "
                f"got {len(data)}",
            )
        parts.append(bytes(data))
    ticks = np.frombuffer(parts[COLUMN_NAMES.index("tick")], dtype=COLUMN_DTYPES["tick"])
    expected_ticks = np.arange(chunk.first_tick, chunk.first_tick + chunk.n_samples, dtype=np.int64)
    if not np.array_equal(ticks, expected_ticks):
        bad = int(np.flatnonzero(ticks != expected_ticks)[0])
        raise ChunkInvalidError(
            "columns.tick",
            f"ticks must run contiguously from first_tick {chunk.first_tick}: sample {bad} is "
            f"{int(ticks[bad])}, expected {chunk.first_tick + bad}",
        )
    return b"".join(parts)


def encode_raw(raw: bytes) -> bytes:
    """Compress a chunk's raw bytes with codec ``zlib-columnar-v1``."""
    return zlib.compress(raw, ZLIB_LEVEL)


def split_raw(raw: bytes, n_samples: int) -> Columns:
    """Split raw chunk bytes into one numpy array per column (read-only views, layout order).

    Raises ``ValueError`` when ``raw`` does not hold exactly ``n_samples`` samples.
    """
    if len(raw) != n_samples * SAMPLE_SIZE_BYTES:
        raise ValueError(
            f"raw chunk holds {len(raw)} bytes, {n_samples} samples need "
            f"{n_samples * SAMPLE_SIZE_BYTES}"
        )
    columns: Columns = {}
    offset = 0
    for name, dtype in COLUMN_DTYPES.items():
        columns[name] = np.frombuffer(raw, dtype=dtype, count=n_samples, offset=offset)
        offset += n_samples * dtype.itemsize
    return columns


def decode_stored(
    *, session_id: int, seq: int, codec: str, data: bytes, n_samples: int, checksum: str
) -> Columns:
    """Inflate a stored chunk, re-verify its checksum and split it into column arrays.

    Raises :class:`TelemetryCorruptError` naming the session and chunk when the codec is unknown,
    the data does not inflate, the size is wrong or the checksum differs.
    """
    if codec != CODEC_V1:
        raise TelemetryCorruptError(session_id, seq, f"unknown codec {codec!r}")
    try:
        raw = zlib.decompress(data)
    except zlib.error as exc:
        raise TelemetryCorruptError(session_id, seq, f"data does not inflate ({exc})") from exc
    actual = chunk_checksum(raw)
    if actual != checksum:
        raise TelemetryCorruptError(
            session_id, seq, f"checksum mismatch: stored {checksum}, computed {actual}"
        )
    try:
        return split_raw(raw, n_samples)
    except ValueError as exc:
        raise TelemetryCorruptError(session_id, seq, str(exc)) from exc


def arrays_to_columns(arrays: Mapping[str, npt.ArrayLike]) -> dict[str, bytes]:
    """Encode column arrays the way the controller's chunk builder does (little-endian bytes).

    Input: a value sequence per column name; output: ``{name: bytes}`` in layout order. Raises
    ``ValueError`` naming an unknown or missing column.
    """
    unknown = sorted(set(arrays) - set(COLUMN_NAMES))
    if unknown:
        raise ValueError(f"columns.{unknown[0]}: unknown column")
    encoded: dict[str, bytes] = {}
    for name, dtype in COLUMN_DTYPES.items():
        if name not in arrays:
            raise ValueError(f"columns.{name}: missing column")
        encoded[name] = np.asarray(arrays[name], dtype=dtype).tobytes()
    return encoded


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


def select_samples(
    columns: Columns,
    *,
    tick_from: int | None,
    tick_to: int | None,
    every: int,
    grid_origin: int,
    names: Sequence[str] | None = None,
) -> Columns:
    """Restrict one decoded chunk to ``tick_from..tick_to`` (inclusive) and every k-th tick.

    Decimation keeps the ticks with ``(tick - grid_origin) % every == 0``, so the kept samples do
    not depend on how the session was chunked. ``names`` selects and orders the columns (default:
    all, layout order). Returns views or small copies; may hold zero samples.
    """
    ticks = columns["tick"].astype(np.int64, copy=False)
    mask = np.ones(ticks.shape, dtype=bool)
    if tick_from is not None:
        mask &= ticks >= tick_from
    if tick_to is not None:
        mask &= ticks <= tick_to
    if every > 1:
        mask &= (ticks - grid_origin) % every == 0
    wanted = names if names is not None else COLUMN_NAMES
    if bool(mask.all()):
        return {name: columns[name] for name in wanted}
    return {name: columns[name][mask] for name in wanted}


def count_in_range(
    chunks: Iterable[ChunkMeta],
    *,
    tick_from: int | None,
    tick_to: int | None,
    every: int,
    grid_origin: int,
) -> int:
    """Number of samples :func:`select_samples` would keep over these chunks (from metadata)."""
    total = 0
    for chunk in chunks:
        lo = chunk.first_tick if tick_from is None else max(chunk.first_tick, tick_from)
        hi = chunk.last_tick if tick_to is None else min(chunk.last_tick, tick_to)
        if hi < lo:
            continue
        total += _grid_points(lo, hi, every, grid_origin)
    return total


def _grid_points(lo: int, hi: int, every: int, origin: int) -> int:
    """Count ticks t in lo..hi with (t - origin) % every == 0."""
    first = lo + (-(lo - origin)) % every
    if first > hi:
        return 0
    return (hi - first) // every + 1


# --- Storage -------------------------------------------------------------------------------

INGESTABLE_STATUSES: Final[frozenset[SessionStatus]] = frozenset(
    {"running", "paused", "completed", "aborted", "fault"}
)
"""A planned session takes no telemetry; an ended one still does (journal resends)."""
_YIELD_PER_CHUNKS: Final = 16
"""Chunks fetched per round trip when streaming: bounds memory to a few hundred KiB."""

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


def _grid_origin(db: Session, session_id: int, tick_from: int | None) -> int | None:
    if tick_from is not None:
        return tick_from
    first: int | None = db.scalar(
        sa.select(sa.func.min(TelemetryChunk.first_tick)).where(
            TelemetryChunk.session_id == session_id
        )
    )
    return first


def iter_chunks(
    *, db: Session, session_id: int, tick_from: int | None = None, tick_to: int | None = None
) -> Generator[tuple[ChunkMeta, Columns], None, None]:
    """Stream the chunks that hold ticks in ``tick_from..tick_to`` (inclusive), in tick order.

    Each chunk is fetched, inflated and checksum-verified as it is reached, a few at a time, so
    memory is bounded by the chunk size whatever the session length.

    Raises:
        TelemetryCorruptError: on the first chunk that fails its checksum.
    """
    query = sa.select(
        TelemetryChunk.seq,
        TelemetryChunk.first_tick,
        TelemetryChunk.n_samples,
        TelemetryChunk.codec,
        TelemetryChunk.data,
        TelemetryChunk.checksum,
    ).where(TelemetryChunk.session_id == session_id)
    if tick_from is not None:
        # The first condition is the exact one; the second lets the (session, first_tick)
        # index bound the scan, since no chunk is longer than MAX_CHUNK_SAMPLES.
        query = query.where(
            TelemetryChunk.first_tick + TelemetryChunk.n_samples > tick_from,
            TelemetryChunk.first_tick > tick_from - MAX_CHUNK_SAMPLES,
        )
    if tick_to is not None:
        query = query.where(TelemetryChunk.first_tick <= tick_to)
    rows = db.execute(
        query.order_by(TelemetryChunk.first_tick).execution_options(yield_per=_YIELD_PER_CHUNKS)
    )
    try:
        for row in rows:
            meta = ChunkMeta(
                seq=row.seq,
                first_tick=row.first_tick,
                n_samples=row.n_samples,
                checksum=row.checksum,
            )
            columns = decode_stored(
                session_id=session_id,
                seq=row.seq,
                codec=row.codec,
                data=row.data,
                n_samples=row.n_samples,
                checksum=row.checksum,
            )
            yield meta, columns
    finally:
        # Also when the consumer stops early (an aborted download) or a chunk is corrupt.
        rows.close()


def iter_samples(
    *,
    db: Session,
    session_id: int,
    tick_from: int | None = None,
    tick_to: int | None = None,
    every: int = 1,
    columns: Sequence[str] | None = None,
) -> Iterator[Columns]:
    """Stream a session's samples chunk by chunk: ticks ``tick_from..tick_to`` (inclusive,
    None = open), every ``every``-th tick on the grid anchored at ``tick_from`` (or the
    session's first tick), the named ``columns`` (default all, layout order).

    Yields one non-empty block of column arrays per stored chunk touched.

    Raises:
        ValueError: ``every`` < 1 or an unknown column name.
        TelemetryCorruptError: a stored chunk fails its checksum.
    """
    if every < 1:
        raise ValueError(f"every: must be at least 1, got {every}")
    names = check_column_names(columns)
    origin = _grid_origin(db, session_id, tick_from)
    if origin is None:
        return
    with closing(
        iter_chunks(db=db, session_id=session_id, tick_from=tick_from, tick_to=tick_to)
    ) as chunks:
        for _meta, chunk in chunks:
            block = select_samples(
                chunk,
                tick_from=tick_from,
                tick_to=tick_to,
                every=every,
                grid_origin=origin,
                names=names,
            )
            if len(block[names[0]]):
                yield block


def check_column_names(columns: Sequence[str] | None) -> tuple[str, ...]:
    """Validated column selection (default: all in layout order); raises ``ValueError``
    naming an unknown column or a repeated one."""
    if columns is None:
        return COLUMN_NAMES
    seen: set[str] = set()
    for name in columns:
        if name not in COLUMN_DTYPES:
            raise ValueError(f"columns: unknown column {name!r}")
        if name in seen:
            raise ValueError(f"columns: {name!r} is listed twice")
        seen.add(name)
    if not seen:
        raise ValueError("columns: name at least one column")
    return tuple(columns)


@dataclass(frozen=True, slots=True)
class SampleWindow:
    """A bounded, decimated read of telemetry, as JSON-ready lists (non-finite floats → None)."""

    tick_from: int | None
    tick_to: int | None
    every: int
    n_samples: int
    columns: dict[str, list[float | int | None]]


def read_window(
    *,
    db: Session,
    session_id: int,
    tick_from: int | None,
    tick_to: int | None,
    every: int | None,
    columns: Sequence[str] | None,
    max_samples: int,
) -> SampleWindow:
    """Read at most ``max_samples`` samples of a session into lists.

    ``every=None`` picks the smallest decimation that fits ``max_samples``; an explicit
    ``every`` that would return more raises. The count is computed from chunk metadata before
    any payload is read.

    Raises:
        InvalidInput: naming ``every``, ``from_tick``/``to_tick`` or ``columns``.
        TelemetryCorruptError: a stored chunk fails its checksum.
    """
    if tick_from is not None and tick_to is not None and tick_to < tick_from:
        raise InvalidInput("to_tick", f"must not be before from_tick ({tick_from})")
    try:
        names = check_column_names(columns)
    except ValueError as exc:
        raise InvalidInput("columns", str(exc).removeprefix("columns: ")) from exc
    metas = chunk_metas(db=db, session_id=session_id)
    origin = (
        tick_from if tick_from is not None else min((meta.first_tick for meta in metas), default=0)
    )
    available = count_in_range(
        metas, tick_from=tick_from, tick_to=tick_to, every=1, grid_origin=origin
    )
    if every is None:
        every = max(1, -(-available // max_samples))
    if every < 1:
        raise InvalidInput("every", "must be at least 1")
    n_samples = count_in_range(
        metas, tick_from=tick_from, tick_to=tick_to, every=every, grid_origin=origin
    )
    if n_samples > max_samples:
        needed = -(-available // max_samples)
        raise InvalidInput(
            "every",
            f"{n_samples} samples requested, at most {max_samples} per request: use every >= "
            f"{needed} or a narrower from_tick/to_tick range",
        )
    lists: dict[str, list[float | int | None]] = {name: [] for name in names}
    for block in iter_samples(
        db=db,
        session_id=session_id,
        tick_from=tick_from,
        tick_to=tick_to,
        every=every,
        columns=names,
    ):
        for name in names:
            lists[name].extend(_json_values(name, block[name]))
    return SampleWindow(
        tick_from=tick_from, tick_to=tick_to, every=every, n_samples=n_samples, columns=lists
    )


def _json_values(name: str, values: npt.NDArray[np.generic]) -> list[float | int | None]:
    items: list[float | int | None] = values.tolist()
    if name in FLOAT_COLUMNS and not bool(np.isfinite(values).all()):
        # JSON has no NaN or infinity; a non-finite sample is sent as null.
        return [None if value is None or not math.isfinite(value) else value for value in items]
    return items


def check_intact(*, db: Session, session_id: int) -> int:
    """Re-verify every stored chunk of a session (streamed); returns the number of chunks.

    Exports call this before sending their first byte, so corrupt data fails the request
    with a clear error instead of a truncated download.

    Raises:
        TelemetryCorruptError: on the first chunk that fails, naming it and why.
    """
    n_chunks = 0
    for _meta, _columns in iter_chunks(db=db, session_id=session_id):
        n_chunks += 1
    return n_chunks
