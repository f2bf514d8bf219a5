"""The telemetry sample: one per control tick, stored and exported column by column.

This layout is the contract between the controller (producer), the robot link and the
backend (storage, CSV export). Chunks carry each column as a little-endian array of the
listed dtype (``numpy.ndarray.tobytes``); the CSV export writes the columns in this order
with these names. Frames: pedal position in {O-XYZ} of DESIGN.md §5, millimetres.

Sign conventions:
- ``v_n_mm_s`` is the magnitude of the normal velocity toward the closest trajectory point
  (Eq. 12, always ≥ 0).
- ``v_t_mm_s`` is signed along the trajectory's positive tangent (MOTomed: the session's
  direction; CPM: forward along +d).
- ``mcf_*_n`` is the man-machine contact force along the sensor axis, positive = push.
- ``error_mm`` is the signed trajectory error (positive outside the circle / below the line).
"""

from __future__ import annotations

import asyncio
import struct
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Final, Generic, TypeVar

import numpy as np
import numpy.typing as npt


@dataclass(frozen=True, slots=True)
class Column:
    name: str
    dtype: str  # numpy dtype string, little-endian
    unit: str
    description: str


TELEMETRY_COLUMNS: Final[tuple[Column, ...]] = (
    Column("tick", "<i8", "1", "control tick k; time = k * period"),
    Column("t_s", "<f8", "s", "time since session start"),
    Column("state", "u1", "code", "controller state code (controller.states.STATE_CODES)"),
    Column(
        "phase",
        "u1",
        "code",
        "program phase code: 0 warm-up, 1 active, 2 cool-down, 3 approach, 4 passive segment, "
        "5 active-assisted segment",
    ),
    Column("flags", "<u4", "bits", "robot and supervisor flags (controller.robot.base.RobotFlags)"),
    Column("pedal_x_mm", "<f8", "mm", "pedal position F, X in {O-XYZ}"),
    Column("pedal_y_mm", "<f8", "mm", "pedal position F, Y in {O-XYZ}"),
    Column("pedal_z_mm", "<f8", "mm", "pedal position F, Z in {O-XYZ}"),
    Column("len1_mm", "<f8", "mm", "actuator 1 length, pin to pin"),
    Column("len2_mm", "<f8", "mm", "actuator 2 length, pin to pin"),
    Column("len3_mm", "<f8", "mm", "actuator 3 length, pin to pin"),
    Column("cmd1_mm_s", "<f8", "mm/s", "actuator 1 velocity command"),
    Column("cmd2_mm_s", "<f8", "mm/s", "actuator 2 velocity command"),
    Column("cmd3_mm_s", "<f8", "mm/s", "actuator 3 velocity command"),
    Column("vel1_mm_s", "<f8", "mm/s", "actuator 1 measured velocity"),
    Column("vel2_mm_s", "<f8", "mm/s", "actuator 2 measured velocity"),
    Column("vel3_mm_s", "<f8", "mm/s", "actuator 3 measured velocity"),
    Column("v_n_mm_s", "<f8", "mm/s", "desired normal speed toward the path (Eq. 12)"),
    Column("v_t_mm_s", "<f8", "mm/s", "desired tangential velocity, signed along +tangent"),
    Column("mcf_raw_n", "<f8", "N", "man-machine contact force as measured"),
    Column("mcf_filtered_n", "<f8", "N", "Kalman-filtered contact force"),
    Column("error_mm", "<f8", "mm", "signed trajectory error"),
    Column("path_phase", "<f8", "1", "position along the path in [0, 1)"),
    Column("cycles", "<i4", "1", "completed cycles"),
)

COLUMN_NAMES: Final[tuple[str, ...]] = tuple(column.name for column in TELEMETRY_COLUMNS)
_ITEMSIZE: Final[dict[str, int]] = {c.dtype: np.dtype(c.dtype).itemsize for c in TELEMETRY_COLUMNS}
COLUMN_INDEX: Final[dict[str, int]] = {name: i for i, name in enumerate(COLUMN_NAMES)}


