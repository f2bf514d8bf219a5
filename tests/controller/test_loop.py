from __future__ import annotations

import asyncio
import importlib.machinery
import math
import os
import subprocess
import sys
from collections.abc import Callable, Iterable

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller import core
from controller.clock import SimClock
from controller.device import DeviceConfig, load_default_device
from controller.fpvc import FPVCParams
from controller.kinematics import Vec3
from controller.loop import (
    CommandLimits,
    ControlLoop,
    LoopEvent,
    ParamsChanged,
    PauseCause,
    PhaseChanged,
    RequestRejected,
    SessionSummary,
    StateChanged,
    limit_command,
    run_session,
)
from controller.robot.base import RobotError, RobotState
from controller.robot.patient import PatientProfile, VirtualPatient
from controller.robot.sim import SimRobot
from controller.safety import SafetyEvent, SupervisorFlags
from controller.session import SessionLimitError, SessionSpec
from controller.states import STATE_CODES, Phase, State, TransitionError
from controller.telemetry import TelemetryChunk

DEVICE = load_default_device()
LIMITS = DEVICE.limits
CIRCLE_START: Vec3 = (0.0, -670.0, 620.0)  # 50 mm outside the default circle
LINE_START: Vec3 = (0.0, -725.0, 400.0)  # 93.57 mm above the default line


class RecordingRobot:
    """A SimRobot whose commands are recorded with the clock time they were sent at."""

    def __init__(self, sim: SimRobot, clock: SimClock) -> None:
        self.sim = sim
        self.clock = clock
        self.commands: list[tuple[float, Vec3]] = []
        self.estops = 0

    async def read(self) -> RobotState:
        return await self.sim.read()

    async def command(self, velocities_mm_s: Vec3) -> None:
        self.commands.append((self.clock.now(), velocities_mm_s))
        await self.sim.command(velocities_mm_s)

    async def enable(self) -> None:
        await self.sim.enable()

    async def disable(self) -> None:
        await self.sim.disable()

    async def estop(self) -> None:
        self.estops += 1
        await self.sim.estop()

    def emergency_halt(self) -> None:
        self.sim.emergency_halt()

    def command_at(self, t_s: float) -> Vec3:
        """The last command sent at or before ``t_s``."""
        sent = [c for t, c in self.commands if t <= t_s + 1e-12]
        return sent[-1]


class Rig:
    """A simulated robot with a virtual patient, its control loop and the clock."""

    def __init__(
        self,
        *,
        start: Vec3 = CIRCLE_START,
        profile: PatientProfile | None = None,
        patient: bool = True,
        device: DeviceConfig = DEVICE,
        seed: int = 3,
        **loop_options: object,
    ) -> None:
        self.clock = SimClock()
        self.patient = VirtualPatient(profile, seed=seed) if patient else None
        self.sim = SimRobot(device, self.clock.now, patient=self.patient, seed=seed)
        self.sim.place(start)
        self.robot = RecordingRobot(self.sim, self.clock)
        # These tests judge the FPVC phases from off-path starts, as the paper's experiments do;
        # the approach that precedes them by default is tested in test_approach_loop.py.
        loop_options.setdefault("approach", False)
        self.loop = ControlLoop(self.robot, device, self.clock, **loop_options)  # type: ignore[arg-type]
        self.seen: list[LoopEvent] = []

    async def ready(self) -> None:
        await self.loop.run(until=lambda: self.loop.state is State.READY, max_ticks=200)
        assert self.loop.state is State.READY

    def begin(self, spec: SessionSpec) -> None:
        self.loop.start(spec)
        if self.patient is not None:
            self.patient.start_task(spec.trajectory.build(), spec.mode, spec.direction)

    async def run_s(self, seconds: float) -> None:
        await self.loop.run_for(round(seconds / self.loop.period_s))

    async def play(
        self, end_s: float, actions: dict[float, Callable[[], object]] | None = None
    ) -> None:
        """Run without a break until clock time ``end_s``, calling each action between the
        ticks once the clock reaches its time (s), as another task would."""
        pending = sorted((actions or {}).items())

        def until() -> bool:
            now = self.clock.now()
            while pending and now >= pending[0][0] - 1e-9:
                pending.pop(0)[1]()
            return now >= end_s - 1e-9

        await self.loop.run(until=until, max_ticks=10**7)

    def events(self) -> list[LoopEvent]:
        self.seen.extend(self.loop.events.drain())
        return self.seen

    def of(self, kind: type) -> list:  # type: ignore[type-arg]
        return [e for e in self.events() if isinstance(e, kind)]


