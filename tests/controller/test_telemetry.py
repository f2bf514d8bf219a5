from __future__ import annotations

import asyncio

import numpy as np
import pytest

from controller.telemetry import (
    COLUMN_NAMES,
    TELEMETRY_COLUMNS,
    BoundedQueue,
    TelemetryBuffer,
    TelemetryChunk,
    TelemetryError,
)


def sample(tick: int) -> tuple[float | int, ...]:
    """A sample whose every column is a distinct function of the tick."""
    values: list[float | int] = []
    for i, column in enumerate(TELEMETRY_COLUMNS):
        if column.name == "tick":
            values.append(tick)
        elif column.dtype == "u1":
            values.append((tick + i) % 7)
        elif column.dtype in ("<u4", "<i4"):
            values.append(tick * 3 + i)
        else:
            values.append(tick * 0.5 + i * 1e-3 - 100.0)
    return tuple(values)


def write(buffer: TelemetryBuffer, ticks: range) -> None:
    for tick in ticks:
        buffer.append(*sample(tick))  # type: ignore[arg-type]


def test_full_chunks_are_published_in_order_with_seq_and_first_tick() -> None:
    buffer = TelemetryBuffer(chunk_samples=50)
    buffer.begin("s-1")
    write(buffer, range(120))
    chunks = buffer.record.drain()
    assert [(c.seq, c.first_tick, c.n_samples) for c in chunks] == [(0, 0, 50), (1, 50, 50)]
    assert buffer.pending_samples == 20
    last = buffer.end()
    assert last is not None and (last.seq, last.first_tick, last.n_samples) == (2, 100, 20)
    assert last.last_tick == 119
    assert buffer.session_id is None
    assert buffer.end() is None
    assert buffer.samples_written == 120


def test_columns_round_trip_exactly_as_little_endian_layout_dtypes() -> None:
    buffer = TelemetryBuffer(chunk_samples=10)
    buffer.begin("s-2")
    write(buffer, range(10))
    (chunk,) = buffer.record.drain()
    arrays = chunk.to_arrays()
    assert tuple(arrays) == COLUMN_NAMES
    expected = np.array([sample(t) for t in range(10)], dtype=object)
    for i, column in enumerate(TELEMETRY_COLUMNS):
        want = np.asarray(expected[:, i].astype(float)).astype(column.dtype)
        assert arrays[column.name].dtype == np.dtype(column.dtype)
        np.testing.assert_array_equal(arrays[column.name], want)
        assert chunk.columns[column.name] == want.astype(np.dtype(column.dtype)).tobytes()
    rebuilt = TelemetryChunk.from_arrays("s-2", 0, 0, arrays)
    assert rebuilt == chunk


def test_chunk_matches_the_backend_ingest_contract() -> None:
    from backend.telemetry_store import RawChunk, split_raw, validate_chunk

    buffer = TelemetryBuffer(chunk_samples=25)
    buffer.begin("s-3")
    write(buffer, range(40, 65))
    (chunk,) = buffer.record.drain()
    raw = validate_chunk(RawChunk(chunk.seq, chunk.first_tick, chunk.n_samples, chunk.columns))
    stored = split_raw(raw, chunk.n_samples)
    for name, values in chunk.to_arrays().items():
        np.testing.assert_array_equal(stored[name], values)


def test_overflowing_record_queue_drops_oldest_and_counts_samples() -> None:
    buffer = TelemetryBuffer(chunk_samples=5, record_chunks=2)
    live = buffer.subscribe(maxlen=1)
    buffer.begin("s-4")
    write(buffer, range(20))
    assert buffer.record.dropped == 2
    assert buffer.dropped_samples == 10
    assert [c.first_tick for c in buffer.record.drain()] == [10, 15]
    # A lossy live subscriber's drops are its own and never count as lost telemetry.
    assert live.dropped == 3
    assert [c.first_tick for c in live.drain()] == [15]
    buffer.unsubscribe(live)
    buffer.unsubscribe(live)
    write(buffer, range(20, 25))
    assert live.drain() == []
    assert buffer.dropped_samples == 10


def test_append_outside_a_session_is_refused() -> None:
    buffer = TelemetryBuffer()
    with pytest.raises(TelemetryError, match="begin"):
        buffer.append(*sample(0))  # type: ignore[arg-type]


