"""The loop's end (``LoopBridge``) and the companion's end (``RemoteLoop``) of the rings, in one
process on virtual time: commands applied at the next tick and acknowledged with it, e-stops
that no queue holds back, full rings counted and nothing lost, a summary after its chunks."""

from __future__ import annotations

import pytest

from controller.channels import (
    COMPANION_BEAT,
    ESTOPS_DONE,
    CommandAck,
    LoopChannels,
    lateness_figures,
)
from controller.clock import SimClock
from controller.device import DEFAULT_DEVICE_PATH, load_device
from controller.fpvc import DEFAULT_PARAMS
from controller.loop import (
    ControlLoop,
    DirectionChanged,
    ParamsChanged,
    RequestRejected,
    SessionSummary,
    StateChanged,
)
from controller.loop_process import LoopBridge
from controller.remote_loop import RemoteLoop
from controller.robot.sim import SimRobot
from controller.session import SessionLimitError, SessionSpec
from controller.states import State, TransitionError
from controller.telemetry import TelemetryChunk

DEVICE = load_device(DEFAULT_DEVICE_PATH)


def spec(session_id: str = "b-1", duration_s: float = 0.4) -> SessionSpec:
    return SessionSpec.model_validate(
        {"session_id": session_id, "mode": "motomed", "duration_s": duration_s}
    )


class Pair:
    """A loop with its bridge and the remote end on the same rings; ``ticks`` runs ticks with
    a boundary after each, as the clock's ``between_ticks`` hook does."""

    def __init__(self, **ring_sizes: int) -> None:
        self.clock = SimClock()
        robot = SimRobot(DEVICE, self.clock.now, seed=1)
        self.loop = ControlLoop(robot, DEVICE, self.clock, approach=False)
        self.channels = LoopChannels.create(**ring_sizes)
        self.bridge = LoopBridge(self.loop, self.channels, now=self.clock.now,
                                 companion_timeout_s=1e9)  # fmt: skip
        self.remote = RemoteLoop(self.channels, DEVICE, self.loop.period_s)
        self.seen: list[object] = []

    async def ticks(self, n: int = 1, *, poll: bool = True) -> None:
        for _ in range(n):
            await self.loop.run_for(1)
            self.bridge.step()
            if poll:
                self.remote.poll()
                self.seen.extend(self.remote.events.drain())

    async def ready(self) -> None:
        self.bridge.step()
        for _ in range(200):
            await self.ticks()
            if self.remote.state is State.READY and self.loop.state is State.READY:
                return
        raise AssertionError("the loop never became ready")

    def close(self) -> None:
        self.channels.close()


@pytest.fixture
def pair() -> Pair:
    rig = Pair()
    yield rig  # type: ignore[misc]
    rig.close()


async def test_a_command_is_applied_at_the_next_tick_and_acknowledged_with_it(
    pair: Pair,
) -> None:
    await pair.ready()
    pair.remote.start(spec(), request_id="r-start")
    assert pair.remote.pending_session_id == "b-1"
    pair.bridge.step()  # the boundary takes it: applied at the tick about to run
    k = pair.loop.tick
    assert pair.loop.state is State.READY
    await pair.ticks(1)
    assert pair.loop.state is State.RUNNING
    acks = [a for a in pair.remote.acks if a.request_id == "r-start"]
    assert acks == [CommandAck("r-start", "start", k)]
    started = [e for e in pair.seen if isinstance(e, StateChanged) and e.request_id == "r-start"]
    assert [e.to_state for e in started] == [State.RUNNING]
    assert pair.remote.session_id == "b-1"

    await pair.ticks(3)
    faster = DEFAULT_PARAMS.model_copy(update={"v_max_mm_s": DEFAULT_PARAMS.v_max_mm_s / 2})
    pair.remote.set_params(faster, by="t", source="web", request_id="r-params")
    pair.bridge.step()
    k = pair.loop.tick
    await pair.ticks(1)
    change = [e for e in pair.seen if isinstance(e, ParamsChanged)]
    assert len(change) == 1 and change[0].request_id == "r-params"
    session_k0 = k - change[0].tick  # the event's tick is the session's
    assert CommandAck("r-params", "set_params", k) in pair.remote.acks
    assert session_k0 >= 0


async def test_a_command_the_loop_refuses_comes_back_as_a_rejection(pair: Pair) -> None:
    await pair.ready()
    pair.remote.resume(request_id="r-resume")  # nothing to resume in ready
    await pair.ticks(2)
    rejected = [e for e in pair.seen if isinstance(e, RequestRejected)]
    assert [(e.request_id, e.request) for e in rejected] == [("r-resume", "resume")]
    assert "resume" in rejected[0].reason


def test_limits_are_refused_at_once_on_the_companions_side(pair: Pair) -> None:
    too_fast = DEFAULT_PARAMS.model_copy(update={"v_max_mm_s": 1e6})
    with pytest.raises(SessionLimitError, match="v_max_mm_s"):
        pair.remote.set_params(too_fast)
    with pytest.raises(TransitionError, match="running or paused"):
        pair.remote.set_params(DEFAULT_PARAMS)