def spec(**overrides: object) -> SessionSpec:
    data: dict[str, object] = {"session_id": "s-1", "mode": "motomed", "duration_s": 5.0}
    data.update(overrides)
    return SessionSpec.model_validate(data)


def columns(chunks: Iterable[TelemetryChunk]) -> dict[str, np.ndarray]:
    arrays = [c.to_arrays() for c in chunks]
    return {name: np.concatenate([a[name] for a in arrays]) for name in arrays[0]}


async def test_loop_arms_then_a_session_runs_its_program_and_stops() -> None:
    rig = Rig()
    await rig.ready()
    session = spec(duration_s=3.0, program={"warmup_s": 1.0, "cooldown_s": 1.0})
    rig.begin(session)
    summary = await run_session(rig.loop, session, max_s=20.0)

    assert summary.final_state is State.STOPPED and summary.reason == "program complete"
    phases = [e.phase for e in rig.of(PhaseChanged)]
    assert phases == [Phase.WARMUP, Phase.ACTIVE, Phase.COOLDOWN]
    assert summary.active_s == pytest.approx(3.0)
    assert summary.features is not None and summary.features.n_samples == 1500
    assert summary.mean_speed_mm_s > 10.0
    assert summary.dropped_samples == 0

    data = columns(rig.loop.telemetry.record.drain())
    ticks = data["tick"]
    # Every tick from 0 to the last, once, on the integer grid t = k·T.
    np.testing.assert_array_equal(ticks, np.arange(summary.last_tick + 1))
    np.testing.assert_allclose(data["t_s"], ticks * 0.002)
    assert summary.samples == len(ticks)
    phase = data["phase"]
    running = data["state"] == STATE_CODES["running"]
    assert np.count_nonzero(running & (phase == 0)) == 500
    assert np.count_nonzero(running & (phase == 1)) == 1500
    assert np.count_nonzero(running & (phase == 2)) == 500
    # After the program the actuators ramp to rest while the session records on.
    assert data["state"][-1] == STATE_CODES["stopped"]
    assert np.all(np.abs(data["vel1_mm_s"][-1:]) <= 0.5)
    assert rig.robot.commands[-1][1] == (0.0, 0.0, 0.0)


async def test_session_given_at_construction_starts_once_ready() -> None:
    session = spec(duration_s=0.5)
    rig = Rig(spec=session)
    summary = await run_session(rig.loop, session, max_s=5.0)
    assert summary.session_id == "s-1" and summary.active_s == pytest.approx(0.5)


async def test_cpm_normal_velocity_pulls_the_pedal_onto_the_line() -> None:
    rig = Rig(start=LINE_START)
    await rig.ready()
    session = spec(mode="cpm", duration_s=4.0)
    rig.begin(session)
    await rig.run_s(4.5)
    data = columns(rig.loop.telemetry.record.drain())
    error = data["error_mm"]
    assert error[0] == pytest.approx(-93.57, abs=0.1)
    # k_n = 1 s⁻¹: the paper reaches 10 % of the initial error in 2.31–2.35 s; the lagged
    # actuators add a few tens of milliseconds.
    t_10 = data["t_s"][np.argmax(np.abs(error) < 0.1 * 93.57)]
    assert 2.1 < t_10 < 2.8
    assert np.all(np.abs(error[data["t_s"] > 3.5]) < 7.0)


async def test_motomed_turns_the_set_direction() -> None:
    for direction, sign in (("ccw", 1.0), ("cw", -1.0)):
        rig = Rig()
        await rig.ready()
        rig.begin(spec(direction=direction, duration_s=2.0))
        await rig.run_s(2.0)
        data = columns(rig.loop.telemetry.record.drain())
        moving = np.abs(data["v_t_mm_s"]) > 1.0
        assert np.count_nonzero(moving) > 500
        assert np.all(np.sign(data["v_t_mm_s"][moving]) == sign)


