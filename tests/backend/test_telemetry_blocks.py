"""``backend.telemetry.blocks.iter_blocks``: the exports' large blocks hold exactly what
``iter_samples`` yields chunk by chunk, whatever the chunks' lengths, and a corrupt chunk is
named as it is reached."""

from __future__ import annotations

import numpy as np
import pytest
import sqlalchemy as sa
from sqlalchemy.orm import Session

from backend.models import TelemetryChunk
from backend.telemetry.blocks import iter_blocks
from backend.telemetry_store import (
    RawChunk,
    TelemetryCorruptError,
    arrays_to_columns,
    ingest_chunk,
    iter_samples,
)
from controller.telemetry import COLUMN_NAMES
from tests.backend.telemetry_data import sample_arrays
from tests.factories import make_session

# Chunks of unequal length (a controller flushes a short chunk at a pause or at the end).
LENGTHS = (50, 50, 50, 7, 50, 50, 1, 33, 50, 50, 50, 12)


def _store(db: Session, lengths: tuple[int, ...]) -> int:
    row = make_session(db, status="running")
    first = 0
    for seq, n in enumerate(lengths):
        arrays = sample_arrays(first, n, seed=seq)
        if seq == 2:
            arrays["mcf_raw_n"][5] = np.nan
        ingest_chunk(db=db, session=row, chunk=RawChunk(seq, first, n, arrays_to_columns(arrays)))
        first += n
    db.commit()
    return row.id


def _joined(blocks: list[dict[str, np.ndarray]], name: str) -> np.ndarray:
    return np.concatenate([block[name] for block in blocks])


@pytest.mark.parametrize("block_rows", [1, 60, 120, 10_000])
def test_blocks_hold_the_samples_of_iter_samples_bit_for_bit(db: Session, block_rows: int) -> None:
    session_id = _store(db, LENGTHS)
    expected = list(iter_samples(db=db, session_id=session_id))
    blocks = list(iter_blocks(db=db, session_id=session_id, names=COLUMN_NAMES,
                              block_rows=block_rows))  # fmt: skip
    for name in COLUMN_NAMES:
        got, want = _joined(blocks, name), _joined(expected, name)
        assert got.dtype == want.dtype, name
        assert got.tobytes() == want.tobytes(), name
        assert all(block[name].flags.c_contiguous for block in blocks)
    # Whole chunks per block, each at least block_rows except the last.
    sizes = [len(block["tick"]) for block in blocks]
    assert sum(sizes) == sum(LENGTHS)
    assert all(size >= min(block_rows, sum(LENGTHS)) for size in sizes[:-1])


def test_blocks_give_the_named_columns_in_their_order(db: Session) -> None:
    session_id = _store(db, (50, 50, 20))
    (block,) = iter_blocks(db=db, session_id=session_id, names=("error_mm", "tick"),
                           block_rows=500)  # fmt: skip
    assert list(block) == ["error_mm", "tick"]
    assert block["tick"].tolist() == list(range(120))


def test_a_corrupt_chunk_is_named_after_the_blocks_before_it(db: Session) -> None:
    session_id = _store(db, (50,) * 6)
    db.execute(
        sa.update(TelemetryChunk)
        .where(TelemetryChunk.session_id == session_id, TelemetryChunk.seq == 4)
        .values(checksum="0" * 64)
    )
    db.commit()
    seen: list[int] = []
    with pytest.raises(TelemetryCorruptError) as caught:
        for block in iter_blocks(db=db, session_id=session_id, names=COLUMN_NAMES,
                                 block_rows=100):  # fmt: skip
            seen.extend(block["tick"].tolist())
    assert caught.value.seq == 4
    assert seen == list(range(200))  # chunks 0–3: two whole blocks, then the error


def test_a_session_without_telemetry_has_no_blocks(db: Session) -> None:
    row = make_session(db, status="completed")
    assert list(iter_blocks(db=db, session_id=row.id, names=COLUMN_NAMES, block_rows=10)) == []
