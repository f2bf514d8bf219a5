"""A session's telemetry as Apache Parquet, for researchers (pandas, polars, R, DuckDB).

One row per sample in tick order, the columns of ``controller.telemetry.TELEMETRY_COLUMNS``
with their own types (``int64`` ticks, ``float64`` positions, speeds and forces, ``int32``
cycles), each field carrying its unit and description in the field metadata. The coded columns
are named categories (Arrow dictionaries): ``state`` (``controller.states.STATE_CODES``),
``phase`` (``PHASE_CODES``), and ``flag_names`` — the set bits of ``flags`` joined by ``+``
(``controller.robot.base.RobotFlags``; a supervisor bit without a name reads ``bit16`` …), with
the raw ``flags`` kept beside it. The file's key-value metadata holds the format, the session's
identifiers, its plan and parameters, and its telemetry checksum.

Written chunk by chunk: stored chunks are decoded one at a time and gathered into row groups of
at most :data:`ROW_GROUP_ROWS` samples, so memory stays bounded whatever the session's length;
:func:`iter_parquet` hands the file on as it is written (the footer comes last).
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Mapping
from typing import Any, Final

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.parquet as pq
from sqlalchemy.orm import Session

from backend.models import Robot, Subject, TrainingSession
from backend.telemetry_store import iter_samples
from controller.robot.base import RobotFlags
from controller.states import PHASE_CODES, STATE_CODES
from controller.telemetry import TELEMETRY_COLUMNS

__all__ = [
    "PARQUET_FORMAT",
    "ROW_GROUP_ROWS",
    "category_name",
    "flag_names",
    "iter_parquet",
    "parquet_filename",
    "parquet_schema",
    "session_metadata",
]

PARQUET_FORMAT: Final = "helrr-telemetry-parquet-v1"
ROW_GROUP_ROWS: Final = 65_536
"""Samples per row group (about 2 minutes at 500 Hz; a few MiB in memory)."""

_CATEGORY_COLUMNS: Final = {"state": STATE_CODES, "phase": PHASE_CODES}
_NUMPY_TO_ARROW: Final[Mapping[str, pa.DataType]] = {
    "<i8": pa.int64(), "<i4": pa.int32(), "<u4": pa.uint32(), "u1": pa.uint8(),
    "<f8": pa.float64(),
}  # fmt: skip


def _names_by_code(codes: Mapping[str, int]) -> list[str]:
    """Category names indexed by code (codes are 0..n-1 by construction; checked)."""
    names = sorted(codes, key=codes.__getitem__)
    if [codes[n] for n in names] != list(range(len(names))):
        raise RuntimeError(f"category codes must be 0..n-1, got {dict(codes)}")
    return names


def flag_names(flags: int) -> str:
    """The set bits of a ``flags`` value by name, joined with ``+`` ("" for none)."""
    parts = []
    for bit in range(32):
        if flags & (1 << bit):
            try:
                parts.append((RobotFlags(1 << bit).name or f"bit{bit}").lower())
            except ValueError:
                parts.append(f"bit{bit}")
    return "+".join(parts)


def parquet_schema(metadata: Mapping[str, str] | None = None) -> pa.Schema:
    """The file's schema: every telemetry column, ``flag_names`` after ``flags``."""
    fields = []
    for column in TELEMETRY_COLUMNS:
        meta = {"unit": column.unit, "description": column.description}
        if column.name in _CATEGORY_COLUMNS:
            meta["categories"] = json.dumps(_names_by_code(_CATEGORY_COLUMNS[column.name]))
            fields.append(pa.field(column.name, pa.dictionary(pa.int16(), pa.string()),
                                   nullable=False, metadata=meta))  # fmt: skip
            continue
        fields.append(pa.field(column.name, _NUMPY_TO_ARROW[column.dtype], nullable=False,
                               metadata=meta))  # fmt: skip
        if column.name == "flags":
            fields.append(pa.field(
                "flag_names", pa.dictionary(pa.int32(), pa.string()), nullable=False,
                metadata={"unit": "names", "description": "set bits of flags by name, '+'-joined"},
            ))  # fmt: skip
    return pa.schema(fields, metadata=dict(metadata or {}))


def category_name(codes: Mapping[str, int], code: int) -> str:
    """The name of a state or phase code; a code this version does not know reads ``code-N``
    (kept, never dropped)."""
    for name, value in codes.items():
        if value == code:
            return name
    return f"code-{code}"