@pytest.mark.parametrize("period", [0.005, 0.01])
async def test_sessions_run_at_slower_periods(period: float) -> None:
    rig = Rig()
    await rig.ready()
    session = spec(duration_s=2.0, period_s=period)
    rig.begin(session)
    summary = await run_session(rig.loop, session, max_s=10.0)
    assert rig.loop.period_s == period
    assert summary.active_s == pytest.approx(2.0)
    data = columns(rig.loop.telemetry.record.drain())
    np.testing.assert_allclose(np.diff(data["t_s"]), period)
    # The deadline grid moved to the new period at the session's first tick.
    start_k = next(e for e in rig.of(StateChanged) if e.to_state is State.RUNNING)
    assert start_k.tick == 0
    # The 50 mm start error decays as e^(−k_n t) at every period.
    error = np.abs(data["error_mm"])
    assert error[0] == pytest.approx(50.0, abs=0.5)
    assert np.all(error[data["t_s"] > 1.5] < 0.35 * 50.0)


async def test_deadlines_are_integer_ticks_on_the_clock() -> None:
    rig = Rig(patient=False)
    await rig.loop.run_for(1000)
    assert rig.clock.now() == pytest.approx(999 * 0.002, abs=1e-9)
    assert rig.loop.tick == 1000
    assert rig.loop.overruns == 0


def test_limiter_caps_speed_jointly_and_acceleration() -> None:
    bounds = CommandLimits.for_device(DEVICE, 0.002)
    mid = 470.0
    cmd, flags = limit_command((320.0, -160.0, 0.0), (159.0, -79.5, 0.0), (mid,) * 3, bounds)
    # Scaled to the speed cap keeping the ratio between actuators.
    assert cmd[0] == pytest.approx(LIMITS.max_actuator_speed_mm_s)
    assert cmd[1] == pytest.approx(-0.5 * LIMITS.max_actuator_speed_mm_s)
    assert flags & SupervisorFlags.COMMAND_LIMITED
    step = LIMITS.max_actuator_accel_mm_s2 * 0.002
    cmd, flags = limit_command((100.0, 50.0, 0.0), (0.0, 0.0, 0.0), (mid,) * 3, bounds)
    assert cmd == pytest.approx((step, step / 2, 0.0))
    cmd, flags = limit_command((1.0, -1.0, 0.5), (0.0, 0.0, 0.0), (mid,) * 3, bounds)
    assert cmd == (1.0, -1.0, 0.5) and flags == 0


def test_limiter_never_drives_further_into_a_stroke_end() -> None:
    bounds = CommandLimits.for_device(DEVICE, 0.002)
    low = DEVICE.geometry.stroke_min_mm + LIMITS.stroke_margin_mm
    high = DEVICE.geometry.stroke_max_mm - LIMITS.stroke_margin_mm
    previous = (-4.0, 4.0, -4.0)
    cmd, flags = limit_command((-4.0, 4.0, -4.0), previous, (low, high + 1.0, 470.0), bounds)
    assert cmd[0] == 0.0 and cmd[1] == 0.0 and cmd[2] == -4.0
    assert flags & SupervisorFlags.STROKE_GUARD
    # Moving back out of the margin is allowed.
    cmd, _ = limit_command(
        (4.0, -4.0, 0.0), (4.0, -4.0, 0.0), (low - 1.0, high + 1.0, 470.0), bounds
    )
    assert cmd == (4.0, -4.0, 0.0)
    # Approaching, the speed toward the end is capped by the braking distance.
    room = 2.0
    cmd, _ = limit_command(
        (-100.0, 0.0, 0.0), (-100.0, 0.0, 0.0), (low + room, 470.0, 470.0), bounds
    )
    assert cmd[0] == pytest.approx(-math.sqrt(LIMITS.max_actuator_accel_mm_s2 * room))


async def test_commands_respect_speed_and_acceleration_caps_in_a_session() -> None:
    rig = Rig(start=LINE_START)
    await rig.ready()
    rig.begin(spec(mode="cpm", duration_s=10.0))
    await rig.play(4.0, {3.0: rig.loop.stop})
    assert rig.loop.state is State.STOPPED
    commands = np.array([c for _, c in rig.robot.commands])
    step = LIMITS.max_actuator_accel_mm_s2 * 0.002
    # The loop's final zero on leaving run() is the only jump allowed (it is always zero).
    assert np.max(np.abs(np.diff(commands[:-1], axis=0))) <= step + 1e-9
    assert np.max(np.abs(commands)) <= LIMITS.max_actuator_speed_mm_s + 1e-9