# --- The bounded telemetry buffer --------------------------------------------------------------
#
# The loop writes one sample per tick as one packed little-endian row into a preallocated buffer
# (``struct.pack_into``: one C call for the 24 values, ≈ 0.5 µs here, where 24 ``array.array``
# setitems cost ≈ 1.3 µs), and turns a full chunk into per-column bytes once per chunk (a numpy
# structured view of the rows with the same layout). Consumers never block the loop: they read
# from bounded queues that drop (and count) the oldest chunk when a consumer falls behind.

DEFAULT_CHUNK_SAMPLES: Final = 50
"""Samples per chunk: 100 ms at 500 Hz (the link's ``telemetry`` message carries one chunk)."""

DEFAULT_QUEUE_CHUNKS: Final = 3000
"""Record queue capacity in chunks: 5 minutes at 500 Hz before the oldest chunk is dropped."""

_STRUCT_CODES: Final[dict[str, str]] = {
    "<i8": "q",
    "<f8": "d",
    "u1": "B",
    "<u4": "I",
    "<i4": "i",
}

_ROW: Final = struct.Struct("<" + "".join(_STRUCT_CODES[c.dtype] for c in TELEMETRY_COLUMNS))
"""One sample as a packed little-endian row, columns in layout order (standard sizes)."""

_ROW_DTYPE: Final = np.dtype([(c.name, c.dtype) for c in TELEMETRY_COLUMNS])
"""The same row as a numpy structured dtype (packed: no padding, like the struct)."""

if _ROW.size != _ROW_DTYPE.itemsize:
    raise RuntimeError(
        f"telemetry row is {_ROW.size} bytes packed but {_ROW_DTYPE.itemsize} in numpy"
    )


class TelemetryError(ValueError):
    """A chunk or sample that does not fit the telemetry layout; the message names the column."""


@dataclass(frozen=True, slots=True)
class TelemetryChunk:
    """``n_samples`` consecutive samples of one session, one little-endian byte string per column.

    Attributes:
        session_id: the session the samples belong to.
        seq: chunk sequence number within the session, from 0 without gaps.
        first_tick: the session tick of the first sample (the ``tick`` column runs on from it).
        n_samples: number of samples (≥ 1).
        columns: column name → bytes (``n_samples`` values of the column's dtype), in
            ``TELEMETRY_COLUMNS`` order.
    """

    session_id: str
    seq: int
    first_tick: int
    n_samples: int
    columns: Mapping[str, bytes]

    def __reduce__(
        self,
    ) -> tuple[type[TelemetryChunk], tuple[str, int, int, int, dict[str, bytes]]]:
        # Pickled by value (worker processes return telemetry): a compiled frozen dataclass
        # cannot be restored attribute by attribute.
        columns = dict(self.columns)
        return TelemetryChunk, (self.session_id, self.seq, self.first_tick, self.n_samples, columns)

    def __post_init__(self) -> None:
        if self.n_samples < 1:
            raise TelemetryError(f"n_samples must be >= 1, got {self.n_samples}")
        if self.seq < 0 or self.first_tick < 0:
            raise TelemetryError(
                f"seq and first_tick must be >= 0, got {self.seq}, {self.first_tick}"
            )
        unknown = sorted(set(self.columns) - set(COLUMN_NAMES))
        if unknown:
            raise TelemetryError(f"columns.{unknown[0]}: unknown column")
        for column in TELEMETRY_COLUMNS:
            data = self.columns.get(column.name)
            if data is None:
                raise TelemetryError(f"columns.{column.name}: missing column")
            expected = self.n_samples * _ITEMSIZE[column.dtype]
            if len(data) != expected:
                raise TelemetryError(
                    f"columns.{column.name}: expected {expected} bytes for {self.n_samples} "
                    f"samples of {column.dtype}, got {len(data)}"
                )

    @property
    def last_tick(self) -> int:
        """The session tick of the last sample."""
        return self.first_tick + self.n_samples - 1

    def to_arrays(self) -> dict[str, npt.NDArray[Any]]:
        """Column name → read-only numpy array of the column's dtype, in layout order."""
        return {
            column.name: np.frombuffer(self.columns[column.name], dtype=column.dtype)
            for column in TELEMETRY_COLUMNS
        }

    @classmethod
    def from_arrays(
        cls,
        session_id: str,
        seq: int,
        first_tick: int,
        arrays: Mapping[str, npt.ArrayLike],
    ) -> TelemetryChunk:
        """Build a chunk from one array-like per column (cast to the layout dtypes).

        Raises ``TelemetryError`` naming the column when one is missing, unknown, not
        one-dimensional, or of a different length than the others.
        """
        unknown = sorted(set(arrays) - set(COLUMN_NAMES))
        if unknown:
            raise TelemetryError(f"columns.{unknown[0]}: unknown column")
        columns: dict[str, bytes] = {}
        n_samples: int | None = None
        for column in TELEMETRY_COLUMNS:
            if column.name not in arrays:
                raise TelemetryError(f"columns.{column.name}: missing column")
            values = np.asarray(arrays[column.name]).astype(column.dtype, casting="unsafe")
            if values.ndim != 1:
                raise TelemetryError(f"columns.{column.name}: must be one-dimensional")
            if n_samples is None:
                n_samples = int(values.shape[0])
            elif values.shape[0] != n_samples:
                raise TelemetryError(
                    f"columns.{column.name}: {values.shape[0]} samples, the others have {n_samples}"
                )
            columns[column.name] = values.tobytes()
        assert n_samples is not None  # TELEMETRY_COLUMNS is not empty
        return cls(session_id, seq, first_tick, n_samples, columns)


