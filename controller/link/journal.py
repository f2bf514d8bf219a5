"""The controller's local journal: every session item is on disk before it goes on the link.

Nothing is lost (DESIGN.md §3): each telemetry chunk, event and summary of a session is appended
to an append-only journal and made durable (``fsync``) before the link client may send it; it
stays in the journal until the backend acknowledges it, and a controller restarted in the
middle of a session still holds, and resends, whatever was not acknowledged.

Layout: ``<directory>/<session id>/<segment>.seg``, one directory per session, segments of
about ``segment_bytes`` numbered from 0. A segment is a header (``HLRJ``, format version, a
small JSON object naming the session and the segment) followed by records::

    kind u8 | payload length u32 | CRC-32 of (kind, length, payload) u32 | payload

    T  telemetry  seq i64, first_tick i64, n_samples u32, then each column's bytes in
                  ``TELEMETRY_COLUMNS`` order (the chunk's own little-endian arrays)
    E  event      seq i64, then the link ``event`` message as JSON
    S  summary    the link ``summary`` message as JSON
    A  ack        stream u8, seq i64 (telemetry: everything up to seq; event/summary: that one)
    X  settled    stream u8, seq i64 (that one item needs no resend; see ``settle``)
    C  checkpoint the session tally (``SessionTally``) of every earlier segment, as JSON

Everything is little-endian; telemetry stays binary (no JSON, no base64 on disk). A torn record
at the end of the last segment (a crash mid-write) is cut off on recovery; a record whose CRC
does not match ends the reading of its segment, with an error in the log.

Acknowledged entries are trimmed: a segment whose every entry is acknowledged is deleted (the
current one excepted), and a session's directory goes once its summary is acknowledged. The
checkpoint that opens every later segment keeps the tally of the deleted ones, so a session
interrupted by a controller restart can still be summarised from what it recorded
(``close_interrupted``).

Threads: the journal's methods run on the event loop's thread and never block: they encode
the record (a ``struct.pack``, a CRC and a ``bytes.join``) and hand it to one writer thread,
which only writes, fsyncs (once per batch: whatever queued up during the previous fsync) and
deletes files — system calls that release the GIL, so the control loop's thread keeps running
(DESIGN.md §2 on the GIL). The writer reports durability back with ``call_soon_threadsafe``.
``recover`` reads and checks the segments synchronously: call it before the control loop runs.

A journal that cannot be written (issue 9, part 4): the first write, segment creation or fsync
that fails (ENOSPC, EIO, a read-only file system, …) makes the journal *failed*
(``Journal.failure``, naming the OS error and the first entry that is not on disk). A partly
written record is cut off again, so the segment stays readable, and from then on nothing more
is written (a later record behind a missing one would make the file lie about what it holds).
Everything already durable stays on disk and is resent after a restart. Every later entry is
kept in memory and becomes sendable at once (``sendable_index``): the backend's
acknowledgement is then its only safe copy, so the link client tells the loop, which stops the
session under control and holds (a ``journal_failed`` safety event naming the error and the
first sample not on disk). An entry that was on neither (beyond the memory budget and not
written) is counted in ``Journal.lost`` and named in that event: no sample is lost silently.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import json
import logging
import os
import queue
import re
import shutil
import struct
import threading
import zlib
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final, Literal

import numpy as np
from pydantic import ValidationError

from controller.link.messages import (
    Event,
    LinkProtocolError,
    SafetyEventReport,
    Summary,
    encode,
)
from controller.link.tally import SessionTally
from controller.telemetry import COLUMN_NAMES, TELEMETRY_COLUMNS, TelemetryChunk, TelemetryError

__all__ = [
    "BYTES_PER_SAMPLE",
    "DEFAULT_MEMORY_BYTES",
    "DEFAULT_SEGMENT_BYTES",
    "Entry",
    "Journal",
    "JournalError",
    "JournalFailure",
    "SessionLog",
    "Stream",
]

logger = logging.getLogger(__name__)

Stream = Literal["telemetry", "event", "summary"]

DEFAULT_SEGMENT_BYTES: Final = 8 << 20
"""A segment is closed once it holds this many bytes (≈ 90 s of telemetry at 500 Hz)."""

DEFAULT_MEMORY_BYTES: Final = 32 << 20
"""Telemetry kept in memory for sending; beyond it new chunks live on disk only until sent."""

INTERRUPTED_STATE: Final = "aborted"
"""``final_state`` of the summary of a session the controller did not see to its end."""

_MAGIC: Final = b"HLRJ"
_VERSION: Final = 1
_SEGMENT_HEADER: Final = struct.Struct("<4sBH")  # magic, version, JSON length
_RECORD: Final = struct.Struct("<BII")  # kind, payload length, CRC-32
_PREFIX: Final = struct.Struct("<BI")  # the part of the header the CRC covers
_TELEMETRY: Final = struct.Struct("<qqI")
_SEQ: Final = struct.Struct("<q")
_ACK: Final = struct.Struct("<Bq")
_MAX_RECORD_BYTES: Final = 64 << 20

_K_TELEMETRY: Final = ord("T")
_K_EVENT: Final = ord("E")
_K_SUMMARY: Final = ord("S")
_K_ACK: Final = ord("A")
_K_SETTLED: Final = ord("X")
_K_CHECKPOINT: Final = ord("C")

_STREAM_CODES: Final[dict[Stream, int]] = {"telemetry": 0, "event": 1, "summary": 2}
_STREAMS: Final[dict[int, Stream]] = {code: name for name, code in _STREAM_CODES.items()}
_ITEMSIZES: Final = tuple(np.dtype(column.dtype).itemsize for column in TELEMETRY_COLUMNS)
_ROW_BYTES: Final = sum(_ITEMSIZES)
_SEGMENT_NAME: Final = re.compile(r"^(\d{8})\.seg$")
_LOAD_BATCH: Final = 32

BYTES_PER_SAMPLE: Final = _ROW_BYTES + -(-(_RECORD.size * 3 + _TELEMETRY.size + 2 * _ACK.size)
                                         // 10)  # fmt: skip
"""Journal bytes one telemetry sample takes on disk: its row, plus its share of the chunk's
record header and acknowledgement records (a chunk holds ≥ 10 samples), rounded up."""


class JournalError(Exception):
    """The journal cannot be used (e.g. its directory cannot be created)."""


@dataclass(frozen=True, slots=True)
class JournalFailure:
    """Why the journal stopped writing.

    Attributes:
        errno: the OS error number (``errno.ENOSPC``, ``errno.EIO``, …), None if it had none.
        message: one line: the operation, the file and the OS error.
        first_index: the first entry index that is not on disk (everything before it is).
    """

    errno: int | None
    message: str
    first_index: int


def _record(kind: int, payload: bytes) -> bytes:
    crc = zlib.crc32(payload, zlib.crc32(_PREFIX.pack(kind, len(payload))))
    return _RECORD.pack(kind, len(payload), crc) + payload


def _segment_header(session_id: str, segment: int) -> bytes:
    text = json.dumps({"session_id": session_id, "segment": segment}).encode()
    return _SEGMENT_HEADER.pack(_MAGIC, _VERSION, len(text)) + text


def _telemetry_payload(chunk: TelemetryChunk) -> bytes:
    head = _TELEMETRY.pack(chunk.seq, chunk.first_tick, chunk.n_samples)
    return b"".join([head, *(chunk.columns[name] for name in COLUMN_NAMES)])


def _chunk_from_payload(session_id: str, payload: bytes | memoryview) -> TelemetryChunk:
    seq, first_tick, n_samples = _TELEMETRY.unpack_from(payload)
    view = memoryview(payload)
    offset = _TELEMETRY.size
    if len(view) != offset + n_samples * _ROW_BYTES:
        raise TelemetryError(
            f"journal record of chunk {seq}: {len(view)} bytes do not hold {n_samples} samples"
        )
    columns: dict[str, bytes] = {}
    for name, itemsize in zip(COLUMN_NAMES, _ITEMSIZES, strict=True):
        size = n_samples * itemsize
        columns[name] = bytes(view[offset : offset + size])
        offset += size
    return TelemetryChunk(session_id, seq, first_tick, n_samples, columns)


# --- entries and sessions ----------------------------------------------------------------------


Payload = TelemetryChunk | Event | Summary


@dataclass(slots=True, eq=False)
class Entry:
    """One journaled item of a session, until the backend acknowledges it.

    ``index`` orders every entry of the journal; ``segment``/``offset``/``length`` locate its
    payload on disk; ``payload`` is None while it lives on disk only (after a restart, or
    beyond the memory budget). The link client keeps ``sent_on`` (the connection that last
    sent it), ``sent_pos`` (its place in that connection's send order) and ``passed`` (on how
    many connections the backend acknowledged later items but not this one).
    """

    index: int
    session_id: str
    stream: Stream
    seq: int
    segment: int
    offset: int
    length: int
    payload: Payload | None
    acked: bool = False
    sent_on: int = 0
    sent_pos: int = -1
    passed: int = 0

    @property
    def held_bytes(self) -> int:
        if isinstance(self.payload, TelemetryChunk):
            return self.payload.n_samples * _ROW_BYTES
        return 0


class SessionLog:
    """A session's journal: its unacknowledged entries in order and where its segments stand."""

    def __init__(self, session_id: str, directory: Path) -> None:
        self.session_id = session_id
        self.directory = directory
        self.entries: deque[Entry] = deque()
        self.cursor = 0
        """Position in ``entries`` of the next entry to send on the current connection."""
        self.segment = -1
        self.segment_size = 0
        self.segment_last: dict[int, int] = {}
        """Segment number → highest entry index it holds (−1: none yet)."""
        self.telemetry_acked = -1
        self.has_summary = False
        self.summary_acked = False
        self.tally = SessionTally()

    @property
    def finished(self) -> bool:
        """Summary acknowledged and nothing left unacknowledged."""
        return self.summary_acked and not self.entries

    def next_unsent(self) -> Entry | None:
        entries = self.entries
        while self.cursor < len(entries):
            entry = entries[self.cursor]
            if not entry.acked:
                return entry
            self.cursor += 1
        return None