async def test_pause_ramps_to_rest_holds_and_does_not_count_toward_the_program() -> None:
    rig = Rig()
    await rig.ready()
    session = spec(duration_s=2.0)
    rig.begin(session)
    t_pause = rig.clock.now() + 1.0
    await rig.play(
        t_pause + 1.0, {t_pause: lambda: rig.loop.pause(request_id="r-1", by="therapist1")}
    )
    assert rig.loop.state is State.PAUSED
    assert rig.loop.status().pause_cause is PauseCause.USER
    paused = next(e for e in rig.of(StateChanged) if e.to_state is State.PAUSED)
    assert (paused.request_id, paused.by) == ("r-1", "therapist1")
    # Ramped down at the acceleration cap (never faster), then held at zero.
    step = LIMITS.max_actuator_accel_mm_s2 * 0.002
    before = np.array(rig.robot.command_at(t_pause))
    assert np.max(np.abs(before)) > 5 * step
    after = np.array(rig.robot.command_at(t_pause + 0.002))
    assert np.max(np.abs(after - before)) == pytest.approx(step)
    assert rig.robot.command_at(t_pause + 0.5) == (0.0, 0.0, 0.0)
    rig.loop.resume()
    summary = await run_session(rig.loop, session, max_s=5.0)
    assert summary.active_s == pytest.approx(2.0)
    assert summary.duration_s > 3.0


async def test_stop_ends_the_session_and_closes_it_at_rest() -> None:
    rig = Rig()
    await rig.ready()
    rig.begin(spec(duration_s=60.0))
    t_stop = rig.clock.now() + 2.0
    await rig.play(t_stop + 0.004, {t_stop: lambda: rig.loop.stop(request_id="r-9")})
    assert rig.loop.state is State.STOPPED
    stopped = [e for e in rig.of(StateChanged) if e.to_state is State.STOPPED]
    assert stopped[0].request_id == "r-9"
    # Still moving: the session records the ramp down and closes once at rest.
    assert rig.of(SessionSummary) == []
    await rig.play(t_stop + 1.0)
    (summary,) = rig.of(SessionSummary)
    assert summary.reason == "stopped by request"
    assert summary.final_state is State.STOPPED
    assert summary.duration_s > 2.05
    # A new session can start from stopped.
    rig.begin(spec(session_id="s-2", duration_s=0.2))
    await rig.run_s(0.5)
    assert [s.session_id for s in rig.of(SessionSummary)] == ["s-1", "s-2"]


async def test_set_params_is_applied_at_a_tick_and_recorded() -> None:
    rig = Rig()
    await rig.ready()
    rig.begin(spec(duration_s=10.0))
    await rig.run_s(0.5)
    new = FPVCParams(f_i_n=15.0)
    rig.loop.set_params(new, by="dr-a", source="web", request_id="p-1")
    await rig.run_s(0.01)
    (change,) = rig.of(ParamsChanged)
    assert change.before == FPVCParams() and change.after == new
    assert (change.by, change.source, change.request_id) == ("dr-a", "web", "p-1")
    assert change.tick == 250 and change.session_id == "s-1"
    assert rig.loop.status().params == new
    with pytest.raises(SessionLimitError, match=r"params\.v_max_mm_s"):
        rig.loop.set_params(FPVCParams(v_max_mm_s=LIMITS.max_pedal_speed_mm_s + 1.0))


async def test_requests_invalid_in_the_state_are_refused_with_a_reason() -> None:
    rig = Rig(patient=False)
    with pytest.raises(TransitionError, match="cannot start in state idle"):
        rig.loop.start(spec())
    await rig.ready()
    with pytest.raises(TransitionError, match="cannot pause in state ready"):
        rig.loop.pause()
    with pytest.raises(TransitionError, match="cannot reset in state ready"):
        rig.loop.reset()
    with pytest.raises(TransitionError, match="set_params needs"):
        rig.loop.set_params(FPVCParams())
    with pytest.raises(SessionLimitError, match=r"params\.v_max_mm_s"):
        rig.loop.start(spec(params={"v_max_mm_s": 200.0}))
    rig.loop.start(spec())
    with pytest.raises(TransitionError, match="already pending"):
        rig.loop.start(spec())
    # Two stops queued for one tick: the second finds the session already stopped.
    await rig.loop.run_for(5)
    rig.loop.stop()
    rig.loop.stop()
    await rig.loop.run_for(1)
    (rejected,) = rig.of(RequestRejected)
    assert rejected.request == "stop" and "stopped" in rejected.reason