def test_a_sample_outside_the_column_types_is_refused_and_not_written() -> None:
    buffer = TelemetryBuffer(chunk_samples=4)
    buffer.begin("t")
    bad = list(sample(0))
    bad[COLUMN_NAMES.index("state")] = 300  # u1
    with pytest.raises(TelemetryError, match="layout"):
        buffer.append(*bad)  # type: ignore[arg-type]
    assert buffer.pending_samples == 0 and buffer.samples_written == 0
    write(buffer, range(1))
    assert buffer.last_sample() == dict(zip(COLUMN_NAMES, sample(0), strict=True))


def test_begin_closes_an_open_session_and_restarts_seq() -> None:
    buffer = TelemetryBuffer(chunk_samples=4)
    buffer.begin("a")
    write(buffer, range(6))
    buffer.begin("b")
    write(buffer, range(4))
    chunks = buffer.record.drain()
    assert [(c.session_id, c.seq, c.n_samples) for c in chunks] == [
        ("a", 0, 4),
        ("a", 1, 2),
        ("b", 0, 4),
    ]


def test_last_sample_reads_the_open_chunk() -> None:
    buffer = TelemetryBuffer(chunk_samples=4)
    buffer.begin("c")
    assert buffer.last_sample() is None
    write(buffer, range(3))
    last = buffer.last_sample()
    assert last is not None
    assert last["tick"] == 2
    assert last["pedal_x_mm"] == pytest.approx(sample(2)[COLUMN_NAMES.index("pedal_x_mm")])


@pytest.mark.parametrize(
    ("mutate", "match"),
    [
        (lambda cols: cols.pop("error_mm"), "columns.error_mm: missing"),
        (lambda cols: cols.__setitem__("bogus", b""), "columns.bogus: unknown"),
        (lambda cols: cols.__setitem__("cycles", b"\x00" * 3), "columns.cycles: expected 8 bytes"),
    ],
)
def test_chunk_validation_names_the_column(mutate: object, match: str) -> None:
    buffer = TelemetryBuffer(chunk_samples=2)
    buffer.begin("d")
    write(buffer, range(2))
    (chunk,) = buffer.record.drain()
    columns = dict(chunk.columns)
    mutate(columns)  # type: ignore[operator]
    with pytest.raises(TelemetryError, match=match):
        TelemetryChunk("d", 0, 0, 2, columns)


def test_chunk_rejects_bad_counts() -> None:
    with pytest.raises(TelemetryError, match="n_samples"):
        TelemetryChunk("e", 0, 0, 0, {})
    with pytest.raises(TelemetryError, match="seq"):
        TelemetryChunk("e", -1, 0, 1, {})


def test_from_arrays_names_missing_unknown_and_ragged_columns() -> None:
    arrays = {name: np.zeros(3) for name in COLUMN_NAMES}
    with pytest.raises(TelemetryError, match=r"columns\.tick: missing"):
        TelemetryChunk.from_arrays("f", 0, 0, {k: v for k, v in arrays.items() if k != "tick"})
    with pytest.raises(TelemetryError, match=r"columns\.zz: unknown"):
        TelemetryChunk.from_arrays("f", 0, 0, {**arrays, "zz": np.zeros(3)})
    with pytest.raises(TelemetryError, match=r"columns\.flags: 2 samples"):
        TelemetryChunk.from_arrays("f", 0, 0, {**arrays, "flags": np.zeros(2)})
    with pytest.raises(TelemetryError, match=r"columns\.tick: must be one-dimensional"):
        TelemetryChunk.from_arrays("f", 0, 0, {**arrays, "tick": np.zeros((3, 1))})


def test_buffer_rejects_bad_sizes() -> None:
    with pytest.raises(ValueError, match="chunk_samples"):
        TelemetryBuffer(chunk_samples=0)
    with pytest.raises(ValueError, match="maxlen"):
        BoundedQueue[int](0)


async def test_bounded_queue_get_waits_for_a_put() -> None:
    queue: BoundedQueue[int] = BoundedQueue(3)
    assert queue.get_nowait() is None
    getter = asyncio.create_task(queue.get())
    await asyncio.sleep(0)
    assert not getter.done()
    queue.put(7)
    assert await asyncio.wait_for(getter, 1.0) == 7
    queue.put(1)
    assert len(queue) == 1 and queue.get_nowait() == 1
    assert queue.put_count == 2