T = TypeVar("T")


class BoundedQueue(Generic[T]):
    """A FIFO that never blocks its producer: when full, the oldest item is dropped and counted.

    ``put`` and ``get_nowait`` are safe from any thread (``collections.deque`` appends and pops
    atomically); ``get`` waits on the event loop that created the queue's first waiter.
    """

    def __init__(self, maxlen: int) -> None:
        if maxlen < 1:
            raise ValueError(f"maxlen must be >= 1, got {maxlen}")
        self._items: deque[T] = deque(maxlen=maxlen)
        self._ready = asyncio.Event()
        self.maxlen = maxlen
        self.put_count = 0
        self.dropped = 0

    def __len__(self) -> int:
        return len(self._items)

    def put(self, item: T) -> T | None:
        """Append ``item``; returns the dropped oldest item when the queue was full."""
        dropped = self._items[0] if len(self._items) == self.maxlen else None
        if dropped is not None:
            self.dropped += 1
        self._items.append(item)
        self.put_count += 1
        self._ready.set()
        return dropped

    def get_nowait(self) -> T | None:
        """The oldest item, or None when empty."""
        try:
            return self._items.popleft()
        except IndexError:
            return None

    def drain(self) -> list[T]:
        """Every queued item, oldest first; the queue is left empty."""
        items: list[T] = []
        while True:
            try:
                items.append(self._items.popleft())
            except IndexError:
                return items

    async def get(self) -> T:
        """Wait for and return the oldest item."""
        while True:
            try:
                return self._items.popleft()
            except IndexError:
                self._ready.clear()
                await self._ready.wait()


