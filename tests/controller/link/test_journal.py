"""The local journal: durability before sending, recovery after a restart, trimming, tallies."""

from __future__ import annotations

import asyncio
import logging
import math
from pathlib import Path

import numpy as np
import pytest

from controller.clock import SimClock
from controller.device import load_default_device
from controller.features import FeatureAccumulator, compute_features
from controller.link.journal import Journal, JournalError
from controller.link.messages import Event, Summary, SummaryReport
from controller.link.tally import SessionTally, _accumulator_state, _restore_accumulator
from controller.loop import ControlLoop, SessionSummary, run_session
from controller.robot.patient import VirtualPatient
from controller.robot.sim import SimRobot
from controller.session import ProgramSpec, SessionSpec, TrajectorySpec
from controller.states import STATE_CODES, State
from controller.telemetry import COLUMN_NAMES, TELEMETRY_COLUMNS, TelemetryChunk
from controller.trajectory import DEFAULT_CIRCLE

DEVICE = load_default_device()
N = 50


def chunk(session_id: str, seq: int, n: int = N, *, seed: int = 0) -> TelemetryChunk:
    """A chunk of ``n`` consecutive ticks from ``seq * n`` with varied, realistic columns."""
    rng = np.random.default_rng(seed * 7919 + seq)
    first = seq * n
    ticks = np.arange(first, first + n)
    arrays: dict[str, np.ndarray] = {
        c.name: rng.normal(0.0, 10.0, n).astype(c.dtype) for c in TELEMETRY_COLUMNS
    }
    arrays["tick"] = ticks
    arrays["t_s"] = ticks * 0.002
    arrays["state"] = np.full(n, STATE_CODES["running"])
    arrays["phase"] = np.ones(n)
    arrays["flags"] = np.zeros(n)
    arrays["cycles"] = np.full(n, seq // 4)
    return TelemetryChunk.from_arrays(session_id, seq, first, arrays)


def state_event(session_id: str, seq: int, tick: int = 0) -> Event:
    return Event(
        session_id=session_id, seq=seq, tick=tick, time_s=tick * 0.002, kind="state",
        state="running", previous_state="ready",
    )  # fmt: skip


def summary_of(session_id: str, n_samples: int, chunks: int) -> Summary:
    return Summary(
        session_id=session_id,
        summary=SummaryReport(
            final_state="stopped", reason="test", duration_s=n_samples * 0.002, cycles=1,
            distance_mm=1.0, mean_speed_mm_s=1.0, rms_error_mm=1.0, n_samples=n_samples,
            first_tick=0, last_tick=n_samples - 1, telemetry_chunks=chunks, events=1,
            dropped_samples=0,
        ),
    )  # fmt: skip


def segments(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.glob("*.seg"))


async def started(directory: Path, **options: int) -> Journal:
    journal = Journal(directory, **options)  # type: ignore[arg-type]
    journal.recover()
    journal.start()
    return journal


async def test_entries_are_durable_only_after_the_writer_reports_them(tmp_path: Path) -> None:
    journal = await started(tmp_path)
    entry = journal.append_telemetry(chunk("s1", 0))
    # The append itself only queued the record: nothing is durable on the caller's thread.
    assert journal.durable_index < entry.index
    await asyncio.wait_for(journal.wait_durable(entry.index), 5.0)
    assert journal.durable_index >= entry.index
    assert (tmp_path / "s1" / "00000000.seg").stat().st_size > N * 8 * len(COLUMN_NAMES) // 2
    await journal.close()


async def test_a_restart_recovers_every_unacknowledged_item_byte_for_byte(tmp_path: Path) -> None:
    journal = await started(tmp_path)
    chunks = [chunk("s1", seq) for seq in range(5)]
    journal.append_event(state_event("s1", 0))
    for item in chunks:
        journal.append_telemetry(item)
    journal.append_event(state_event("s1", 1, tick=200))
    journal.ack("s1", "telemetry", 1)
    journal.ack("s1", "event", 0)
    await journal.close()

    again = Journal(tmp_path)
    assert again.recover() == ["s1"]
    again.start()
    pending = list(again.upcoming(100))
    assert [(e.stream, e.seq) for e in pending] == [
        ("telemetry", 2), ("telemetry", 3), ("telemetry", 4), ("event", 1),
    ]  # fmt: skip
    assert all(e.payload is None for e in pending)
    await again.load(pending)
    for entry, original in zip(pending[:3], chunks[2:], strict=True):
        assert isinstance(entry.payload, TelemetryChunk)
        assert entry.payload == original
    assert pending[3].payload == state_event("s1", 1, tick=200)
    assert again.next_event_seq("s1") == 2
    assert again.unfinished_sessions() == ["s1"]
    await again.close()


async def test_acknowledged_segments_are_trimmed_and_a_finished_session_removed(
    tmp_path: Path,
) -> None:
    journal = await started(tmp_path, segment_bytes=8192)
    for seq in range(12):
        journal.append_telemetry(chunk("s1", seq))
    await journal.flush()
    before = segments(tmp_path / "s1")
    assert len(before) >= 4
    journal.ack("s1", "telemetry", 9)
    await journal.flush()
    after = segments(tmp_path / "s1")
    assert after[0] > before[0]  # the fully acknowledged ones are gone
    assert before[-1] in after  # the current segment stays
    journal.append_summary(summary_of("s1", 12 * N, 12))
    journal.ack("s1", "telemetry", 11)
    journal.ack("s1", "summary", 0)
    assert journal.sessions == {}
    await journal.close()
    assert not (tmp_path / "s1").exists()


async def test_a_torn_tail_is_cut_off_and_the_rest_kept(tmp_path: Path) -> None:
    journal = await started(tmp_path)
    for seq in range(3):
        journal.append_telemetry(chunk("s1", seq))
    await journal.close()
    path = tmp_path / "s1" / "00000000.seg"
    size = path.stat().st_size
    with path.open("r+b") as handle:
        handle.truncate(size - 100)  # a crash in the middle of the last record

    again = Journal(tmp_path)
    again.recover()
    again.start()
    assert [e.seq for e in again.upcoming(10)] == [0, 1]
    assert path.stat().st_size < size - 100
    again.append_telemetry(chunk("s1", 2))  # goes into a fresh segment
    await again.close()
    third = Journal(tmp_path)
    third.recover()
    assert [e.seq for e in third.upcoming(10)] == [0, 1, 2]


async def test_a_corrupt_record_ends_its_segment_and_is_reported(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    journal = await started(tmp_path, segment_bytes=8192)
    for seq in range(6):
        journal.append_telemetry(chunk("s1", seq))
    await journal.close()
    first = tmp_path / "s1" / "00000000.seg"
    data = bytearray(first.read_bytes())
    data[200] ^= 0xFF  # inside the first chunk's columns
    first.write_bytes(bytes(data))
    with caplog.at_level(logging.ERROR, logger="controller.link.journal"):
        again = Journal(tmp_path)
        again.recover()
    assert "CRC mismatch" in caplog.text
    seqs = [e.seq for e in again.upcoming(10)]
    assert 0 not in seqs
    assert seqs == sorted(seqs) and seqs[-1] == 5  # the later segments are intact


async def test_events_must_follow_each_other(tmp_path: Path) -> None:
    journal = await started(tmp_path)
    journal.append_event(state_event("s1", 0))
    with pytest.raises(ValueError, match="expected 1"):
        journal.append_event(state_event("s1", 2))
    with pytest.raises(ValueError, match="session events"):
        journal.append_event(state_event("s1", 1).model_copy(update={"session_id": None}))
    await journal.close()


async def test_telemetry_beyond_the_memory_budget_is_read_back_from_disk(tmp_path: Path) -> None:
    journal = await started(tmp_path, memory_bytes=3 * N * 200)
    chunks = [chunk("s1", seq) for seq in range(8)]
    entries = [journal.append_telemetry(item) for item in chunks]
    held = [e.payload is not None for e in entries]
    assert held[0] and not held[-1]
    assert journal.held_bytes <= 3 * N * 200
    await journal.flush()
    await journal.load(entries)
    assert [e.payload for e in entries] == chunks
    await journal.close()


async def test_a_failing_disk_is_counted_and_does_not_stop_delivery(tmp_path: Path) -> None:
    journal = await started(tmp_path)
    (tmp_path / "s9").write_text("a file where the session directory should go")
    entry = journal.append_telemetry(chunk("s9", 0))
    await asyncio.wait_for(journal.wait_durable(entry.index), 5.0)
    assert journal.failures >= 1
    await journal.close()


def test_an_unusable_directory_is_a_journal_error(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(JournalError, match="journal directory"):
        Journal(blocker / "journal").recover()


def test_a_restored_feature_accumulator_runs_on_identically() -> None:
    rng = np.random.default_rng(4)
    xs = rng.normal(0.0, 30.0, 400).tolist()
    whole = FeatureAccumulator()
    part = FeatureAccumulator()
    for x in xs[:150]:
        whole.add(x)
        part.add(x)
    restored = _restore_accumulator(_accumulator_state(part))
    for x in xs[150:]:
        whole.add(x)
        restored.add(x)
    assert restored.features() == whole.features()
    with pytest.raises(ValueError, match="accumulator state"):
        _restore_accumulator({"_n": 3})


def test_the_tally_folds_only_running_active_samples() -> None:
    item = chunk("s1", 0)
    arrays = {name: np.array(values) for name, values in item.to_arrays().items()}
    arrays["phase"][:10] = 0  # warm-up
    arrays["state"][40:] = STATE_CODES["paused"]
    mixed = TelemetryChunk.from_arrays("s1", 0, 0, arrays)
    tally = SessionTally()
    tally.fold(mixed)
    forces = arrays["mcf_filtered_n"][10:40]
    assert tally.active_samples == 30
    got, expected = tally.features.features(), compute_features(forces.tolist())
    assert got.zc == expected.zc and got.n_samples == expected.n_samples == 30
    for name in ("mav_n", "rms_n", "var_n2", "var_mean_removed_n2"):
        assert getattr(got, name) == pytest.approx(getattr(expected, name), rel=1e-12)
    errors = arrays["error_mm"][10:40]
    report = tally.report("stopped", "test")
    assert report.rms_error_mm == pytest.approx(math.sqrt(np.mean(errors**2)), rel=1e-12)
    steps = np.linalg.norm(
        np.diff(np.stack([arrays["pedal_x_mm"], arrays["pedal_y_mm"], arrays["pedal_z_mm"]]),
                axis=1), axis=0,
    )  # fmt: skip
    assert report.distance_mm == pytest.approx(steps.sum(), rel=1e-12)
    assert report.n_samples == N and report.first_tick == 0 and report.last_tick == N - 1
    assert tally.period_s == pytest.approx(0.002)


async def _loop_session() -> tuple[SessionSummary, list[TelemetryChunk]]:
    clock = SimClock()
    patient = VirtualPatient(seed=5)
    robot = SimRobot(DEVICE, clock.now, patient=patient, seed=5)
    robot.place(DEFAULT_CIRCLE.point_at(0.0))
    loop = ControlLoop(robot, DEVICE, clock)
    await loop.run(until=lambda: loop.state is State.READY, max_ticks=1000)
    spec = SessionSpec(
        session_id="77", mode="motomed", trajectory=TrajectorySpec(kind="circle"),
        duration_s=3.0, program=ProgramSpec(warmup_s=0.5, cooldown_s=0.5),
    )  # fmt: skip
    patient.start_task(spec.trajectory.build(), spec.mode, spec.direction)
    summary = await run_session(loop, spec, max_s=20.0)
    return summary, loop.telemetry.record.drain()


async def test_the_tally_of_a_real_session_equals_the_loops_summary(tmp_path: Path) -> None:
    summary, chunks = await _loop_session()
    tally = SessionTally()
    for item in chunks:
        tally.fold(item)
    report = tally.report(summary.final_state.value, summary.reason)
    assert summary.features is not None
    assert report.n_samples == summary.samples
    assert report.last_tick == summary.last_tick
    assert report.cycles == summary.cycles
    assert report.telemetry_chunks == summary.telemetry_chunks
    assert report.duration_s == pytest.approx(summary.duration_s, rel=1e-12)
    assert report.distance_mm == pytest.approx(summary.distance_mm, rel=1e-12)
    assert report.rms_error_mm == pytest.approx(summary.rms_error_mm, rel=1e-12)
    assert report.mean_speed_mm_s == pytest.approx(summary.mean_speed_mm_s, rel=1e-12)
    assert report.mav_n == pytest.approx(summary.features.mav_n, rel=1e-12)
    assert report.var_n2 == pytest.approx(summary.features.var_n2, rel=1e-12)
    assert report.zc == summary.features.zc
    assert report.dropped_samples == 0


async def test_an_interrupted_session_is_summarised_from_its_journal_after_trimming(
    tmp_path: Path,
) -> None:
    summary, chunks = await _loop_session()
    journal = await started(tmp_path, segment_bytes=16384)
    journal.append_event(state_event("77", 0))
    for item in chunks:
        journal.append_telemetry(item)
    journal.ack("77", "telemetry", len(chunks) // 2)  # trims the first segments
    journal.ack("77", "event", 0)
    await journal.close()
    assert not (tmp_path / "77" / "00000000.seg").exists()

    again = Journal(tmp_path)
    assert again.recover() == ["77"]
    again.start()
    again.close_interrupted("77", "the controller restarted")
    entries = list(again.upcoming(1000))
    assert (entries[-2].stream, entries[-1].stream) == ("event", "summary")
    final = entries[-1].payload
    assert isinstance(final, Summary)
    report = final.summary
    assert report.final_state == "aborted"
    assert report.n_samples == summary.samples
    assert report.cycles == summary.cycles
    assert report.distance_mm == pytest.approx(summary.distance_mm, rel=1e-12)
    assert summary.features is not None
    assert report.rms_n == pytest.approx(summary.features.rms_n, rel=1e-12)
    assert report.events == 2  # the state event before the restart and the restart event
    restart = entries[-2].payload
    assert isinstance(restart, Event) and restart.seq == 1
    assert restart.safety is not None and restart.safety.kind == "controller_restart"
    assert restart.safety.message.startswith("the controller restarted; the journal holds ")
    with pytest.raises(ValueError, match="already has its summary"):
        again.close_interrupted("77", "twice")
    await again.close()