async def test_lost_link_holds_until_an_explicit_resume_after_it_is_back() -> None:
    rig = Rig()
    await rig.ready()
    rig.begin(spec(duration_s=10.0))
    await rig.run_s(1.0)
    rig.loop.link_lost()
    await rig.run_s(1.0)
    assert rig.loop.state is State.PAUSED
    assert rig.loop.status().pause_cause is PauseCause.LINK
    (event,) = rig.of(SafetyEvent)
    assert event.kind == "link_lost" and event.session_id == "s-1"
    with pytest.raises(TransitionError, match="link is lost"):
        rig.loop.resume()
    rig.loop.link_restored()
    await rig.run_s(1.0)
    assert rig.loop.state is State.PAUSED
    rig.loop.resume()
    await rig.run_s(0.1)
    assert rig.loop.state is State.RUNNING


async def test_status_reports_the_latest_figures() -> None:
    rig = Rig()
    await rig.ready()
    assert rig.loop.status().session_id is None
    rig.begin(spec(duration_s=10.0))
    await rig.run_s(1.0)
    status = rig.loop.status()
    assert status.state is State.RUNNING and status.phase is Phase.ACTIVE
    assert status.session_id == "s-1"
    assert status.tick == 499 and status.time_s == pytest.approx(0.998)
    assert status.link_ok and status.overruns == 0
    assert abs(status.error_mm) < 60.0


async def test_exit_always_commands_zero_even_when_cancelled() -> None:
    rig = Rig()
    await rig.ready()
    rig.begin(spec(duration_s=10.0))
    task = asyncio.create_task(rig.loop.run())
    for _ in range(300):
        await asyncio.sleep(0)
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    assert any(c != (0.0, 0.0, 0.0) for _, c in rig.robot.commands)
    assert rig.robot.commands[-1][1] == (0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="ticks"):
        await rig.loop.run_for(-1)


async def test_the_event_stream_is_bounded_and_counts_drops() -> None:
    rig = Rig(patient=False, events_maxlen=2)
    await rig.ready()
    for i in range(3):
        rig.loop.start(spec(session_id=f"s-{i}", duration_s=0.01))
        await rig.loop.run_for(50)
    assert len(rig.loop.events) == 2
    assert rig.loop.events.dropped > 0


async def test_a_robot_that_never_answers_faults_as_stale() -> None:
    class Silent:
        async def read(self) -> RobotState:
            raise RobotError("no answer")

        async def command(self, velocities_mm_s: Vec3) -> None:
            self.last = velocities_mm_s

        async def enable(self) -> None:
            pass

        async def disable(self) -> None:
            pass

        async def estop(self) -> None:
            pass

    robot = Silent()
    loop = ControlLoop(robot, DEVICE, SimClock())
    await loop.run_for(10)
    assert loop.state is State.FAULT
    events = [e for e in loop.events.drain() if isinstance(e, SafetyEvent)]
    assert [e.kind for e in events] == ["stale_position"]
    assert robot.last == (0.0, 0.0, 0.0)


def test_bad_construction_is_refused() -> None:
    clock = SimClock()
    sim = SimRobot(DEVICE, clock.now)
    with pytest.raises(ValueError, match="period_s"):
        ControlLoop(sim, DEVICE, clock, period_s=0.0)

    class NoHalt:
        pass

    with pytest.raises(ValueError, match="emergency_halt"):
        ControlLoop(NoHalt(), DEVICE, clock, watchdog_timeout_s=0.05)  # type: ignore[arg-type]


