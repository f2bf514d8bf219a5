"""The telemetry codec, checksums, chunk validation, completeness and range selection."""

from __future__ import annotations

import hashlib
import zlib

import numpy as np
import pytest
import sqlalchemy as sa
from sqlalchemy.orm import Session

from backend import telemetry_store as ts
from backend.errors import InvalidInput
from backend.models import TelemetryChunk
from controller.telemetry import COLUMN_NAMES, TELEMETRY_COLUMNS
from tests.backend.telemetry_data import make_chunk, sample_arrays
from tests.factories import make_session


def test_codec_round_trip_preserves_every_column_bit_for_bit() -> None:
    arrays = sample_arrays(1000, 50)
    arrays["mcf_raw_n"][3] = np.nan
    arrays["error_mm"][4] = np.inf
    chunk = ts.RawChunk(seq=0, first_tick=1000, n_samples=50, columns=ts.arrays_to_columns(arrays))
    raw = ts.validate_chunk(chunk)
    data = ts.encode_raw(raw)
    decoded = ts.decode_stored(
        session_id=1,
        seq=0,
        codec=ts.CODEC_V1,
        data=data,
        n_samples=50,
        checksum=ts.chunk_checksum(raw),
    )
    assert list(decoded) == list(COLUMN_NAMES)
    for column in TELEMETRY_COLUMNS:
        assert decoded[column.name].dtype == np.dtype(column.dtype)
        assert (
            decoded[column.name].tobytes()
            == np.asarray(arrays[column.name], dtype=column.dtype).tobytes()
        )


def test_raw_layout_is_columns_concatenated_in_layout_order() -> None:
    chunk = make_chunk(0, 0, 7)
    raw = ts.validate_chunk(chunk)
    assert raw == b"".join(chunk.columns[name] for name in COLUMN_NAMES)
    assert len(raw) == 7 * ts.SAMPLE_SIZE_BYTES
    assert zlib.decompress(ts.encode_raw(raw)) == raw


def test_chunk_checksum_is_sha256_of_uncompressed_bytes() -> None:
    raw = ts.validate_chunk(make_chunk(0, 0))
    assert ts.chunk_checksum(raw) == hashlib.sha256(raw).hexdigest()


def test_session_checksum_is_sha256_over_hex_checksums_in_order() -> None:
    a, b = "a" * 64, "b" * 64
    assert ts.session_checksum([a, b]) == hashlib.sha256((a + b).encode()).hexdigest()
    assert ts.session_checksum([a, b]) != ts.session_checksum([b, a])


def _with_column(chunk: ts.RawChunk, name: str, data: bytes | None) -> ts.RawChunk:
    columns = dict(chunk.columns)
    if data is None:
        del columns[name]
    else:
        columns[name] = data
    return ts.RawChunk(chunk.seq, chunk.first_tick, chunk.n_samples, columns)


def test_missing_column_is_named() -> None:
    with pytest.raises(ts.ChunkInvalidError, match=r"columns\.len2_mm: missing column") as info:
        ts.validate_chunk(_with_column(make_chunk(0, 0), "len2_mm", None))
    assert info.value.field == "columns.len2_mm"


def test_unknown_column_is_named() -> None:
    with pytest.raises(ts.ChunkInvalidError, match=r"columns\.torque_nm: unknown column"):
        ts.validate_chunk(_with_column(make_chunk(0, 0), "torque_nm", b"\0" * 400))


def test_short_column_is_named_with_sizes() -> None:
    chunk = make_chunk(0, 0, 10)
    short = chunk.columns["cycles"][:-1]
    with pytest.raises(ts.ChunkInvalidError, match=r"columns\.cycles: expected 40 bytes .* got 39"):
        ts.validate_chunk(_with_column(chunk, "cycles", short))


@pytest.mark.parametrize(("n_samples", "field"), [(0, "n_samples"), (4097, "n_samples")])
def test_sample_count_is_bounded(n_samples: int, field: str) -> None:
    chunk = ts.RawChunk(seq=0, first_tick=0, n_samples=n_samples, columns={})
    with pytest.raises(ts.ChunkInvalidError) as info:
        ts.validate_chunk(chunk)
    assert info.value.field == field


