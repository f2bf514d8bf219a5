"""Reading stored telemetry back: chunk by chunk (exports), as decimated windows (the API's
reads and charts), and the re-verification of a session before an export streams."""

from __future__ import annotations

import logging
import math
from collections.abc import Generator, Iterable, Iterator, Sequence
from contextlib import closing
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import sqlalchemy as sa
from sqlalchemy.orm import Session

from backend.errors import InvalidInput
from backend.models import TelemetryChunk
from backend.telemetry.codec import (
    _YIELD_PER_CHUNKS,
    COLUMN_DTYPES,
    FLOAT_COLUMNS,
    MAX_CHUNK_SAMPLES,
    Columns,
    decode_stored,
)
from backend.telemetry.completeness import (
    ChunkMeta,
    chunk_metas,
)
from controller.telemetry import COLUMN_NAMES

logger = logging.getLogger(__name__)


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
