"""A failing disk never loses a sample silently (issue 9, part 4).

ENOSPC and EIO are injected into the journal's writer two ways: by making its ``write`` (or
``fsync``) fail, and, where the machine allows mounting, with a real tiny tmpfs that fills up.
Each test proves that what was journaled before the failure survives a restart, that what
was acknowledged is at the backend, that the failure is a ``journal_failed`` safety event that
stops the session and holds (reaching the backend), and that no sample the loop recorded is
missing from the backend unless an event names it.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import os
import subprocess
import uuid
from collections.abc import AsyncIterator, Iterator
from pathlib import Path

import pytest

import controller.link.journal as journal_module
from controller.link.journal import BYTES_PER_SAMPLE, Journal
from controller.link.messages import Resume, Start, Stop
from controller.link.storage import check_room, reserve_bytes
from controller.loop import PauseCause
from controller.states import State
from controller.telemetry import DEFAULT_CHUNK_SAMPLES
from tests.controller.link.fake_backend import FakeBackend, until
from tests.controller.link.test_client import Rig, spec
from tests.controller.link.test_journal import chunk, started


class FailingWrites:
    """Replaces the journal writer's ``write``: passes until ``arm(error)``, then fails, after
    writing ``partial`` bytes of the first record it refuses (a torn write)."""

    def __init__(self) -> None:
        self.error: int | None = None
        self.partial = 0
        self.refused = 0
        self._real = journal_module._write

    def arm(self, error: int, partial: int = 0) -> None:
        self.partial = partial
        self.error = error

    def __call__(self, fd: int, data: bytes | memoryview) -> int:
        if self.error is None:
            return self._real(fd, data)
        if self.partial and self.refused == 0 and len(data) > self.partial:
            self.refused += 1
            return self._real(fd, bytes(data[: self.partial]))
        self.refused += 1
        raise OSError(self.error, os.strerror(self.error))


@pytest.fixture
async def backend() -> AsyncIterator[FakeBackend]:
    fake = FakeBackend()
    await fake.start()
    yield fake
    await fake.stop()


@pytest.fixture
def failing(monkeypatch: pytest.MonkeyPatch) -> FailingWrites:
    fake = FailingWrites()
    monkeypatch.setattr(journal_module, "_write", fake)
    return fake


def ticks_of(chunks: dict[int, object]) -> list[int]:
    out: list[int] = []
    for seq in sorted(chunks):
        c = chunks[seq]
        first, n = c.first_tick, c.n_samples  # type: ignore[attr-defined]
        out.extend(range(first, first + n))
    return out


# --- the journal alone -------------------------------------------------------------------------


@pytest.mark.parametrize("error", [errno.ENOSPC, errno.EIO])
@pytest.mark.parametrize("partial", [0, 37], ids=["clean", "torn"])
async def test_a_failed_write_keeps_what_was_journaled_and_names_the_rest(
    tmp_path: Path, failing: FailingWrites, error: int, partial: int
) -> None:
    journal = await started(tmp_path)
    failures: list[object] = []
    journal.on_failure.append(failures.append)
    before = [journal.append_telemetry(chunk("s1", seq)) for seq in range(5)]
    await journal.flush()
    assert journal.durable_index == before[-1].index and journal.failure is None
    failing.arm(error, partial)
    after = [journal.append_telemetry(chunk("s1", seq)) for seq in range(5, 9)]
    await until(lambda: journal.failure is not None, 5.0)
    failure = journal.failure
    assert failure is not None and failure.errno == error
    assert os.strerror(error) in failure.message
    assert failure.first_index == after[0].index
    assert failures == [failure]  # reported once
    # Nothing after the failure counts as durable, all of it stays in memory and sendable.
    assert journal.durable_index < after[0].index
    assert all(e.payload is not None for e in after)
    assert journal.sendable_index >= after[-1].index
    assert journal.lost == []
    text = journal.describe_failure()
    assert "chunk 5 of session s1" in text and "memory only" in text
    # Further appends are not even attempted (a record behind a missing one would lie).
    refused = failing.refused
    journal.append_telemetry(chunk("s1", 9))
    await asyncio.sleep(0.1)
    assert failing.refused == refused
    await journal.close()

    # A restart finds every chunk journaled before the failure, whole, and nothing torn.
    failing.error = None
    again = Journal(tmp_path)
    assert again.recover() == ["s1"]
    entries = list(again.sessions["s1"].entries)
    assert [e.seq for e in entries] == [0, 1, 2, 3, 4]
    again.start()
    await again.load(entries)
    assert [e.payload for e in entries] == [chunk("s1", seq) for seq in range(5)]
    await again.close()


async def test_a_failed_fsync_counts_nothing_of_its_batch_as_durable(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    journal = await started(tmp_path)
    first = journal.append_telemetry(chunk("s1", 0))
    await journal.flush()
    real_fsync = os.fsync

    def failing_fsync(fd: int) -> None:
        raise OSError(errno.EIO, os.strerror(errno.EIO))

    monkeypatch.setattr(journal_module.os, "fsync", failing_fsync)
    second = journal.append_telemetry(chunk("s1", 1))
    await until(lambda: journal.failure is not None, 5.0)
    monkeypatch.setattr(journal_module.os, "fsync", real_fsync)
    assert journal.failure is not None and journal.failure.errno == errno.EIO
    assert journal.durable_index == first.index < second.index
    assert journal.failure.first_index == second.index
    assert second.payload is not None and journal.sendable_index >= second.index
    await journal.close()


async def test_telemetry_that_was_neither_on_disk_nor_in_memory_is_named_as_lost(
    tmp_path: Path, failing: FailingWrites
) -> None:
    journal = await started(tmp_path, memory_bytes=0)  # every chunk lives on disk only
    failing.arm(errno.ENOSPC)
    entries = [journal.append_telemetry(chunk("s1", seq)) for seq in range(3)]
    assert all(e.payload is None for e in entries)
    await until(lambda: journal.failure is not None, 5.0)
    assert sorted(e.seq for e in journal.lost) == [0, 1, 2]
    assert "LOST: 3 telemetry chunk(s) (seq 0–2)" in journal.describe_failure()
    # From the failure on, chunks are held in memory whatever the budget.
    later = journal.append_telemetry(chunk("s1", 3))
    assert later.payload is not None
    await journal.close()


# --- the free-space reserve --------------------------------------------------------------------


def test_the_reserve_is_ten_minutes_of_journal_at_the_sessions_rate() -> None:
    row = sum(len(v) for v in chunk("s", 0, 1).columns.values())
    assert row <= BYTES_PER_SAMPLE < row + 10
    assert reserve_bytes(600.0, 0.002) == 300_000 * BYTES_PER_SAMPLE
    assert reserve_bytes(600.0, 0.01) == 60_000 * BYTES_PER_SAMPLE
    assert reserve_bytes(0.0, 0.002) == 0


def test_a_directory_without_room_or_not_writable_is_refused_in_one_line(tmp_path: Path) -> None:
    assert check_room(tmp_path / "journal", 1, 600.0) is None
    no_room = check_room(tmp_path, 1 << 62, 600.0)
    assert no_room is not None and "\n" not in no_room
    assert "free, less than the" in no_room and "reserve (600 s of journal)" in no_room
    blocker = tmp_path / "file"
    blocker.write_text("")
    not_writable = check_room(blocker / "journal", 1, 600.0)
    assert not_writable is not None and "not writable" in not_writable
    assert "\n" not in not_writable


async def test_a_start_without_the_reserve_is_refused_with_the_reason(
    tmp_path: Path, backend: FakeBackend
) -> None:
    async with Rig(tmp_path, backend, journal_reserve_s=1e12) as rig:
        await backend.send(Start(request_id="r1", spec=spec("81")))
        await until(lambda: bool(backend.errors()))
        assert rig.loop.session_id is None
    (error,) = backend.errors()
    assert error.request_id == "r1" and "less than the" in error.reason


# --- through the loop and the link -------------------------------------------------------------


async def test_a_journal_failure_stops_the_session_holds_and_loses_nothing(
    tmp_path: Path, backend: FakeBackend, failing: FailingWrites
) -> None:
    async with Rig(tmp_path, backend) as rig:
        await backend.send(Start(request_id="r1", spec=spec("82", duration_s=60.0)))
        await until(lambda: len(backend.chunks.get("82", {})) >= 5, 20.0)
        failing.arm(errno.ENOSPC, partial=11)
        await until(lambda: rig.loop.state is State.PAUSED, 10.0)
        session = rig.loop._session
        assert session is not None and session.pause_cause is PauseCause.JOURNAL
        await until(lambda: any(e.safety is not None and e.safety.kind == "journal_failed"
                                for e in backend.events["82"].values()), 10.0)  # fmt: skip
        # Holding: a resume and a new session are refused while the journal cannot write.
        await backend.send(Resume(request_id="r2", session_id="82"))
        await until(lambda: any(e.request_id == "r2" for e in backend.errors()))
        assert rig.loop.state is State.PAUSED
        await backend.send(Stop(request_id="r3", session_id="82"))
        await until(lambda: "82" in backend.summaries and not rig.journal.sessions, 20.0)
        await backend.send(Start(request_id="r4", spec=spec("83")))
        await until(lambda: any(e.request_id == "r4" for e in backend.errors()))
    errors = {e.request_id: e.reason for e in backend.errors()}
    assert "journal failed" in errors["r2"]
    assert "journal cannot be written" in errors["r4"] and "restart" in errors["r4"]
    event = next(e.safety for e in backend.events["82"].values()
                 if e.safety is not None and e.safety.kind == "journal_failed")  # fmt: skip
    assert event is not None
    assert "No space left on device" in event.message and event.value == errno.ENOSPC
    assert "memory only" in event.message and "LOST" not in event.message
    summary = backend.summaries["82"].summary
    # Every sample the loop recorded reached the backend: contiguous ticks from 0.
    assert ticks_of(backend.chunks["82"]) == list(range(summary.n_samples))
    assert sorted(backend.chunks["82"]) == list(range(summary.telemetry_chunks))
    assert sorted(backend.events["82"]) == list(range(summary.events))
    assert backend.states("82") == ["running", "paused", "stopped"]


async def test_with_the_backend_down_a_restart_recovers_every_journaled_sample(
    tmp_path: Path, backend: FakeBackend, failing: FailingWrites
) -> None:
    """The backend stops storing (as if down), the disk fails, the controller dies: what the
    journal held before the failure is recovered whole and resent; the samples after it are
    exactly the ones the ``journal_failed`` event named as in memory only."""
    async with Rig(tmp_path, backend) as rig:
        await backend.send(Start(request_id="r1", spec=spec("84", duration_s=60.0)))
        await until(lambda: len(backend.chunks.get("84", {})) >= 3, 20.0)
        backend.storing = False
        await asyncio.sleep(0.5)
        journaled_before = rig.journal.durable_index
        failing.arm(errno.EIO)
        await until(lambda: rig.loop.state is State.PAUSED, 10.0)
        failure = rig.journal.failure
        assert failure is not None and failure.first_index > journaled_before
        text = rig.journal.describe_failure()
        at_risk = [e for log in rig.journal.sessions.values() for e in log.entries
                   if e.stream == "telemetry" and e.index >= failure.first_index]  # fmt: skip
        durable = [e.seq for log in rig.journal.sessions.values() for e in log.entries
                   if e.stream == "telemetry" and e.index < failure.first_index]  # fmt: skip
        assert at_risk and f"chunk {at_risk[0].seq} of session 84" in text
        # The controller is killed here: no close, nothing more sent.
        for task in rig.tasks:
            task.cancel()
        await asyncio.gather(*rig.tasks, return_exceptions=True)
        rig.tasks = []
    failing.error = None
    again = Journal(tmp_path / "journal")
    assert again.recover() == ["84"]
    recovered = [e.seq for e in again.sessions["84"].entries if e.stream == "telemetry"]
    stored = set(backend.chunks["84"])
    # Nothing journaled is lost: every durable chunk is either stored or recovered for resend,
    assert set(durable) <= set(recovered) | stored
    # and the recovered journal is whole: contiguous with what the backend acknowledged.
    assert sorted(stored | set(recovered)) == list(range(at_risk[0].seq))
    assert again.sessions["84"].tally.last_tick == at_risk[0].seq * DEFAULT_CHUNK_SAMPLES - 1


# --- a real, tiny file system ------------------------------------------------------------------


@contextlib.contextmanager
def tiny_tmpfs(where: Path, size: str) -> Iterator[Path]:
    where.mkdir()
    try:
        mounted = subprocess.run(
            ["mount", "-t", "tmpfs", "-o", f"size={size},mode=0700",
             f"helrr-{uuid.uuid4().hex[:8]}", str(where)],
            capture_output=True, text=True, timeout=10, check=False,
        )  # fmt: skip
    except (OSError, subprocess.TimeoutExpired) as exc:
        pytest.skip(f"cannot mount a tmpfs here: {exc}")
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {mounted.stderr.strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], capture_output=True, timeout=10,
                       check=False)  # fmt: skip


async def test_a_tmpfs_that_fills_up_is_a_journal_failure_and_loses_nothing(
    tmp_path: Path, backend: FakeBackend
) -> None:
    with tiny_tmpfs(tmp_path / "tiny", "160k") as tiny:
        async with Rig(tiny, backend, journal_reserve_s=0.0) as rig:
            # Keep the acknowledged data on disk: the backend stops acknowledging, so the
            # journal grows until the file system is full.
            backend.acks = False
            await backend.send(Start(request_id="r1", spec=spec("85", duration_s=120.0)))
            await until(lambda: rig.journal.failure is not None, 60.0)
            await until(lambda: rig.loop.state is State.PAUSED, 10.0)
            assert rig.journal.failure is not None
            assert rig.journal.failure.errno == errno.ENOSPC
            backend.acks = True
            await backend.send(Stop(request_id="r2", session_id="85"))
            await until(lambda: "85" in backend.summaries, 30.0)
            # The refusal of the next session names the full disk in one line.
            assert rig.client.storage_refusal(0.002) is not None
    summary = backend.summaries["85"].summary
    assert ticks_of(backend.chunks["85"]) == list(range(summary.n_samples))
    kinds = [e.safety.kind for e in backend.events["85"].values() if e.safety is not None]
    assert kinds == ["journal_failed"]


async def test_a_journaled_chunk_that_cannot_be_read_back_is_named_as_lost(
    tmp_path: Path,
) -> None:
    journal = await started(tmp_path, memory_bytes=0)  # chunks live on disk only
    entries = [journal.append_telemetry(chunk("s1", seq)) for seq in range(3)]
    await journal.flush()
    reported: list[list[object]] = []
    journal.on_unreadable.append(reported.append)
    segment = tmp_path / "s1" / "00000000.seg"
    data = bytearray(segment.read_bytes())
    data[entries[1].offset + 40] ^= 0xFF  # as a failing disk returns it: the CRC no longer fits
    segment.write_bytes(bytes(data))
    await journal.load(entries)
    assert [e.seq for e in journal.lost] == [1]
    assert [[e.seq for e in batch] for batch in reported] == [[1]]  # type: ignore[attr-defined]
    assert entries[0].payload is not None and entries[2].payload is not None
    await journal.close()
