"""Telemetry chunks as bytes: the ``zlib-columnar-v1`` codec, checksums, validation of an
arriving chunk, and the errors of telemetry storage (format: ``backend.telemetry_store``)."""

from __future__ import annotations

import hashlib
import logging
import zlib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Final

import numpy as np
import numpy.typing as npt

from backend.errors import ApiError, Conflict, InvalidInput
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

_YIELD_PER_CHUNKS: Final = 16
"""Chunks fetched per round trip when streaming: bounds memory to a few hundred KiB."""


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


def inflate_verified(*, session_id: int, seq: int, codec: str, data: bytes, checksum: str) -> bytes:
    """Inflate a stored chunk and re-verify its checksum; returns its raw bytes (layout order).

    Raises :class:`TelemetryCorruptError` naming the session and chunk when the codec is unknown,
    the data does not inflate or the checksum differs.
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
    return raw


def decode_stored(
    *, session_id: int, seq: int, codec: str, data: bytes, n_samples: int, checksum: str
) -> Columns:
    """Inflate a stored chunk, re-verify its checksum and split it into column arrays.

    Raises :class:`TelemetryCorruptError` naming the session and chunk when the codec is unknown,
    the data does not inflate, the size is wrong or the checksum differs.
    """
    raw = inflate_verified(
        session_id=session_id, seq=seq, codec=codec, data=data, checksum=checksum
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