@dataclass(slots=True)
class _Parsed:
    """What recovery read from one segment."""

    records: list[tuple[int, int, int, memoryview]] = field(default_factory=list)
    """(kind, payload offset, payload length, payload) in file order."""


# --- the writer thread -------------------------------------------------------------------------


def _write(fd: int, data: bytes | memoryview) -> int:
    """``os.write``; a module function so that tests can make it fail (ENOSPC, EIO)."""
    return os.write(fd, data)

_Op = tuple[Any, ...]


class _Writer:
    """The one thread that touches the journal's files: write, fsync per batch, delete."""

    def __init__(self, fsync: bool, notify: Any) -> None:
        self._fsync = fsync
        self._notify = notify
        self.ops: queue.SimpleQueue[_Op] = queue.SimpleQueue()
        self._fds: dict[Path, int] = {}
        self.failures = 0
        self.failed = False
        """Set by the writer thread at the first failure; nothing is written after it."""
        self.last_written = -1
        """The highest record index written (not necessarily fsync'd yet)."""
        self._thread = threading.Thread(target=self._run, name="helrr-journal", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def join(self, timeout_s: float) -> None:
        self._thread.join(timeout_s)

    def _run(self) -> None:
        while True:
            batch = [self.ops.get()]
            while len(batch) < 512:
                try:
                    batch.append(self.ops.get_nowait())
                except queue.Empty:
                    break
            top = -1
            first = -1  # the first entry index this batch writes
            touched: set[int] = set()
            dirs: set[Path] = set()
            stop = False
            for op in batch:
                kind = op[0]
                if kind == "stop":
                    stop = True
                if self.failed and kind in ("write", "new", "barrier"):
                    continue  # after a failure nothing more is written (see the module text)
                if kind == "write" and first < 0:
                    first = int(op[3])
                try:
                    top = max(top, self._apply(op, touched, dirs))
                except OSError as exc:
                    self.failures += 1
                    if kind in ("write", "new"):
                        at = int(op[3]) if kind == "write" else self.last_written + 1
                        self._fail(at, f"journal {kind} of {op[1]}", exc)
                    else:
                        logger.error("journal %s failed: %s", kind, exc)
            if self._fsync:
                for fd in touched:
                    try:
                        os.fsync(fd)
                    except OSError as exc:
                        self.failures += 1
                        # What this batch wrote may not be on disk (Linux drops the dirty
                        # pages of a failed fsync): none of it counts as durable.
                        self._fail(first if first >= 0 else top, "journal fsync", exc)
                        top = -1
                for directory in dirs:
                    self._sync_dir(directory)
            if top >= 0:
                self._notify(top)
            if stop:
                for fd in self._fds.values():
                    with contextlib.suppress(OSError):
                        os.close(fd)
                self._fds.clear()
                return

    def _fail(self, first_index: int, what: str, exc: OSError) -> None:
        if not self.failed:
            self.failed = True
            logger.error("%s failed: %s; the journal stops writing", what, exc)
            self._on_failure(JournalFailure(exc.errno, f"{what}: {exc}"[:400], first_index))

    def _on_failure(self, failure: JournalFailure) -> None:
        """Replaced by the journal (reports to the event loop)."""

    def _apply(self, op: _Op, touched: set[int], dirs: set[Path]) -> int:
        kind = op[0]
        if kind == "write":
            _, path, data, index = op
            fd = self._fds.get(path)
            if fd is None:
                fd = self._fds[path] = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o600)
            view = memoryview(data)
            written = 0
            try:
                while written < len(view):
                    written += _write(fd, view[written:])
            except OSError:
                if written:
                    # Cut the partial record off, so the segment ends on a whole record.
                    with contextlib.suppress(OSError):
                        os.ftruncate(fd, os.fstat(fd).st_size - written)
                raise
            touched.add(fd)
            self.last_written = int(index)
            return int(index)
        if kind == "new":
            _, path, header = op
            path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
            fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_TRUNC, 0o600)
            self._fds[path] = fd
            if _write(fd, header) != len(header):
                raise OSError(errno.ENOSPC, "short write of a segment header", str(path))
            touched.add(fd)
            dirs.add(path.parent)
            dirs.add(path.parent.parent)
        elif kind == "close":
            fd = self._fds.pop(op[1], None)
            if fd is not None:
                if self._fsync:
                    os.fsync(fd)
                touched.discard(fd)
                os.close(fd)
        elif kind == "unlink":
            fd = self._fds.pop(op[1], None)
            if fd is not None:
                touched.discard(fd)
                os.close(fd)
            with contextlib.suppress(FileNotFoundError):
                os.unlink(op[1])
        elif kind == "rmtree":
            directory: Path = op[1]
            for path in [p for p in self._fds if p.parent == directory]:
                fd = self._fds.pop(path)
                touched.discard(fd)
                os.close(fd)
            shutil.rmtree(directory, ignore_errors=True)
        elif kind == "barrier":
            return int(op[1])
        return -1

    @staticmethod
    def _sync_dir(directory: Path) -> None:
        try:
            fd = os.open(directory, os.O_RDONLY)
        except OSError:
            return
        try:
            os.fsync(fd)
        except OSError as exc:
            logger.debug("directory fsync of %s: %s", directory, exc)
        finally:
            os.close(fd)