def test_largest_chunk_is_accepted() -> None:
    assert len(ts.validate_chunk(make_chunk(0, 0, ts.MAX_CHUNK_SAMPLES))) == (
        ts.MAX_CHUNK_SAMPLES * ts.SAMPLE_SIZE_BYTES
    )


@pytest.mark.parametrize(
    ("seq", "first_tick", "field"), [(-1, 0, "seq"), (2**31, 0, "seq"), (0, -5, "first_tick")]
)
def test_seq_and_first_tick_ranges(seq: int, first_tick: int, field: str) -> None:
    chunk = ts.RawChunk(seq=seq, first_tick=first_tick, n_samples=1, columns={})
    with pytest.raises(ts.ChunkInvalidError) as info:
        ts.validate_chunk(chunk)
    assert info.value.field == field


def test_ticks_must_be_contiguous_from_first_tick() -> None:
    arrays = sample_arrays(100, 10)
    arrays["tick"][6] = 200
    chunk = ts.RawChunk(0, 100, 10, ts.arrays_to_columns(arrays))
    message = r"columns\.tick: .*sample 6 is 200, expected 106"
    with pytest.raises(ts.ChunkInvalidError, match=message):
        ts.validate_chunk(chunk)
    shifted = ts.RawChunk(0, 101, 10, make_chunk(0, 100, 10).columns)
    with pytest.raises(ts.ChunkInvalidError, match=r"columns\.tick"):
        ts.validate_chunk(shifted)


def test_nan_samples_are_data_not_errors() -> None:
    arrays = sample_arrays(0, 5)
    arrays["pedal_x_mm"][:] = np.nan
    ts.validate_chunk(ts.RawChunk(0, 0, 5, ts.arrays_to_columns(arrays)))


def _stored(chunk: ts.RawChunk) -> tuple[bytes, str]:
    raw = ts.validate_chunk(chunk)
    return ts.encode_raw(raw), ts.chunk_checksum(raw)


def test_flipped_byte_in_stored_data_is_detected() -> None:
    data, checksum = _stored(make_chunk(3, 150))
    raw = bytearray(zlib.decompress(data))
    raw[123] ^= 0x01
    tampered = zlib.compress(bytes(raw))
    message = r"session 9, chunk seq 3.*checksum mismatch"
    with pytest.raises(ts.TelemetryCorruptError, match=message):
        ts.decode_stored(
            session_id=9, seq=3, codec=ts.CODEC_V1, data=tampered, n_samples=50, checksum=checksum
        )