class TelemetryBuffer:
    """Collects one sample per tick into chunks and publishes each full chunk to bounded queues.

    ``record`` is the queue of the journal (and through it the robot link): its drop count is
    what the session summary reports as lost. ``subscribe`` adds lossy queues for live
    consumers (the 3-D view, a live plot) whose drops never count as lost telemetry.
    Allocation happens per chunk, never per sample.
    """

    def __init__(
        self,
        *,
        chunk_samples: int = DEFAULT_CHUNK_SAMPLES,
        record_chunks: int = DEFAULT_QUEUE_CHUNKS,
    ) -> None:
        if chunk_samples < 1:
            raise ValueError(f"chunk_samples must be >= 1, got {chunk_samples}")
        self.chunk_samples = chunk_samples
        self.record: BoundedQueue[TelemetryChunk] = BoundedQueue(record_chunks)
        self._subscribers: list[BoundedQueue[TelemetryChunk]] = []
        self._rows = bytearray(chunk_samples * _ROW.size)
        self._pack = _ROW.pack_into
        self._n = 0
        self._session_id: str | None = None
        self._seq = 0
        self._first_tick = 0
        self._dropped_samples = 0
        self.samples_written = 0

    @property
    def session_id(self) -> str | None:
        """The session being recorded, or None between sessions."""
        return self._session_id

    @property
    def session_chunks(self) -> int:
        """Chunks published for the current (or, after ``end``, the last) session."""
        return self._seq

    @property
    def pending_samples(self) -> int:
        """Samples written into the current, not yet published chunk."""
        return self._n

    @property
    def dropped_samples(self) -> int:
        """Samples lost because the record queue overflowed (this session and earlier ones)."""
        return self._dropped_samples

    def subscribe(self, maxlen: int = 16) -> BoundedQueue[TelemetryChunk]:
        """A new lossy queue that receives every chunk published from now on."""
        queue: BoundedQueue[TelemetryChunk] = BoundedQueue(maxlen)
        self._subscribers.append(queue)
        return queue

    def unsubscribe(self, queue: BoundedQueue[TelemetryChunk]) -> None:
        """Stop feeding ``queue`` (no error if it was not subscribed)."""
        if queue in self._subscribers:
            self._subscribers.remove(queue)

    def begin(self, session_id: str) -> None:
        """Start recording session ``session_id``: chunk seq restarts at 0.

        A session still open is ended first (its partial chunk is published).
        """
        if self._session_id is not None:
            self.end()
        self._session_id = session_id
        self._seq = 0
        self._n = 0

    def end(self) -> TelemetryChunk | None:
        """Publish the partial chunk (if any) and close the session; returns that chunk."""
        chunk = self._publish() if self._n else None
        self._session_id = None
        return chunk

    # One positional argument per column on purpose: this runs every tick, and a call with
    # positional floats is the cheapest way to hand over a sample without building an object.
    def append(  # noqa: PLR0917
        self,
        tick: int,
        t_s: float,
        state: int,
        phase: int,
        flags: int,
        pedal_x_mm: float,
        pedal_y_mm: float,
        pedal_z_mm: float,
        len1_mm: float,
        len2_mm: float,
        len3_mm: float,
        cmd1_mm_s: float,
        cmd2_mm_s: float,
        cmd3_mm_s: float,
        vel1_mm_s: float,
        vel2_mm_s: float,
        vel3_mm_s: float,
        v_n_mm_s: float,
        v_t_mm_s: float,
        mcf_raw_n: float,
        mcf_filtered_n: float,
        error_mm: float,
        path_phase: float,
        cycles: int,
    ) -> None:
        """Write one sample (arguments in ``TELEMETRY_COLUMNS`` order and units).

        Raises ``TelemetryError`` outside a session (``begin`` not called). The first sample of a
        chunk fixes its ``first_tick``; ticks are expected to run on by one.
        """
        if self._session_id is None:
            raise TelemetryError("no session is being recorded: call begin(session_id) first")
        i = self._n
        if i == 0:
            self._first_tick = tick
        try:
            self._pack(
                self._rows, i * _ROW.size, tick, t_s, state, phase, flags,
                pedal_x_mm, pedal_y_mm, pedal_z_mm, len1_mm, len2_mm, len3_mm,
                cmd1_mm_s, cmd2_mm_s, cmd3_mm_s, vel1_mm_s, vel2_mm_s, vel3_mm_s,
                v_n_mm_s, v_t_mm_s, mcf_raw_n, mcf_filtered_n, error_mm, path_phase, cycles,
            )  # fmt: skip
        except struct.error as exc:
            raise TelemetryError(f"sample does not fit the telemetry layout: {exc}") from exc
        self._n = i + 1
        self.samples_written += 1
        if self._n == self.chunk_samples:
            self._publish()

    def last_sample(self) -> dict[str, float | int] | None:
        """The most recent sample of the open chunk as name → value (None if it is empty)."""
        if self._n == 0:
            return None
        values = _ROW.unpack_from(self._rows, (self._n - 1) * _ROW.size)
        return dict(zip(COLUMN_NAMES, values, strict=True))

    def _publish(self) -> TelemetryChunk:
        n = self._n
        rows = np.frombuffer(self._rows, dtype=_ROW_DTYPE, count=n)
        # Each field of the little-endian rows, copied out contiguous: the column's bytes.
        columns: dict[str, bytes] = {name: rows[name].tobytes() for name in COLUMN_NAMES}
        assert self._session_id is not None
        chunk = TelemetryChunk(self._session_id, self._seq, self._first_tick, n, columns)
        self._seq += 1
        self._n = 0
        dropped = self.record.put(chunk)
        if dropped is not None:
            self._dropped_samples += dropped.n_samples
        for queue in self._subscribers:
            queue.put(chunk)
        return chunk
