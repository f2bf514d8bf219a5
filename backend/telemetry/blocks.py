"""A session's whole telemetry in large blocks of column arrays, for the exports.

``iter_samples`` yields one block per stored chunk (50 samples from a 500 Hz controller): right
for windows and charts, but a 10-minute session's CSV then splits 6,000 chunks into 29 column
arrays each and joins them again, 174,000 small numpy calls that cost more than the inflating.
Here the chunks' raw bytes are gathered first and split once per block: consecutive chunks of
the same length are one ``(chunks, bytes)`` matrix, and each column is one slice of it. Every
chunk is still inflated and checksum-verified on its own as it is reached, so a corrupt chunk
is named exactly as ``iter_samples`` names it.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from itertools import groupby
from typing import Final

import numpy as np
import sqlalchemy as sa
from sqlalchemy.orm import Session

from backend.models import TelemetryChunk
from backend.telemetry.codec import (
    _YIELD_PER_CHUNKS,
    COLUMN_DTYPES,
    SAMPLE_SIZE_BYTES,
    Columns,
    TelemetryCorruptError,
    inflate_verified,
)

__all__ = ["iter_blocks"]

_OFFSETS: Final[dict[str, tuple[int, int]]] = {}
"""Column → (bytes per sample before it in a chunk's layout, its item size)."""
_before = 0
for _name, _dtype in COLUMN_DTYPES.items():
    _OFFSETS[_name] = (_before, _dtype.itemsize)
    _before += _dtype.itemsize
del _before, _name, _dtype


def iter_blocks(
    *, db: Session, session_id: int, names: Sequence[str], block_rows: int
) -> Iterator[Columns]:
    """The session's samples in tick order, in blocks of whole chunks holding at least
    ``block_rows`` samples (the last block fewer), as contiguous arrays of the ``names``
    columns (validated by the caller, e.g. ``check_column_names``).

    Raises:
        TelemetryCorruptError: on the first chunk that fails its checksum or its size (the
            blocks before it have been yielded).
    """
    query = (
        sa.select(
            TelemetryChunk.seq,
            TelemetryChunk.n_samples,
            TelemetryChunk.codec,
            TelemetryChunk.data,
            TelemetryChunk.checksum,
        )
        .where(TelemetryChunk.session_id == session_id)
        .order_by(TelemetryChunk.first_tick)
        .execution_options(yield_per=_YIELD_PER_CHUNKS)
    )
    rows = db.execute(query)
    try:
        pending: list[tuple[int, bytes]] = []
        pending_rows = 0
        for row in rows:
            raw = inflate_verified(
                session_id=session_id, seq=row.seq, codec=row.codec, data=row.data,
                checksum=row.checksum,
            )  # fmt: skip
            if len(raw) != row.n_samples * SAMPLE_SIZE_BYTES:
                raise TelemetryCorruptError(
                    session_id, row.seq,
                    f"raw chunk holds {len(raw)} bytes, {row.n_samples} samples need "
                    f"{row.n_samples * SAMPLE_SIZE_BYTES}",
                )  # fmt: skip
            pending.append((row.n_samples, raw))
            pending_rows += row.n_samples
            if pending_rows >= block_rows:
                yield _split(pending, names)
                pending = []
                pending_rows = 0
        if pending:
            yield _split(pending, names)
    finally:
        # Also when the consumer stops early (an aborted download) or a chunk is corrupt.
        rows.close()


def _split(chunks: list[tuple[int, bytes]], names: Sequence[str]) -> Columns:
    """One array per column over ``chunks`` (samples per chunk, raw bytes), in order."""
    runs: list[Columns] = []
    for n, group in groupby(chunks, key=lambda chunk: chunk[0]):
        raws = [raw for _, raw in group]
        matrix = np.frombuffer(b"".join(raws), dtype=np.uint8).reshape(len(raws), -1)
        run: Columns = {}
        for name in names:
            before, size = _OFFSETS[name]
            part = matrix[:, n * before : n * (before + size)]
            run[name] = np.ascontiguousarray(part).view(COLUMN_DTYPES[name]).reshape(-1)
        runs.append(run)
    if len(runs) == 1:
        return runs[0]
    return {name: np.concatenate([run[name] for run in runs]) for name in names}