# --- the journal -------------------------------------------------------------------------------


class Journal:
    """The append-only journal of every session item the controller sends.

    Args:
        directory: where the journal lives (created if missing, mode 0700).
        segment_bytes: size at which a segment is closed and the next begun.
        memory_bytes: telemetry held in memory for sending; chunks beyond it are reloaded
            from disk when their turn comes.
        fsync: make each batch durable before reporting it (tests of logic may switch it off).

    Call ``recover()`` (synchronous) before ``start()``; everything else from the event loop.
    """

    def __init__(
        self,
        directory: Path,
        *,
        segment_bytes: int = DEFAULT_SEGMENT_BYTES,
        memory_bytes: int = DEFAULT_MEMORY_BYTES,
        fsync: bool = True,
    ) -> None:
        if segment_bytes < 4096:
            raise ValueError(f"segment_bytes must be ≥ 4096, got {segment_bytes}")
        if memory_bytes < 0:
            raise ValueError(f"memory_bytes must be ≥ 0, got {memory_bytes}")
        self.directory = directory
        self.segment_bytes = segment_bytes
        self.memory_bytes = memory_bytes
        self.sessions: dict[str, SessionLog] = {}
        self.held_bytes = 0
        self.durable_index = -1
        """Every entry with an index up to this one is on disk (fsync'd)."""
        self._next_index = 0
        self._writer = _Writer(fsync, self._durable_from_thread)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._durable = asyncio.Event()
        self._recovered = False
        self._started = False
        self._closed = False
        self.on_durable: list[Any] = []
        """Callables run (on the event loop) whenever entries became durable."""
        self.failure: JournalFailure | None = None
        """Set (on the event loop) when the journal could not write; see the module text."""
        self.on_failure: list[Any] = []
        """Callables run (on the event loop) with the ``JournalFailure``, once."""
        self.lost: list[Entry] = []
        """Entries lost: neither on disk nor in memory when the journal failed, or unreadable
        when they were to be resent."""
        self.on_unreadable: list[Any] = []
        """Callables run with the entries a ``load`` could not read back from disk."""
        self._writer._on_failure = self._failure_from_thread  # type: ignore[method-assign]

    # --- lifecycle --------------------------------------------------------------------------

    def recover(self) -> list[str]:
        """Read what an earlier run left: sessions with unacknowledged entries, their tallies.

        Torn tails are cut off; finished sessions are deleted. Returns the ids of the sessions
        recovered, oldest first. Raises JournalError if the directory cannot be used.
        """
        if self._started:
            raise JournalError("recover() must run before start()")
        try:
            self.directory.mkdir(parents=True, exist_ok=True, mode=0o700)
            candidates = sorted(
                (p for p in self.directory.iterdir() if p.is_dir()),
                key=lambda p: p.stat().st_mtime,
            )
        except OSError as exc:
            raise JournalError(f"journal directory {self.directory}: {exc}") from exc
        recovered: list[str] = []
        for directory in candidates:
            log = self._recover_session(directory)
            if log is None:
                continue
            if log.summary_acked:
                # The backend processes a link's frames in order: an acknowledged summary means
                # it has seen everything of the session sent before it.
                shutil.rmtree(directory, ignore_errors=True)
                continue
            self.sessions[log.session_id] = log
            recovered.append(log.session_id)
            logger.info(
                "journal: session %s has %d unacknowledged item(s)%s",
                log.session_id, len(log.entries), "" if log.has_summary else " and no summary",
            )  # fmt: skip
        self._recovered = True
        self.durable_index = self._next_index - 1  # what was read back is on disk
        return recovered

    def start(self) -> None:
        """Start the writer thread (on the running event loop)."""
        if self._started:
            return
        self._loop = asyncio.get_running_loop()
        if not self._recovered:
            self.directory.mkdir(parents=True, exist_ok=True, mode=0o700)
        self._started = True
        self._writer.start()

    async def flush(self) -> None:
        """Wait until everything appended so far is durable."""
        if self._next_index == 0 or not self._started:
            return
        await self.wait_durable(self._next_index - 1)

    async def close(self, timeout_s: float = 10.0) -> None:
        """Flush, then stop the writer thread (idempotent)."""
        if self._closed or not self._started:
            self._closed = True
            return
        self._closed = True
        try:
            await asyncio.wait_for(self.flush(), timeout_s)
        except TimeoutError:
            logger.error("journal: not flushed within %g s", timeout_s)
        self._writer.ops.put(("stop",))
        await asyncio.to_thread(self._writer.join, timeout_s)

    @property
    def failures(self) -> int:
        """File operations that failed (logged); a non-zero count means data may not be on disk."""
        return self._writer.failures

    def _durable_from_thread(self, index: int) -> None:
        loop = self._loop
        if loop is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(self._set_durable, index)

    def _failure_from_thread(self, failure: JournalFailure) -> None:
        loop = self._loop
        if loop is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(self._set_failed, failure)

    def _set_failed(self, failure: JournalFailure) -> None:
        if self.failure is not None:
            return
        self.failure = failure
        for log in self.sessions.values():
            for entry in log.entries:
                if entry.index >= failure.first_index and entry.payload is None \
                        and not entry.acked:  # fmt: skip
                    self.lost.append(entry)
        for entry in self.lost:
            self.settle(entry)
        self._durable.set()
        for callback in list(self.on_failure):
            callback(failure)

    @property
    def sendable_index(self) -> int:
        """Entries up to this index may be sent: the durable ones, or after a failure every
        entry (memory is then the only copy; the backend's acknowledgement the safe one)."""
        return self.durable_index if self.failure is None else self._next_index - 1

    def describe_failure(self) -> str:
        """One line for the ``journal_failed`` event: the OS error, what is not on disk and
        what (if anything) is lost."""
        failure = self.failure
        if failure is None:
            return ""
        first = self._first_at_risk(failure.first_index)
        text = f"{failure.message}; {first}"
        if self.lost:
            chunks = [e for e in self.lost if e.stream == "telemetry"]
            text += (f"; LOST: {len(chunks)} telemetry chunk(s) (seq "
                     f"{min(e.seq for e in chunks)}–{max(e.seq for e in chunks)})"
                     if chunks else f"; LOST: {len(self.lost)} item(s)")  # fmt: skip
        return text

    def _first_at_risk(self, first_index: int) -> str:
        for log in self.sessions.values():
            for entry in log.entries:
                if entry.index >= first_index and entry.stream == "telemetry":
                    return (f"telemetry from chunk {entry.seq} of session {log.session_id} on "
                            "is in memory only until the backend acknowledges it")  # fmt: skip
        return "everything after it is in memory only until the backend acknowledges it"

    def _set_durable(self, index: int) -> None:
        if index > self.durable_index:
            self.durable_index = index
            self._durable.set()
            for callback in list(self.on_durable):
                callback()

    async def wait_durable(self, index: int) -> None:
        """Wait until the entry ``index`` (and every earlier one) is durable, or the journal
        has failed (then it never will be: ``failure`` says why)."""
        while self.durable_index < index and self.failure is None:
            self._durable.clear()
            await self._durable.wait()

    # --- appending ----------------------------------------------------------------------------

    def _log(self, session_id: str) -> SessionLog:
        log = self.sessions.get(session_id)
        if log is None:
            log = SessionLog(session_id, self.directory / session_id)
            self.sessions[session_id] = log
        return log

    def _append(
        self, log: SessionLog, kind: int, payload: bytes, *, stream: Stream | None = None,
        seq: int = 0, item: Payload | None = None,
    ) -> Entry | None:  # fmt: skip
        if not self._started:
            raise JournalError("the journal is not started")
        if log.segment < 0 or log.segment_size >= self.segment_bytes:
            self._rotate(log)
        record = _record(kind, payload)
        index = self._next_index
        self._next_index += 1
        offset = log.segment_size + _RECORD.size
        log.segment_size += len(record)
        self._writer.ops.put(("write", self._segment_path(log, log.segment), record, index))
        if stream is None:
            return None
        log.segment_last[log.segment] = index
        entry = Entry(index, log.session_id, stream, seq, log.segment, offset, len(payload), item)
        held = entry.held_bytes
        if held and self.held_bytes + held > self.memory_bytes and self.failure is None:
            entry.payload = None  # read back from disk when its turn comes
        else:
            self.held_bytes += held
        log.entries.append(entry)
        return entry

    def _segment_path(self, log: SessionLog, segment: int) -> Path:
        return log.directory / f"{segment:08d}.seg"

    def _rotate(self, log: SessionLog) -> None:
        previous = log.segment
        if previous >= 0:
            self._writer.ops.put(("close", self._segment_path(log, previous)))
        log.segment = previous + 1
        header = _segment_header(log.session_id, log.segment)
        self._writer.ops.put(("new", self._segment_path(log, log.segment), header))
        log.segment_size = len(header)
        log.segment_last.setdefault(log.segment, -1)
        if log.segment > 0:
            # The checkpoint carries the tally of the segments before, which may be trimmed.
            checkpoint = _record(_K_CHECKPOINT, json.dumps(log.tally.to_json()).encode())
            index = self._next_index
            self._next_index += 1
            self._writer.ops.put(("write", self._segment_path(log, log.segment), checkpoint,
                                  index))  # fmt: skip
            log.segment_size += len(checkpoint)
        self._trim(log)

    def append_telemetry(self, chunk: TelemetryChunk) -> Entry:
        """Journal a telemetry chunk; returns its entry (durable once ``durable_index`` says)."""
        log = self._log(chunk.session_id)
        entry = self._append(log, _K_TELEMETRY, _telemetry_payload(chunk), stream="telemetry",
                             seq=chunk.seq, item=chunk)  # fmt: skip
        assert entry is not None
        log.tally.fold(chunk)
        return entry

    def next_event_seq(self, session_id: str) -> int:
        """The seq the session's next event takes (0, 1, … without gaps)."""
        log = self.sessions.get(session_id)
        return 0 if log is None else log.tally.events

    def append_event(self, event: Event) -> Entry:
        """Journal an event of a session (its seq from ``next_event_seq``)."""
        if event.session_id is None:
            raise ValueError("only session events are journaled")
        log = self._log(event.session_id)
        if event.seq != log.tally.events:
            raise ValueError(
                f"event seq {event.seq} of session {event.session_id}: expected {log.tally.events}"
            )
        payload = _SEQ.pack(event.seq) + encode(event).encode()
        entry = self._append(log, _K_EVENT, payload, stream="event", seq=event.seq, item=event)
        assert entry is not None
        log.tally.note_event(event.seq)
        return entry

    def append_summary(self, summary: Summary) -> Entry:
        """Journal a session's summary (its last item)."""
        log = self._log(summary.session_id)
        entry = self._append(
            log, _K_SUMMARY, encode(summary).encode(), stream="summary", item=summary
        )
        assert entry is not None
        log.has_summary = True
        return entry

    def close_interrupted(self, session_id: str, reason: str) -> None:
        """End a session an earlier run left without a summary: a ``controller_restart``
        safety event and a summary (final state "aborted") of what the journal recorded."""
        log = self.sessions[session_id]
        if log.has_summary:
            raise ValueError(f"session {session_id} already has its summary")
        tally = log.tally
        tick = tally.last_tick or 0
        # Name what the journal holds: samples made after it (in memory when the process
        # ended) are not in the record, and this event is what says so.
        held = (f"{reason}; the journal holds {tally.n_samples} sample(s) up to tick "
                f"{tally.last_tick}")  # fmt: skip
        event = Event(
            session_id=session_id,
            seq=tally.events,
            tick=tick,
            time_s=tick * (tally.period_s or 0.0),
            kind="safety",
            safety=SafetyEventReport(
                kind="controller_restart", value=None, threshold=None, message=held[:500]
            ),
        )
        self.append_event(event)
        self.append_summary(
            Summary(session_id=session_id, summary=tally.report(INTERRUPTED_STATE, reason))
        )
        logger.warning("session %s closed as interrupted: %s", session_id, reason)

    # --- acknowledgements -------------------------------------------------------------------

    def ack(self, session_id: str, stream: Stream, seq: int) -> list[Entry]:
        """The backend stored ``stream`` up to ``seq`` (telemetry) or item ``seq`` (event,
        summary): mark, record, trim. Returns the entries newly acknowledged."""
        log = self.sessions.get(session_id)
        if log is None:
            return []
        acked: list[Entry] = []
        # Entries are in journal order and the backend answers in that order, so what an ack
        # covers sits near the front: the scans stop at the first entry beyond it.
        if stream == "telemetry":
            if seq <= log.telemetry_acked:
                return acked
            log.telemetry_acked = seq
            for entry in log.entries:
                if entry.stream != "telemetry":
                    continue
                if entry.seq > seq:
                    break
                if not entry.acked:
                    acked.append(entry)
        else:
            for entry in log.entries:
                if entry.stream == stream and entry.seq == seq:
                    if not entry.acked:
                        acked.append(entry)
                    break
            if stream == "summary":
                # The backend handles a link's frames in order and the summary is a session's
                # last item: everything of the session went before it and has been processed
                # (stored, or refused with an error), acknowledged or not (e.g. after a gap).
                log.summary_acked = True
                acked = [entry for entry in log.entries if not entry.acked]
        for entry in acked:
            self._release(entry)
        if acked or stream == "summary":
            self._note(log, _K_ACK, stream, seq)
            self._settle_front(log)
        return acked

    def settle(self, entry: Entry) -> None:
        """Stop resending ``entry`` without an acknowledgement (the backend processed it but
        will not ack it, e.g. a chunk after a gap, or everything before an acked summary)."""
        if entry.acked:
            return
        self._release(entry)
        log = self.sessions.get(entry.session_id)
        if log is not None:
            self._note(log, _K_SETTLED, entry.stream, entry.seq)
            self._settle_front(log)

    def unload(self, entry: Entry) -> None:
        """Drop a durable, sent entry's payload from memory when over the memory budget (it is
        read back from disk should it have to be sent again)."""
        if self.held_bytes > self.memory_bytes and entry.index <= self.durable_index:
            self.held_bytes -= entry.held_bytes
            entry.payload = None

    def _release(self, entry: Entry) -> None:
        entry.acked = True
        self.held_bytes -= entry.held_bytes
        entry.payload = None

    def _note(self, log: SessionLog, kind: int, stream: Stream, seq: int) -> None:
        if self._closed or log.segment < 0:
            return
        self._append(log, kind, _ACK.pack(_STREAM_CODES[stream], seq))

    def _settle_front(self, log: SessionLog) -> None:
        entries = log.entries
        while entries and entries[0].acked:
            entries.popleft()
            if log.cursor > 0:
                log.cursor -= 1
        if log.finished:
            del self.sessions[log.session_id]
            if not self._closed:
                self._writer.ops.put(("rmtree", log.directory))
            logger.debug("journal: session %s fully acknowledged", log.session_id)
            return
        self._trim(log)

    def _trim(self, log: SessionLog) -> None:
        low = log.entries[0].index if log.entries else self._next_index
        for segment, last in list(log.segment_last.items()):
            if segment != log.segment and last < low:
                del log.segment_last[segment]
                if not self._closed:
                    self._writer.ops.put(("unlink", self._segment_path(log, segment)))

    # --- sending support ------------------------------------------------------------------

    def rewind(self) -> None:
        """A new connection: every unacknowledged entry is to be sent again, in order."""
        for log in self.sessions.values():
            log.cursor = 0

    def next_unsent(self) -> Entry | None:
        """The next entry to send on this connection (oldest session first), or None."""
        for log in self.sessions.values():
            entry = log.next_unsent()
            if entry is not None:
                return entry
        return None

    def mark_sent(self, entry: Entry, connection: int, position: int) -> None:
        log = self.sessions.get(entry.session_id)
        entry.sent_on = connection
        entry.sent_pos = position
        if log is not None and log.next_unsent() is entry:
            log.cursor += 1

    def first_unsent_index(self) -> int:
        """The smallest index of an entry not yet sent on this connection (or past the end)."""
        pending = (log.next_unsent() for log in self.sessions.values())
        return min((e.index for e in pending if e is not None), default=self._next_index)

    @property
    def next_index(self) -> int:
        """The index the next entry will take."""
        return self._next_index

    def unfinished_sessions(self) -> list[str]:
        """Sessions that still have unacknowledged items or no acknowledged summary."""
        return list(self.sessions)

    def upcoming(self, limit: int) -> Iterator[Entry]:
        """Up to ``limit`` entries not yet sent on this connection, in send order."""
        count = 0
        for log in self.sessions.values():
            for i in range(log.cursor, len(log.entries)):
                entry = log.entries[i]
                if entry.acked:
                    continue
                yield entry
                count += 1
                if count >= limit:
                    return

    async def load(self, entries: list[Entry]) -> None:
        """Read the payloads of ``entries`` back from disk (in a worker thread, a small batch
        at a time so the GIL is held only briefly). An unreadable entry is settled (logged)."""
        missing = [e for e in entries if e.payload is None and not e.acked]
        unreadable: list[Entry] = []
        for start in range(0, len(missing), _LOAD_BATCH):
            batch = missing[start : start + _LOAD_BATCH]
            loaded = await asyncio.to_thread(self._read_payloads, batch)
            for entry, payload in zip(batch, loaded, strict=True):
                if entry.acked:
                    continue
                if payload is None:
                    logger.error(
                        "journal: %s %s of session %s cannot be read back; it is given up",
                        entry.stream, entry.seq, entry.session_id,
                    )  # fmt: skip
                    self.settle(entry)
                    unreadable.append(entry)
                    continue
                entry.payload = payload
                self.held_bytes += entry.held_bytes
        if unreadable:
            # A journaled item that cannot be read back is lost: say so, never silently.
            self.lost.extend(unreadable)
            for callback in list(self.on_unreadable):
                callback(unreadable)

    def _read_payloads(self, batch: list[Entry]) -> list[Payload | None]:
        out: list[Payload | None] = []
        for entry in batch:
            log = self.sessions.get(entry.session_id)
            path = (log.directory if log is not None else self.directory / entry.session_id) / (
                f"{entry.segment:08d}.seg"
            )
            try:
                with path.open("rb") as handle:
                    handle.seek(entry.offset - _RECORD.size)
                    raw = handle.read(_RECORD.size + entry.length)
                out.append(self._decode_entry(entry, raw))
            except (OSError, ValueError, TelemetryError, LinkProtocolError) as exc:
                logger.error("journal read of %s: %s", path, exc)
                out.append(None)
        return out

    @staticmethod
    def _decode_entry(entry: Entry, raw: bytes) -> Payload:
        kind, length, crc = _RECORD.unpack_from(raw)
        payload = raw[_RECORD.size :]
        if length != len(payload) or zlib.crc32(payload, zlib.crc32(_PREFIX.pack(kind, length))) \
                != crc:  # fmt: skip
            raise ValueError(f"record of {entry.stream} {entry.seq}: CRC mismatch")
        return _decode_payload(entry.session_id, kind, payload)

    # --- recovery -----------------------------------------------------------------------------

    def _recover_session(self, directory: Path) -> SessionLog | None:
        segments: list[tuple[int, Path]] = []
        for path in directory.iterdir():
            match = _SEGMENT_NAME.match(path.name)
            if match:
                segments.append((int(match.group(1)), path))
        segments.sort()
        if not segments:
            shutil.rmtree(directory, ignore_errors=True)
            return None
        log = SessionLog(directory.name, directory)
        checkpoint_taken = False  # only the oldest segment's checkpoint counts (see _rotate)
        for position, (number, path) in enumerate(segments):
            last = position == len(segments) - 1
            parsed = self._read_segment(path, directory.name, number, last)
            if parsed is None:
                continue
            log.segment_last[number] = -1
            for kind, offset, length, payload in parsed.records:
                if kind == _K_CHECKPOINT:
                    if not checkpoint_taken and not log.entries and log.tally.n_samples == 0:
                        try:
                            log.tally = SessionTally.from_json(json.loads(bytes(payload)))
                        except (ValueError, KeyError, TypeError) as exc:
                            logger.error("journal checkpoint in %s unreadable: %s", path, exc)
                    checkpoint_taken = True
                    continue
                self._recover_record(log, number, (kind, offset, length, payload), path)
            log.segment = number
        # New records go into a fresh segment; the old ones are only read.
        log.segment_size = self.segment_bytes
        for entry in log.entries:
            if entry.stream == "telemetry" and entry.seq <= log.telemetry_acked:
                entry.acked = True
        log.entries = deque(entry for entry in log.entries if not entry.acked)
        return log

    def _recover_record(
        self, log: SessionLog, segment: int, record: tuple[int, int, int, memoryview], path: Path
    ) -> None:
        kind, offset, length, payload = record
        where = {"segment": segment, "offset": offset, "length": length}
        try:
            if kind == _K_TELEMETRY:
                chunk = _chunk_from_payload(log.session_id, payload)
                log.tally.fold(chunk)
                self._recovered_entry(log, "telemetry", chunk.seq, **where)
            elif kind == _K_EVENT:
                (seq,) = _SEQ.unpack_from(payload)
                log.tally.note_event(seq)
                self._recovered_entry(log, "event", seq, **where)
            elif kind == _K_SUMMARY:
                log.has_summary = True
                self._recovered_entry(log, "summary", 0, **where)
            elif kind in (_K_ACK, _K_SETTLED):
                code, seq = _ACK.unpack_from(payload)
                stream = _STREAMS[code]
                if kind == _K_ACK and stream == "telemetry":
                    log.telemetry_acked = max(log.telemetry_acked, seq)
                    return
                if kind == _K_ACK and stream == "summary":
                    log.summary_acked = True
                for entry in log.entries:
                    if entry.stream == stream and entry.seq == seq:
                        entry.acked = True
            else:
                logger.error("journal %s: unknown record kind %r skipped", path, chr(kind))
        except (struct.error, KeyError, ValueError, TelemetryError) as exc:
            logger.error("journal %s: a record at %d is unreadable (%s); skipped", path, offset,
                         exc)  # fmt: skip

    def _recovered_entry(
        self, log: SessionLog, stream: Stream, seq: int, *, segment: int, offset: int, length: int
    ) -> None:
        index = self._next_index
        self._next_index += 1
        log.segment_last[segment] = index
        log.entries.append(Entry(index, log.session_id, stream, seq, segment, offset, length,
                                 None))  # fmt: skip

    def _read_segment(self, path: Path, session_id: str, number: int, last: bool) -> _Parsed | None:
        try:
            data = path.read_bytes()
        except OSError as exc:
            logger.error("journal segment %s unreadable: %s", path, exc)
            return None
        header = _SEGMENT_HEADER.size
        if len(data) < header:
            logger.warning("journal segment %s has no header; removed", path)
            path.unlink(missing_ok=True)
            return None
        magic, version, text_length = _SEGMENT_HEADER.unpack_from(data)
        if magic != _MAGIC or version != _VERSION:
            logger.error("journal segment %s is not a version %d journal; skipped", path, _VERSION)
            return None
        try:
            meta = json.loads(data[header : header + text_length])
            if meta.get("session_id") != session_id or meta.get("segment") != number:
                raise ValueError(f"header names {meta}")
        except ValueError as exc:
            logger.error("journal segment %s: bad header (%s); skipped", path, exc)
            return None
        parsed = _Parsed()
        view = memoryview(data)
        position = header + text_length
        while position < len(data):
            if len(data) - position < _RECORD.size:
                break
            kind, length, crc = _RECORD.unpack_from(data, position)
            start = position + _RECORD.size
            end = start + length
            if length > _MAX_RECORD_BYTES or end > len(data):
                break
            payload = view[start:end]
            if zlib.crc32(payload, zlib.crc32(_PREFIX.pack(kind, length))) != crc:
                if not last or end < len(data):
                    logger.error("journal %s: CRC mismatch at byte %d; the rest of the segment "
                                 "is skipped", path, position)  # fmt: skip
                    return parsed
                break
            parsed.records.append((kind, start, length, payload))
            position = end
        if position < len(data):
            if last:
                logger.warning("journal %s: torn record at byte %d cut off", path, position)
                with path.open("r+b") as handle:
                    handle.truncate(position)
            else:
                logger.error("journal %s: unreadable tail from byte %d", path, position)
        return parsed


def _decode_payload(session_id: str, kind: int, payload: bytes) -> Payload:
    if kind == _K_TELEMETRY:
        return _chunk_from_payload(session_id, payload)
    try:
        if kind == _K_EVENT:
            return Event.model_validate_json(payload[_SEQ.size :])
        if kind == _K_SUMMARY:
            return Summary.model_validate_json(payload)
    except ValidationError as exc:
        raise ValueError(f"journal record does not validate: {exc}") from exc
    raise ValueError(f"record kind {chr(kind)!r} carries no payload")