def test_flipped_byte_in_compressed_stream_is_detected() -> None:
    data, checksum = _stored(make_chunk(3, 150))
    flipped = bytearray(data)
    flipped[len(flipped) // 2] ^= 0x40
    with pytest.raises(ts.TelemetryCorruptError, match=r"chunk seq 3"):
        ts.decode_stored(
            session_id=9,
            seq=3,
            codec=ts.CODEC_V1,
            data=bytes(flipped),
            n_samples=50,
            checksum=checksum,
        )


def test_unknown_codec_and_wrong_sample_count_are_corrupt() -> None:
    data, checksum = _stored(make_chunk(0, 0))
    with pytest.raises(ts.TelemetryCorruptError, match="unknown codec"):
        ts.decode_stored(
            session_id=1, seq=0, codec="lz4", data=data, n_samples=50, checksum=checksum
        )
    with pytest.raises(ts.TelemetryCorruptError, match="samples need"):
        ts.decode_stored(
            session_id=1, seq=0, codec=ts.CODEC_V1, data=data, n_samples=49, checksum=checksum
        )


def _meta(seq: int, first_tick: int, n_samples: int = 50) -> ts.ChunkMeta:
    return ts.ChunkMeta(seq=seq, first_tick=first_tick, n_samples=n_samples, checksum=f"{seq:064x}")


def test_contiguous_chunks_are_complete_in_any_arrival_order() -> None:
    chunks = [_meta(2, 100), _meta(0, 0), _meta(1, 50)]
    result = ts.check_completeness(chunks)
    assert result.complete
    assert (result.first_tick, result.last_tick, result.n_samples) == (0, 149, 150)
    assert result.checksum == ts.session_checksum(f"{i:064x}" for i in range(3))


def test_gap_is_reported_with_its_ticks() -> None:
    result = ts.check_completeness([_meta(0, 0), _meta(1, 50), _meta(3, 150)])
    assert not result.complete
    assert result.gaps == ((100, 149),)
    assert (result.n_gaps, result.missing_ticks, result.missing_seqs) == (1, 50, 1)
    assert "1 gap(s), 50 tick(s) missing" in result.problems
    assert "1 chunk seq(s) missing: 2" in result.problems


def test_missing_first_chunk_is_caught_by_its_seq() -> None:
    result = ts.check_completeness([_meta(1, 50), _meta(2, 100)])
    assert not result.complete
    assert result.n_gaps == 0
    assert result.problems == ("1 chunk seq(s) missing: 0",)


def test_overlap_and_out_of_tick_order_seq_are_reported() -> None:
    overlap = ts.check_completeness([_meta(0, 0), _meta(1, 40)])
    assert not overlap.complete
    assert overlap.overlaps == ((40, 49),)
    swapped = ts.check_completeness([_meta(0, 50), _meta(1, 0)])
    assert not swapped.complete
    assert swapped.n_overlaps == 1


def test_missing_tail_is_caught_only_through_the_controllers_report() -> None:
    chunks = [_meta(0, 0), _meta(1, 50)]
    assert ts.check_completeness(chunks).complete
    short = ts.check_completeness(chunks, ts.Expected(first_tick=0, last_tick=149, n_samples=150))
    assert not short.complete
    assert any("last tick is 99" in problem for problem in short.problems)
    assert any("100 samples stored" in problem for problem in short.problems)


def test_no_chunks_is_incomplete() -> None:
    result = ts.check_completeness([])
    assert not result.complete
    assert result.checksum is None


def test_many_gaps_are_counted_but_listed_boundedly() -> None:
    chunks = [_meta(i, 100 * i) for i in range(50)]
    result = ts.check_completeness(chunks)
    assert result.n_gaps == 49
    assert len(result.gaps) == ts.MAX_REPORTED_PROBLEMS
    sparse = ts.check_completeness([_meta(i, 50 * i) for i in range(0, 100, 2)])
    assert sparse.missing_seqs == 49
    assert any(problem.endswith(", …") for problem in sparse.problems)


def test_select_samples_range_and_decimation_use_the_tick_grid() -> None:
    columns = ts.split_raw(ts.validate_chunk(make_chunk(0, 100, 50)), 50)
    picked = ts.select_samples(
        columns, tick_from=105, tick_to=131, every=10, grid_origin=0, names=["tick", "t_s"]
    )
    assert list(picked) == ["tick", "t_s"]
    assert picked["tick"].tolist() == [110, 120, 130]
    assert picked["t_s"].tolist() == pytest.approx([0.22, 0.24, 0.26])
    everything = ts.select_samples(columns, tick_from=None, tick_to=None, every=1, grid_origin=0)
    assert everything["tick"].tolist() == list(range(100, 150))


@pytest.mark.parametrize(
    ("tick_from", "tick_to", "every", "origin"),
    [
        (None, None, 1, 0),
        (105, 131, 10, 0),
        (0, 10_000, 7, 3),
        (149, 149, 1, 0),
        (160, None, 1, 0),
        (None, 120, 3, 101),
    ],
)
def test_count_in_range_matches_select_samples(
    tick_from: int | None, tick_to: int | None, every: int, origin: int
) -> None:
    chunks = [make_chunk(i, 100 + 25 * i, 25) for i in range(3)]
    metas = [_meta(c.seq, c.first_tick, c.n_samples) for c in chunks]
    kept = sum(
        len(
            ts.select_samples(
                ts.split_raw(ts.validate_chunk(c), c.n_samples),
                tick_from=tick_from,
                tick_to=tick_to,
                every=every,
                grid_origin=origin,
            )["tick"]
        )
        for c in chunks
    )
    assert (
        ts.count_in_range(
            metas, tick_from=tick_from, tick_to=tick_to, every=every, grid_origin=origin
        )
        == kept
    )


def test_arrays_to_columns_names_a_missing_column() -> None:
    arrays = sample_arrays(0, 3)
    del arrays["flags"]
    with pytest.raises(ValueError, match=r"columns\.flags: missing"):
        ts.arrays_to_columns(arrays)


# --- On the database (SQLite and PostgreSQL) -----------------------------------------------


def _chunk_rows(db: Session, session_id: int) -> list[TelemetryChunk]:
    db.expire_all()
    return list(
        db.scalars(
            sa.select(TelemetryChunk)
            .where(TelemetryChunk.session_id == session_id)
            .order_by(TelemetryChunk.seq)
        )
    )


def test_ingest_stores_compressed_chunk_and_counts(db: Session) -> None:
    row = make_session(db, status="running")
    chunk = make_chunk(0, 1000)
    result = ts.ingest_chunk(db=db, session=row, chunk=chunk)
    assert (result.status, result.seq, result.session_n_samples) == ("stored", 0, 50)
    (stored,) = _chunk_rows(db, row.id)
    raw = ts.validate_chunk(chunk)
    assert stored.codec == ts.CODEC_V1
    assert zlib.decompress(stored.data) == raw
    assert stored.checksum == result.checksum == hashlib.sha256(raw).hexdigest()
    assert len(stored.data) < len(raw)
    ts.ingest_chunk(db=db, session=row, chunk=make_chunk(1, 1050, 30))
    db.refresh(row)
    assert (row.n_samples, row.first_tick, row.last_tick) == (80, 1000, 1079)


def test_same_chunk_twice_stores_once(db: Session) -> None:
    row = make_session(db, status="running")
    first = ts.ingest_chunk(db=db, session=row, chunk=make_chunk(0, 0))
    again = ts.ingest_chunk(db=db, session=row, chunk=make_chunk(0, 0))
    assert (first.status, again.status) == ("stored", "duplicate")
    assert again.checksum == first.checksum
    assert len(_chunk_rows(db, row.id)) == 1
    db.refresh(row)
    assert row.n_samples == 50


def test_different_payload_under_a_stored_seq_conflicts(db: Session) -> None:
    row = make_session(db, status="running")
    ts.ingest_chunk(db=db, session=row, chunk=make_chunk(0, 0))
    with pytest.raises(ts.ChunkConflictError, match="already stored with other data"):
        ts.ingest_chunk(db=db, session=row, chunk=make_chunk(0, 0, seed=7))
    with pytest.raises(ts.ChunkConflictError, match="already stored"):
        ts.ingest_chunk(db=db, session=row, chunk=make_chunk(0, 0, 49))
    assert [c.checksum for c in _chunk_rows(db, row.id)] == [
        ts.chunk_checksum(ts.validate_chunk(make_chunk(0, 0)))
    ]


def test_overlapping_ticks_under_a_new_seq_conflict(db: Session) -> None:
    row = make_session(db, status="running")
    ts.ingest_chunk(db=db, session=row, chunk=make_chunk(0, 100))
    ts.ingest_chunk(db=db, session=row, chunk=make_chunk(2, 200))
    for seq, first_tick in [(1, 149), (1, 60), (3, 240), (3, 120)]:
        with pytest.raises(ts.ChunkConflictError, match="overlaps stored chunk"):
            ts.ingest_chunk(db=db, session=row, chunk=make_chunk(seq, first_tick))
    ts.ingest_chunk(db=db, session=row, chunk=make_chunk(1, 150))
    ts.ingest_chunk(db=db, session=row, chunk=make_chunk(3, 50))
    assert ts.verify_session(db=db, session_id=row.id).n_overlaps == 1  # seq 3 before seq 0


def test_a_batch_is_judged_chunk_by_chunk_as_single_ingests_would_be(db: Session) -> None:
    row = make_session(db, status="running")
    ts.ingest_chunk(db=db, session=row, chunk=make_chunk(0, 100))
    ts.ingest_chunk(db=db, session=row, chunk=make_chunk(2, 200))
    bad_ticks = make_chunk(9, 900)
    bad_ticks = ts.RawChunk(seq=9, first_tick=901, n_samples=50, columns=bad_ticks.columns)
    batch = [
        make_chunk(0, 100),  # a resend: duplicate
        make_chunk(1, 149),  # overlaps stored chunk 0
        make_chunk(1, 150),  # fills the gap
        make_chunk(2, 200, seed=7),  # other data under a stored seq
        make_chunk(3, 250),
        make_chunk(4, 280),  # overlaps chunk 3 of this same batch
        make_chunk(3, 250),  # a resend within the batch
        bad_ticks,  # ticks do not start at first_tick
        make_chunk(5, 300),
    ]
    outcomes = ts.ingest_chunks(db=db, session=row, chunks=batch)
    db.commit()
    kinds = [o.status if isinstance(o, ts.IngestResult) else type(o).__name__ for o in outcomes]
    assert kinds == [
        "duplicate", "ChunkConflictError", "stored", "ChunkConflictError", "stored",
        "ChunkConflictError", "duplicate", "ChunkInvalidError", "stored",
    ]  # fmt: skip
    assert "overlaps stored chunk 0" in str(outcomes[1])
    assert "overlaps stored chunk 3" in str(outcomes[5])
    assert "already stored with other data" in str(outcomes[3])
    assert [c.seq for c in _chunk_rows(db, row.id)] == [0, 1, 2, 3, 5]
    db.refresh(row)
    assert (row.n_samples, row.first_tick, row.last_tick) == (250, 100, 349)
    check = ts.verify_session(db=db, session_id=row.id)
    assert (check.gaps, check.n_overlaps, check.problems) == ((), 0, ("1 chunk seq(s) missing: 4",))


def test_a_batch_of_a_sealed_session_re_seals_it(db: Session) -> None:
    row = make_session(db, status="running")
    ts.ingest_chunk(db=db, session=row, chunk=make_chunk(0, 0))
    row.summary = {ts.SENT_KEY: {"first_tick": 0, "last_tick": 149, "n_samples": 150}}
    db.commit()
    outcomes = ts.ingest_chunks(db=db, session=row, chunks=[make_chunk(1, 50), make_chunk(2, 100)])
    db.commit()
    assert [o.status for o in outcomes if isinstance(o, ts.IngestResult)] == ["stored"] * 2
    db.refresh(row)
    assert row.telemetry_complete is True
    assert row.checksum == ts.session_checksum([c.checksum for c in _chunk_rows(db, row.id)])


def test_planned_session_takes_no_telemetry(db: Session) -> None:
    row = make_session(db)
    with pytest.raises(ts.ChunkConflictError, match="planned"):
        ts.ingest_chunk(db=db, session=row, chunk=make_chunk(0, 0))


def test_gap_is_found_and_a_late_chunk_completes_the_sealed_record(db: Session) -> None:
    row = make_session(db, status="running")
    for seq in (0, 1, 3):
        ts.ingest_chunk(db=db, session=row, chunk=make_chunk(seq, 50 * seq))
    sent = ts.Expected(first_tick=0, last_tick=199, n_samples=200)
    row.summary = {ts.SENT_KEY: {"first_tick": 0, "last_tick": 199, "n_samples": 200}}
    result = ts.seal_session(db=db, session=row, expected=sent)
    db.commit()
    assert not result.complete
    assert result.gaps == ((100, 149),)
    assert row.telemetry_complete is False
    partial_checksum = row.checksum
    ts.ingest_chunk(db=db, session=row, chunk=make_chunk(2, 100))
    db.refresh(row)
    assert row.telemetry_complete is True
    assert row.checksum != partial_checksum
    checksums = [c.checksum for c in _chunk_rows(db, row.id)]
    assert row.checksum == ts.session_checksum(checksums)
    with pytest.raises(ts.ChunkConflictError, match="sealed"):
        ts.ingest_chunk(db=db, session=row, chunk=make_chunk(4, 200))
    assert ts.ingest_chunk(db=db, session=row, chunk=make_chunk(2, 100)).status == "duplicate"


def _flip_a_byte(db: Session, session_id: int, seq: int) -> None:
    stored = db.scalar(
        sa.select(TelemetryChunk).where(
            TelemetryChunk.session_id == session_id, TelemetryChunk.seq == seq
        )
    )
    assert stored is not None
    raw = bytearray(zlib.decompress(stored.data))
    raw[len(raw) // 3] ^= 0x10
    stored.data = zlib.compress(bytes(raw))
    db.commit()


def test_deep_verification_and_reads_detect_a_flipped_byte(db: Session) -> None:
    row = make_session(db, status="running")
    for seq in range(3):
        ts.ingest_chunk(db=db, session=row, chunk=make_chunk(seq, 50 * seq))
    assert ts.verify_session(db=db, session_id=row.id, deep=True).complete
    assert ts.check_intact(db=db, session_id=row.id) == 3
    _flip_a_byte(db, row.id, 1)
    shallow = ts.verify_session(db=db, session_id=row.id)
    assert shallow.complete  # metadata alone cannot see it
    deep = ts.verify_session(db=db, session_id=row.id, deep=True)
    assert not deep.complete
    assert deep.corrupt_chunks == (1,)
    with pytest.raises(ts.TelemetryCorruptError, match=rf"session {row.id}, chunk seq 1"):
        ts.check_intact(db=db, session_id=row.id)
    blocks = ts.iter_samples(db=db, session_id=row.id)
    assert next(blocks)["tick"][0] == 0
    with pytest.raises(ts.TelemetryCorruptError):
        next(blocks)


def test_iter_samples_streams_a_range_in_tick_order(db: Session) -> None:
    row = make_session(db, status="running")
    # Out of order, and more chunks than one fetch batch.
    for seq in reversed(range(40)):
        ts.ingest_chunk(db=db, session=row, chunk=make_chunk(seq, 10 * seq, 10))
    ticks = [int(t) for block in ts.iter_samples(db=db, session_id=row.id) for t in block["tick"]]
    assert ticks == list(range(400))
    window = [
        block["tick"].tolist()
        for block in ts.iter_samples(
            db=db, session_id=row.id, tick_from=95, tick_to=131, every=10, columns=["tick"]
        )
    ]
    assert window == [[95], [105], [115], [125]]
    assert list(ts.iter_samples(db=db, session_id=row.id, tick_from=400)) == []
    with pytest.raises(ValueError, match="unknown column"):
        list(ts.iter_samples(db=db, session_id=row.id, columns=["speed"]))


def test_read_window_bounds_and_decimates(db: Session) -> None:
    row = make_session(db, status="running")
    for seq in range(10):
        ts.ingest_chunk(db=db, session=row, chunk=make_chunk(seq, 50 * seq))
    window = ts.read_window(db=db, session_id=row.id, tick_from=None, tick_to=None, every=None,
                            columns=["tick"], max_samples=120)  # fmt: skip
    assert window.every == 5
    assert window.columns["tick"] == list(range(0, 500, 5))
    with pytest.raises(InvalidInput, match="every >= 5"):
        ts.read_window(db=db, session_id=row.id, tick_from=None, tick_to=None, every=2,
                       columns=None, max_samples=120)  # fmt: skip


def test_a_resend_is_recognised_even_beside_overlapping_chunks(db: Session) -> None:
    row = make_session(db, status="running")
    first = make_chunk(0, 0)
    ts.ingest_chunk(db=db, session=row, chunk=first)
    # What two racing requests could leave behind: a chunk overlapping seq 0's ticks.
    racer = make_chunk(1, 30)
    raw = ts.validate_chunk(racer)
    db.add(TelemetryChunk(session_id=row.id, seq=1, first_tick=30, n_samples=50,
                          codec=ts.CODEC_V1, data=ts.encode_raw(raw),
                          checksum=ts.chunk_checksum(raw)))  # fmt: skip
    db.commit()
    assert ts.ingest_chunk(db=db, session=row, chunk=first).status == "duplicate"
    with pytest.raises(ts.ChunkConflictError, match="overlaps"):
        ts.ingest_chunk(db=db, session=row, chunk=make_chunk(2, 40))
    assert ts.verify_session(db=db, session_id=row.id).n_overlaps == 1