async def test_an_estop_is_carried_out_by_the_next_tick_and_only_then_confirmed(
    pair: Pair,
) -> None:
    await pair.ready()
    pair.remote.start(spec(duration_s=5.0), request_id="r1")
    await pair.ticks(5)
    before = pair.remote.tick
    pair.remote.estop(request_id="e1")
    await pair.ticks(0)
    assert pair.remote.tick == before  # held: not carried out yet
    pair.bridge.step()  # taken at this boundary
    assert pair.remote.tick == before
    await pair.ticks(1)  # the tick runs it; the next boundary confirms
    assert pair.loop.state is State.ESTOP
    assert pair.channels.counters.words[ESTOPS_DONE] == 1
    assert pair.remote.tick > before


async def test_the_estops_requester_is_named_on_its_state_change(pair: Pair) -> None:
    await pair.ready()
    pair.remote.start(spec(duration_s=5.0), request_id="r1")
    await pair.ticks(5)
    pair.remote.estop(request_id="e1", by="therapist1")
    await pair.ticks(3)
    (change,) = [e for e in pair.seen if isinstance(e, StateChanged) and e.to_state is State.ESTOP]
    assert change.by == "therapist1"


async def test_a_full_command_queue_refuses_at_once() -> None:
    rig = Pair(commands_bytes=4096)
    try:
        await rig.ready()
        with pytest.raises(TransitionError, match="command queue is full"):
            for _ in range(100):
                rig.remote.pause(request_id="p")
    finally:
        rig.close()


async def test_a_full_telemetry_ring_is_counted_and_loses_nothing() -> None:
    rig = Pair(telemetry_bytes=24 << 10)  # about two chunks
    try:
        await rig.ready()
        rig.remote.start(spec("full", duration_s=0.6), request_id="r1")
        await rig.ticks(600, poll=False)  # nobody reads: the ring fills
        rig.bridge.publish_status()
        rig.remote.poll()
        report = rig.remote.report_received
        assert report is not None and report.rings.telemetry_full > 0
        chunks: list[TelemetryChunk] = []
        order: list[str] = []
        for _ in range(400):
            await rig.ticks(1)
            for chunk in rig.remote.telemetry.record.drain():
                chunks.append(chunk)
                order.append("chunk")
            order.extend("summary" for e in rig.seen if isinstance(e, SessionSummary))
            if any(isinstance(e, SessionSummary) for e in rig.seen):
                break
            rig.seen.clear()
        summary = next(e for e in rig.seen if isinstance(e, SessionSummary))
        assert [c.seq for c in chunks] == list(range(summary.telemetry_chunks))
        assert sum(c.n_samples for c in chunks) == summary.samples
        assert summary.dropped_samples == 0
        assert order[-1] == "summary"  # after every chunk of its session
    finally:
        rig.close()


async def test_the_loop_counts_every_ticks_lateness_into_the_shared_histogram(
    pair: Pair,
) -> None:
    histogram = pair.channels.lateness
    loop = ControlLoop(SimRobot(DEVICE, pair.clock.now, seed=1), DEVICE, pair.clock,
                       lateness=histogram.add)  # fmt: skip
    await loop.run_for(50)
    counts = histogram.snapshot()
    assert sum(counts) == 50 and counts[0] == 50  # virtual time: every tick on its deadline
    histogram.add(0.00355)  # 3.55 ms: beyond 1.5 T at T = 2 ms
    figures = lateness_figures(
        [b - a for a, b in zip(counts, histogram.snapshot(), strict=True)], 0.002
    )
    assert figures["ticks"] == 1
    assert figures["late_15_per_10k"] == 10_000
    assert figures["late_max"] == pytest.approx(3.56)
    assert figures["overruns"] == 1


async def test_the_companions_heartbeat_is_watched_from_its_first_beat() -> None:
    rig = Pair()
    rig.bridge.companion_timeout_s = 0.5
    try:
        await rig.ticks(400, poll=False)  # 0.8 s of ticks: the companion has not begun yet
        assert rig.bridge.companion_lost is None
        rig.channels.counters.words[COMPANION_BEAT] += 1
        await rig.ticks(400, poll=False)  # then silent for 0.8 s
        assert rig.bridge.companion_lost is not None
        assert "no heartbeat" in rig.bridge.companion_lost
        assert not rig.loop.link_ok  # as on link loss; idle, so the loop is asked to exit
    finally:
        rig.close()


async def test_a_reversal_crosses_the_rings_at_the_next_tick_and_its_flip_comes_back(
    pair: Pair,
) -> None:
    await pair.ready()
    pair.remote.reverse(request_id="r-early")  # nothing runs yet: refused by the loop
    await pair.ticks(2)
    rejected = [e for e in pair.seen if isinstance(e, RequestRejected)]
    assert [(e.request_id, e.request) for e in rejected] == [("r-early", "reverse")]
    pair.remote.start(spec(duration_s=2.0), request_id="r-start")
    await pair.ticks(50)
    pair.remote.reverse(request_id="r-rev", by="therapist1")
    pair.bridge.step()
    k = pair.loop.tick
    await pair.ticks(1)
    assert CommandAck("r-rev", "reverse", k) in pair.remote.acks
    await pair.ticks(300)  # the pedal (still at its start) is at rest at once
    flips = [e for e in pair.seen if isinstance(e, DirectionChanged)]
    assert [(e.direction, e.cause, e.by, e.request_id) for e in flips] == [
        ("cw", "therapist", "therapist1", "r-rev"),
    ]  # fmt: skip