async def test_a_non_finite_plan_is_never_sent(monkeypatch: pytest.MonkeyPatch) -> None:
    import controller.loop

    if isinstance(controller.loop.__loader__, importlib.machinery.ExtensionFileLoader):
        # Every planner and the inverse Jacobian refuse a non-finite plan first: only a patched
        # plan stage reaches the loop's own guard, and a compiled loop's calls are bound at
        # build time. Its source runs the same guard: run this test there.
        result = subprocess.run(
            [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
             f"{__file__}::test_a_non_finite_plan_is_never_sent"],
            env={**os.environ, core.PURE_ENV: "1"}, capture_output=True, text=True, check=False,
        )  # fmt: skip
        assert result.returncode == 0, result.stdout[-2000:]
        return
    rig = Rig()
    await rig.ready()
    rig.begin(spec())
    await rig.loop.run_for(100)
    # The plan stage's call (controller.plan_command), whichever phase the session is in.
    for name in ("active_command", "passive_command"):
        monkeypatch.setattr(controller.loop, name, lambda *_: ((math.nan, 1.0, 1.0), 0.0, 0.0))
    sent = len(rig.robot.commands)
    await rig.loop.run_for(2)
    (event,) = rig.of(SafetyEvent)
    assert event.kind == "non_finite" and "planned actuator command" in event.message
    assert rig.loop.state is State.FAULT
    assert all(c == (0.0, 0.0, 0.0) for _, c in rig.robot.commands[sent:])


async def test_cycle_target_ends_the_active_phase() -> None:
    rig = Rig()
    await rig.ready()
    session = spec(duration_s=None, cycle_target=1, program={"cooldown_s": 0.5})
    rig.begin(session)
    summary = await run_session(rig.loop, session, max_s=30.0)
    assert summary.reason == "program complete"
    assert summary.active_cycles == 1
    # One turn at the patient's 8 cycles/min takes about 7.5 s.
    assert 5.0 < summary.active_s < 11.0
    phases = [e.phase for e in rig.of(PhaseChanged)]
    assert phases == [Phase.ACTIVE, Phase.COOLDOWN]


def _reference_limit(
    planned: Vec3, previous: Vec3, lengths: Vec3, bounds: CommandLimits
) -> tuple[Vec3, int]:
    """The limiter as first written (every actuator's end test and guard each tick)."""
    flags = 0
    p = list(planned)
    biggest = max(abs(x) for x in p)
    if biggest > bounds.speed_mm_s:
        p = [x * (bounds.speed_mm_s / biggest) for x in p]
        flags |= int(SupervisorFlags.COMMAND_LIMITED)
    d = [a - b for a, b in zip(p, previous, strict=True)]
    biggest = max(abs(x) for x in d)
    if biggest > bounds.step_mm_s:
        p = [c + x * (bounds.step_mm_s / biggest) for c, x in zip(previous, d, strict=True)]
        flags |= int(SupervisorFlags.COMMAND_LIMITED)
    near, lo, hi = bounds.guard_from_mm, bounds.soft_lo_mm, bounds.soft_hi_mm
    if any(length - lo < near or hi - length < near for length in lengths):
        guarded = []
        for v, length in zip(p, lengths, strict=True):
            room = length - lo if v < 0.0 else hi - length
            allowed = math.sqrt(bounds.brake_2a_mm_s2 * room) if room > 0.0 else 0.0
            guarded.append((-allowed if -v > allowed else v) if v < 0.0 else min(v, allowed))
        if guarded != p:
            flags |= int(SupervisorFlags.STROKE_GUARD)
            p = guarded
    return (p[0], p[1], p[2]), flags


_speeds = st.floats(-400.0, 400.0)
_lengths = st.one_of(
    st.floats(350.0, 590.0), st.floats(370.0, 410.0), st.floats(530.0, 570.0), st.just(math.nan)
)


@settings(max_examples=300, deadline=None)
@given(
    st.tuples(_speeds, _speeds, _speeds),
    st.tuples(*(st.floats(-160.0, 160.0) for _ in range(3))),
    st.tuples(_lengths, _lengths, _lengths),
)
def test_limiter_matches_the_plain_formulation(
    planned: Vec3, previous: Vec3, lengths: Vec3
) -> None:
    # The fast paths (chained range tests, guards only near an end) change no result.
    bounds = CommandLimits.for_device(DEVICE, 0.002)
    got, flags = limit_command(planned, previous, lengths, bounds)
    want, want_flags = _reference_limit(planned, previous, lengths, bounds)
    assert flags == want_flags
    assert got == pytest.approx(want, rel=1e-12, abs=1e-12)
