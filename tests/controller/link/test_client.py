"""The link client against a fake backend speaking the real protocol over a real WebSocket."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import random
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import pytest

from controller.clock import SimClock
from controller.device import load_default_device
from controller.features import MCFFeatures
from controller.fpvc import DEFAULT_PARAMS
from controller.link.client import MAX_PASSED, Backoff, LinkClient, link_url, summary_message
from controller.link.journal import Journal
from controller.link.messages import Error as ErrorMessage
from controller.link.messages import (
    EStop,
    Hello,
    Pause,
    Reset,
    Resume,
    SetParams,
    Start,
    Status,
    Stop,
    encode,
)
from controller.loop import ControlLoop, RequestRejected, SessionSummary
from controller.robot.sim import SimRobot
from controller.session import SessionSpec, TrajectorySpec
from controller.states import State
from controller.trajectory import DEFAULT_CIRCLE
from tests.controller.link.fake_backend import TOKEN, FakeBackend, PacedClock, until

DEVICE = load_default_device()


class Rig:
    def __init__(self, tmp_path: Path, backend: FakeBackend, **client_options: Any) -> None:
        self.backend = backend
        self.clock = PacedClock()
        self.robot = SimRobot(DEVICE, self.clock.now, seed=2)
        self.robot.place(DEFAULT_CIRCLE.point_at(0.0))
        self.loop = ControlLoop(self.robot, DEVICE, self.clock)
        self.journal = Journal(tmp_path / "journal")
        self.journal.recover()
        options: dict[str, Any] = {
            "url": backend.url, "token": TOKEN, "software_version": "0.1.0-test",
            "backoff": Backoff(initial_s=0.05, max_s=0.2), "seed": 1, "view_port": 8123,
        }  # fmt: skip
        options.update(client_options)
        self.client = LinkClient(self.loop, self.journal, DEVICE, **options)
        self.tasks: list[asyncio.Task[None]] = []

    async def __aenter__(self) -> Rig:
        self.journal.start()
        self.tasks = [
            asyncio.create_task(self.loop.run()),
            asyncio.create_task(self.client.run()),
        ]
        await until(lambda: self.client.connected and self.loop.state is State.READY)
        return self

    async def __aexit__(self, *exc: object) -> None:
        for task in self.tasks:
            task.cancel()
        await asyncio.gather(*self.tasks, return_exceptions=True)
        await self.journal.close()


@pytest.fixture
async def backend() -> AsyncIterator[FakeBackend]:
    fake = FakeBackend()
    await fake.start()
    yield fake
    await fake.stop()


def spec(session_id: str = "41", duration_s: float = 1.0) -> SessionSpec:
    return SessionSpec(
        session_id=session_id, mode="motomed", trajectory=TrajectorySpec(kind="circle"),
        duration_s=duration_s,
    )  # fmt: skip


# --- pure parts --------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("given", "expected"),
    [
        ("http://127.0.0.1:8000", "ws://127.0.0.1:8000/api/v1/robot/link"),
        ("https://clinic.example/", "wss://clinic.example/api/v1/robot/link"),
        ("https://clinic.example/helrr", "wss://clinic.example/helrr/api/v1/robot/link"),
        ("ws://h:1/api/v1/robot/link", "ws://h:1/api/v1/robot/link"),
    ],
)
def test_link_url_from_a_backend_address(given: str, expected: str) -> None:
    assert link_url(given) == expected


@pytest.mark.parametrize("bad", ["127.0.0.1:8000", "ftp://h", "http://", ""])
def test_link_url_refuses_what_is_not_a_url(bad: str) -> None:
    with pytest.raises(ValueError, match="--backend"):
        link_url(bad)


def test_backoff_grows_exponentially_with_jitter_and_a_ceiling() -> None:
    backoff = Backoff(initial_s=0.5, factor=2.0, max_s=8.0, jitter=0.5)
    rng = random.Random(3)
    delays = [backoff.delay_s(n, rng) for n in range(12)]
    for n, delay in enumerate(delays):
        ceiling = min(8.0, 0.5 * 2**n)
        assert ceiling / 2 <= delay <= ceiling
    assert len({round(d, 6) for d in delays[6:]}) > 1  # jittered, not in step
    with pytest.raises(ValueError, match="initial_s"):
        Backoff(initial_s=0.0)
    with pytest.raises(ValueError, match="jitter"):
        Backoff(jitter=1.5)


def test_a_client_refuses_bad_options(tmp_path: Path) -> None:
    loop = ControlLoop(SimRobot(DEVICE, SimClock().now), DEVICE, SimClock())
    journal = Journal(tmp_path)
    with pytest.raises(ValueError, match="token"):
        LinkClient(loop, journal, DEVICE, url="ws://h/x", token=" ", software_version="t")
    with pytest.raises(ValueError, match="status_hz"):
        LinkClient(loop, journal, DEVICE, url="ws://h/x", token="t", software_version="t",
                   status_hz=50.0)  # fmt: skip


# --- against the fake backend -----------------------------------------------------------------


async def test_hello_comes_first_with_the_token_device_state_and_view(
    tmp_path: Path, backend: FakeBackend
) -> None:
    async with Rig(tmp_path, backend) as rig:
        await until(lambda: bool(backend.of(Status)))
    assert backend.authorizations[0] == f"Bearer {TOKEN}"
    first = backend.received[0]
    assert isinstance(first, Hello)
    assert first.device.name == DEVICE.name and first.device.driver == "sim"
    assert first.device.limits["max_pedal_speed_mm_s"] == DEVICE.limits.max_pedal_speed_mm_s
    assert first.view_port == 8123
    assert first.unfinished_sessions == []
    assert rig.client.stats.connections == 1


async def test_a_session_run_over_the_link_arrives_whole_and_is_trimmed(
    tmp_path: Path, backend: FakeBackend
) -> None:
    async with Rig(tmp_path, backend) as rig:
        await backend.send(Start(request_id="r-start", spec=spec("41")))
        await until(lambda: "41" in backend.summaries and not rig.journal.sessions, 20.0)
    summary = backend.summaries["41"].summary
    chunks = backend.chunks["41"]
    assert sorted(chunks) == list(range(summary.telemetry_chunks))
    ticks = [t for seq in sorted(chunks) for t in range(chunks[seq].first_tick,
             chunks[seq].first_tick + chunks[seq].n_samples)]  # fmt: skip
    assert ticks == list(range(summary.n_samples))  # every tick, contiguous, from 0
    assert summary.last_tick == summary.n_samples - 1
    assert sorted(backend.events["41"]) == list(range(summary.events))
    assert backend.states("41")[:1] == ["running"] and backend.states("41")[-1] == "stopped"
    assert summary.final_state == "stopped" and summary.reason == "program complete"
    start_event = backend.events["41"][0]
    assert start_event.tick == 0 and start_event.previous_state == "ready"
    assert not (tmp_path / "journal" / "41").exists()  # acknowledged: trimmed away


async def test_malformed_and_out_of_range_commands_are_refused_with_a_reason(
    tmp_path: Path, backend: FakeBackend
) -> None:
    too_fast = DEFAULT_PARAMS.model_copy(update={"v_max_mm_s": 200.0})  # the device caps 160
    async with Rig(tmp_path, backend) as rig:
        await backend.send("{not json")
        await backend.send(json.dumps({"type": "launch", "request_id": "r-x"}))
        await backend.send(json.dumps({"type": "pause", "request_id": "r-p", "extra": 1}))
        await backend.send(Pause(request_id="r-idle"))  # nothing runs
        await backend.send(Start(request_id="r-big", spec=spec("42").model_copy(
            update={"params": too_fast})))  # fmt: skip
        await backend.send(Start(request_id="r-ok", spec=spec("43", duration_s=30.0)))
        await until(lambda: rig.loop.session_id == "43")
        await backend.send(SetParams(request_id="r-fast", session_id="43", params=too_fast))
        await backend.send(SetParams(request_id="r-other", session_id="99",
                                     params=DEFAULT_PARAMS))  # fmt: skip
        await backend.send(Reset(request_id="r-reset", by="ann"))  # running: nothing to reset
        frame = json.loads(encode(SetParams(request_id="r-range", session_id="43",
                                            params=DEFAULT_PARAMS)))  # fmt: skip
        frame["params"]["f_i_n"] = -5.0
        await backend.send(json.dumps(frame))
        await until(lambda: len(backend.errors()) >= 9)
        errors = {e.request_id: e.reason for e in backend.errors()}
        assert "malformed message" in errors[None]
        assert "malformed" in errors["r-x"]
        assert "extra" in errors["r-p"]
        assert "pause" in errors["r-idle"]
        assert "v_max_mm_s" in errors["r-big"] and "v_max_mm_s" in errors["r-fast"]
        assert "99" in errors["r-other"]
        assert "reset" in errors["r-reset"]
        assert "f_i_n" in errors["r-range"] and "malformed" in errors["r-range"]
        # Still alive and obeying: a good command after all of that works.
        await backend.send(Stop(request_id="r-stop", session_id="43"))
        await until(lambda: "43" in backend.summaries, 20.0)
    assert backend.summaries["43"].summary.reason == "stopped by request"
    assert rig.client.stats.malformed == 4


async def test_a_rejection_at_the_tick_goes_back_as_an_error(
    tmp_path: Path, backend: FakeBackend
) -> None:
    async with Rig(tmp_path, backend) as rig:
        rig.loop.events.put(RequestRejected(5, 0.01, None, "resume", "not now", "r-late"))
        await until(lambda: bool(backend.errors()))
    assert backend.errors()[0] == ErrorMessage(request_id="r-late", reason="resume: not now")


async def test_live_parameters_reach_the_loop_and_come_back_as_a_change(
    tmp_path: Path, backend: FakeBackend
) -> None:
    slower = DEFAULT_PARAMS.model_copy(update={"f_i_n": 14.0})
    async with Rig(tmp_path, backend) as rig:
        await backend.send(Start(request_id="r1", spec=spec("44", duration_s=30.0)))
        await until(lambda: rig.loop.session_id == "44")
        await backend.send(SetParams(request_id="r2", session_id="44", params=slower,
                                     source="web", changed_by="ann"))  # fmt: skip
        await until(lambda: any(e.kind == "parameter_change"
                                for e in backend.events.get("44", {}).values()))  # fmt: skip
        status = rig.loop.status()
        assert status.params == slower
        await backend.send(Stop(request_id="r3", session_id="44"))
        await until(lambda: "44" in backend.summaries, 20.0)
    change = next(e for e in backend.events["44"].values() if e.kind == "parameter_change")
    assert change.parameter_change is not None
    assert change.parameter_change.after == slower
    assert change.parameter_change.before == DEFAULT_PARAMS
    assert (change.parameter_change.source, change.parameter_change.changed_by) == ("web", "ann")
    assert change.parameter_change.request_id == "r2"


async def test_a_lost_link_stops_and_holds_and_reconnecting_does_not_resume(
    tmp_path: Path, backend: FakeBackend
) -> None:
    async with Rig(tmp_path, backend) as rig:
        await backend.send(Start(request_id="r1", spec=spec("45", duration_s=60.0)))
        await until(lambda: rig.loop.state is State.RUNNING)
        await backend.drop()
        await until(lambda: rig.loop.state is State.PAUSED)
        await until(lambda: len(backend.hellos) == 2)
        hello = backend.hellos[1]
        assert hello.session_id == "45" and hello.state == "paused"
        assert "45" in hello.unfinished_sessions
        await until(lambda: any(e.kind == "safety" for e in backend.events["45"].values()))
        await asyncio.sleep(0.3)
        assert rig.loop.state is State.PAUSED  # never resumes by itself
        await backend.send(Resume(request_id="r2", session_id="45", by="alice"))
        await until(lambda: rig.loop.state is State.RUNNING)
        await backend.send(EStop(request_id="r3", by="bob"))
        await until(lambda: "45" in backend.summaries, 20.0)
    safety = [e.safety for e in backend.events["45"].values() if e.safety is not None]
    assert safety[0].kind == "link_lost"
    assert backend.states("45") == ["running", "paused", "running", "estop"]
    # Each state change names whose command caused it; the link loss was nobody's.
    states = sorted(
        (e.seq, e.state, e.by) for e in backend.events["45"].values() if e.kind == "state"
    )
    assert [(state, by) for _, state, by in states] == [
        ("running", None), ("paused", None), ("running", "alice"), ("estop", "bob"),
    ]  # fmt: skip
    assert backend.summaries["45"].summary.final_state == "estop"
    assert sorted(backend.chunks["45"]) == list(
        range(backend.summaries["45"].summary.telemetry_chunks)
    )


async def test_unacknowledged_items_are_resent_after_a_reconnect(
    tmp_path: Path, backend: FakeBackend
) -> None:
    async with Rig(tmp_path, backend) as rig:
        await backend.send(Start(request_id="r1", spec=spec("46", duration_s=60.0)))
        await until(lambda: len(backend.chunks.get("46", {})) >= 3)
        backend.storing = False  # what it receives from now on is lost before it is stored
        await until(lambda: len(backend.received_seqs("46")) >= len(backend.chunks["46"]) + 5)
        await backend.drop()
        lost = sorted(set(backend.received_seqs("46")) - set(backend.chunks["46"]))
        assert len(lost) >= 5
        backend.storing = True
        await until(lambda: len(backend.hellos) == 2)
        await until(lambda: set(lost) <= set(backend.chunks["46"]))
        assert rig.client.stats.resent >= len(lost)
        stored_first = backend.received_seqs("46").count(0)
        assert stored_first == 1  # acknowledged before the drop: not sent again
        await backend.send(Stop(request_id="r2", session_id="46"))
        await until(lambda: "46" in backend.summaries and not rig.journal.sessions, 20.0)
    assert sorted(backend.chunks["46"]) == list(
        range(backend.summaries["46"].summary.telemetry_chunks)
    )


class GatedJournal(Journal):
    """A journal whose durability reports wait until the test opens the gate."""

    gate_open = False

    def _set_durable(self, index: int) -> None:
        if self.gate_open:
            super()._set_durable(index)
        else:
            self.pending = max(getattr(self, "pending", -1), index)

    def open_gate(self) -> None:
        self.gate_open = True
        super()._set_durable(self.pending)


async def test_nothing_is_sent_before_it_is_on_disk(tmp_path: Path, backend: FakeBackend) -> None:
    rig = Rig(tmp_path, backend)
    gated = GatedJournal(tmp_path / "gated")
    gated.recover()
    rig.journal = gated
    rig.client = LinkClient(
        rig.loop, gated, DEVICE, url=backend.url, token=TOKEN, software_version="t",
        backoff=Backoff(initial_s=0.05, max_s=0.2),
    )  # fmt: skip
    async with rig:
        await backend.send(Start(request_id="r1", spec=spec("47", duration_s=60.0)))
        await until(lambda: rig.loop.state is State.RUNNING)
        await until(lambda: gated.next_index > 10)
        await asyncio.sleep(0.2)
        assert not backend.chunks and not backend.events  # journaled, not yet durable
        gated.open_gate()
        await until(lambda: len(backend.chunks.get("47", {})) >= 3)


async def test_a_session_held_too_long_without_the_link_is_stopped(
    tmp_path: Path, backend: FakeBackend
) -> None:
    async with Rig(tmp_path, backend, link_hold_s=0.3) as rig:
        await backend.send(Start(request_id="r1", spec=spec("48", duration_s=60.0)))
        await until(lambda: rig.loop.state is State.RUNNING)
        await backend.stop()  # gone for good
        await until(lambda: rig.loop.state is State.STOPPED, 10.0)
        await until(lambda: rig.loop.session_id is None, 10.0)
    log = rig.journal.sessions["48"]
    assert log.has_summary  # kept for when the backend returns


async def test_a_refused_token_is_retried_with_backoff_and_reported(
    tmp_path: Path, backend: FakeBackend
) -> None:
    backend.refuse_token = True
    rig = Rig(tmp_path, backend)
    rig.journal.start()
    task = asyncio.create_task(rig.client.run())
    try:
        await until(lambda: len(backend.authorizations) >= 3)
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        await rig.journal.close()
    assert "1008" in (rig.client.stats.last_error or "")
    assert "unknown robot token" in (rig.client.stats.last_error or "")
    assert not rig.client.connected


async def test_items_never_acknowledged_are_given_up_after_some_connections(
    tmp_path: Path, backend: FakeBackend
) -> None:
    backend.ignored = {3}  # received, never stored nor acknowledged: a permanent gap
    async with Rig(tmp_path, backend) as rig:
        await backend.send(Start(request_id="r1", spec=spec("49", duration_s=60.0)))
        await until(lambda: len(backend.chunks.get("49", {})) >= 6)
        log = rig.journal.sessions["49"]
        for round_ in range(MAX_PASSED):
            # A parameter change gives an acknowledged event after the gap on this connection.
            params = DEFAULT_PARAMS.model_copy(update={"f_i_n": 11.0 + round_})
            await backend.send(SetParams(request_id=f"p{round_}", session_id="49", params=params))
            event_seq = 1 + round_
            # Each lambda is awaited at once, within its iteration.
            await until(lambda: event_seq in backend.events["49"])  # noqa: B023
            if round_ == MAX_PASSED - 1:
                break
            # The client counts the pass when it handles the event's ack, a moment after the
            # backend has the event: wait for it rather than race it.
            await until(
                lambda: log.entries[0].seq == 3 and log.entries[0].passed == round_ + 1  # noqa: B023
            )
            connections = rig.client.stats.connections
            await backend.drop()
            await until(lambda: rig.client.stats.connections > connections)  # noqa: B023
            resends = round_ + 2
            await until(lambda: backend.received_seqs("49").count(3) >= resends)  # noqa: B023
        await until(lambda: rig.client.stats.given_up >= 1)
        assert all(not (e.stream == "telemetry" and e.seq == 3) for e in log.entries)
        await backend.send(Stop(request_id="r2", session_id="49"))
        await until(lambda: "49" in backend.summaries and not rig.journal.sessions, 20.0)
    assert 3 not in backend.chunks["49"]
    assert backend.received_seqs("49").count(3) == MAX_PASSED


def test_summary_message_maps_the_loops_summary() -> None:
    summary = SessionSummary(
        session_id="5", mode="motomed", final_state=State.STOPPED, reason="x" * 300,
        duration_s=2.0, active_s=1.5, cycles=3, active_cycles=2, distance_mm=100.0,
        active_distance_mm=80.0, mean_speed_mm_s=53.3, rms_error_mm=1.2,
        features=MCFFeatures(20.0, 25.0, 630.0, 300.0, 6, 750), first_tick=0, last_tick=999,
        samples=1000, telemetry_chunks=20, dropped_samples=0, spasms=0, safety_events=0,
        overruns=1, final_params=DEFAULT_PARAMS,
    )  # fmt: skip
    report = summary_message(summary, events=7).summary
    assert (report.mav_n, report.rms_n, report.var_n2, report.zc) == (20.0, 25.0, 630.0, 6)
    assert (report.first_tick, report.last_tick, report.n_samples) == (0, 999, 1000)
    assert report.events == 7 and report.telemetry_chunks == 20 and len(report.reason) == 200
    empty = summary_message(
        dataclasses.replace(summary, features=None, samples=0),
        events=1,
    ).summary
    assert empty.mav_n is None and empty.zc is None and empty.first_tick is None


async def test_an_estop_is_confirmed_by_its_request_id_even_when_a_reset_follows_at_once(
    tmp_path: Path, backend: FakeBackend
) -> None:
    """Already in estop, a second e-stop changes no state, and a reset right behind it moves
    the robot on: the stop is confirmed by its request id in a status, with the state now."""
    async with Rig(tmp_path, backend) as rig:
        await backend.send(EStop(request_id="r1"))
        await until(lambda: rig.loop.state is State.ESTOP)
        await backend.send(EStop(request_id="r2"))
        await backend.send(Reset(request_id="r3", by="bob"))
        await until(lambda: any("r2" in s.executed for s in backend.of(Status)), 5.0)
        confirming = next(s for s in backend.of(Status) if "r2" in s.executed)
        assert confirming.state in ("estop", "idle", "ready")
        assert sum("r2" in s.executed for s in backend.of(Status)) == 1  # confirmed once
        assert any("r1" in s.executed for s in backend.of(Status))