def _category(values: npt.NDArray[np.generic], codes: Mapping[str, int]) -> pa.DictionaryArray:
    unique, inverse = np.unique(values, return_inverse=True)
    names = [category_name(codes, int(v)) for v in unique.tolist()]
    return pa.DictionaryArray.from_arrays(
        pa.array(inverse.astype(np.int16)), pa.array(names, pa.string())
    )


def _flag_category(flags: npt.NDArray[np.generic]) -> pa.DictionaryArray:
    values, inverse = np.unique(flags, return_inverse=True)
    names = [flag_names(int(v)) for v in values.tolist()]
    return pa.DictionaryArray.from_arrays(
        pa.array(inverse.astype(np.int32)), pa.array(names, pa.string())
    )


def _batch(block: Mapping[str, npt.NDArray[np.generic]], schema: pa.Schema) -> pa.RecordBatch:
    arrays: list[pa.Array] = []
    for field in schema:
        if field.name == "flag_names":
            arrays.append(_flag_category(block["flags"]))
        elif field.name in _CATEGORY_COLUMNS:
            arrays.append(_category(block[field.name], _CATEGORY_COLUMNS[field.name]))
        else:
            arrays.append(pa.array(block[field.name], type=field.type))
    return pa.RecordBatch.from_arrays(arrays, schema=schema)


def session_metadata(
    *, row: TrainingSession, subject: Subject, robot: Robot | None
) -> dict[str, str]:
    """The file's key-value metadata (every value a string; structured ones as JSON)."""
    return {
        "helrr.format": PARQUET_FORMAT,
        "helrr.session_id": str(row.id),
        "helrr.subject_code": subject.code,
        "helrr.robot": robot.name if robot is not None else "",
        "helrr.mode": row.mode,
        "helrr.direction": row.direction or "",
        "helrr.status": row.status,
        "helrr.synthetic": json.dumps(row.synthetic),
        "helrr.started_at": row.started_at.isoformat() if row.started_at else "",
        "helrr.ended_at": row.ended_at.isoformat() if row.ended_at else "",
        "helrr.trajectory": json.dumps(row.trajectory),
        "helrr.program": json.dumps(row.program),
        "helrr.params_at_start": json.dumps(row.params_at_start),
        "helrr.params_current": json.dumps(row.params_current),
        "helrr.n_samples": str(row.n_samples),
        "helrr.checksum": row.checksum or "",
        "helrr.checksum_definition": "sha256 of the chunk checksums (sha256 hex of each chunk's "
        "uncompressed column bytes) concatenated in seq order",
    }


class _Sink:
    """A write-only file for pyarrow whose bytes are taken as they come (no seek: streamable)."""

    def __init__(self) -> None:
        self._parts: list[bytes] = []
        self.closed = False

    def write(self, data: Any) -> int:
        self._parts.append(bytes(data))
        return len(data)

    def flush(self) -> None:
        """Nothing to flush: the caller takes the bytes."""

    def close(self) -> None:
        self.closed = True

    def take(self) -> bytes:
        data = b"".join(self._parts)
        self._parts.clear()
        return data


def _write_group(
    writer: pq.ParquetWriter, pending: list[Mapping[str, npt.NDArray[np.generic]]],
    schema: pa.Schema,
) -> None:
    """One row group of the blocks gathered so far (then forgotten): each column concatenated
    once, so the per-chunk cost is numpy's, not Arrow's."""
    names = pending[0].keys()
    merged = {name: np.concatenate([block[name] for block in pending]) for name in names}
    writer.write_batch(_batch(merged, schema), row_group_size=ROW_GROUP_ROWS)
    pending.clear()


def iter_parquet(
    *, db: Session, session_id: int, metadata: Mapping[str, str], compression: str = "zstd"
) -> Iterator[bytes]:
    """The session's telemetry as a Parquet file, in pieces of about a row group.

    Raises ``TelemetryCorruptError`` when a chunk fails its checksum (the caller verifies
    first, so this means storage changed under a running download).
    """
    schema = parquet_schema(metadata)
    sink = _Sink()
    writer = pq.ParquetWriter(pa.PythonFile(sink, mode="w"), schema, compression=compression)
    pending: list[Mapping[str, npt.NDArray[np.generic]]] = []
    rows = 0
    try:
        for block in iter_samples(db=db, session_id=session_id):
            pending.append(block)
            rows += len(block["tick"])
            if rows >= ROW_GROUP_ROWS:
                _write_group(writer, pending, schema)
                rows = 0
                yield sink.take()
        if pending:
            _write_group(writer, pending, schema)
    finally:
        writer.close()
    yield sink.take()


def parquet_filename(session_id: int) -> str:
    return f"session-{session_id}.parquet"
