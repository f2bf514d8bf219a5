"""Telemetry storage: chunk codec, checksums, idempotent ingest, completeness, streaming reads —
the format and its rules here, the code in ``backend.telemetry`` (one module per job), whose
names this module hands on.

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

from backend.telemetry.codec import (
    CODEC_V1,
    COLUMN_DTYPES,
    FLOAT_COLUMNS,
    MAX_CHUNK_SAMPLES,
    MAX_REPORTED_PROBLEMS,
    MAX_SEQ,
    MAX_TICK,
    SAMPLE_SIZE_BYTES,
    ZLIB_LEVEL,
    ChunkConflictError,
    ChunkInvalidError,
    Columns,
    RawChunk,
    TelemetryCorruptError,
    TelemetryError,
    arrays_to_columns,
    chunk_checksum,
    decode_stored,
    encode_raw,
    session_checksum,
    split_raw,
    validate_chunk,
)
from backend.telemetry.completeness import (
    SENT_KEY,
    ChunkMeta,
    Completeness,
    Expected,
    check_completeness,
    chunk_metas,
    expected_from_summary,
    seal_session,
    verify_session,
)
from backend.telemetry.reads import (
    SampleWindow,
    check_column_names,
    check_intact,
    count_in_range,
    iter_chunks,
    iter_samples,
    read_window,
    select_samples,
)
from backend.telemetry.store import (
    INGESTABLE_STATUSES,
    IngestResult,
    IngestStatus,
    ingest_chunk,
    ingest_chunks,
)

__all__ = [
    "CODEC_V1",
    "COLUMN_DTYPES",
    "FLOAT_COLUMNS",
    "INGESTABLE_STATUSES",
    "MAX_CHUNK_SAMPLES",
    "MAX_REPORTED_PROBLEMS",
    "MAX_SEQ",
    "MAX_TICK",
    "SAMPLE_SIZE_BYTES",
    "SENT_KEY",
    "ZLIB_LEVEL",
    "ChunkConflictError",
    "ChunkInvalidError",
    "ChunkMeta",
    "Columns",
    "Completeness",
    "Expected",
    "IngestResult",
    "IngestStatus",
    "RawChunk",
    "SampleWindow",
    "TelemetryCorruptError",
    "TelemetryError",
    "arrays_to_columns",
    "check_column_names",
    "check_completeness",
    "check_intact",
    "chunk_checksum",
    "chunk_metas",
    "count_in_range",
    "decode_stored",
    "encode_raw",
    "expected_from_summary",
    "ingest_chunk",
    "ingest_chunks",
    "iter_chunks",
    "iter_samples",
    "read_window",
    "seal_session",
    "select_samples",
    "session_checksum",
    "split_raw",
    "validate_chunk",
    "verify_session",
]
