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
    from the first to the last exactly once (no gap, no overlap), and — when the controller's
    summary stated them — the first tick, last tick and sample count agree.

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
import zlib
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Final

import numpy as np
import numpy.typing as npt

from controller.telemetry import COLUMN_NAMES, TELEMETRY_COLUMNS

logger = logging.getLogger(__name__)

CODEC_V1: Final = "zlib-columnar-v1"
ZLIB_LEVEL: Final = 6
MAX_CHUNK_SAMPLES: Final = 5000
"""Upper bound on one chunk's sample count (10 s at 500 Hz); the controller sends ~50."""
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
    """Base of the telemetry store's errors.

    ::

        TelemetryError
         ├── ChunkInvalidError (also ValueError)  a malformed chunk: names the field → 422
         ├── ChunkConflictError                   another payload already holds the seq/ticks → 409
         └── TelemetryCorruptError                stored data fails its checksum → 500
    """


class ChunkInvalidError(TelemetryError, ValueError):
    """An incoming chunk is malformed; ``field`` names the offending field (``columns.<name>``)."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


class ChunkConflictError(TelemetryError):
    """A chunk contradicts stored telemetry (same seq with other bytes, overlapping ticks,
    telemetry already sealed complete)."""


class TelemetryCorruptError(TelemetryError):
    """Stored telemetry no longer matches its checksum or cannot be decoded."""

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
    inclusive; ``n_gaps``/``n_overlaps`` count all of them and ``missing_ticks`` the ticks missing
    between the first and the last. ``problems`` says in words why the session is incomplete.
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
    gaps: tuple[tuple[int, int], ...] = ()
    overlaps: tuple[tuple[int, int], ...] = ()
    problems: tuple[str, ...] = field(default_factory=tuple)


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


def iter_rows(columns: Columns, names: Sequence[str]) -> Iterator[tuple[int | float, ...]]:
    """Rows (one tuple per sample) of Python ints/floats in the order of ``names``."""
    lists = [columns[name].tolist() for name in names]
    return zip(*lists, strict=True)
