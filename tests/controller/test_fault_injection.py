"""Every safety trigger, provoked in the simulator, must zero the command within one period of
being detected and publish an event with its kind, value and threshold."""

from __future__ import annotations

import asyncio
import dataclasses
import math
import time

import numpy as np
import pytest

from controller.clock import RealClock, SimClock
from controller.kinematics import condition_number
from controller.loop import ControlLoop, SessionSummary, StateChanged
from controller.robot.base import RobotFlags
from controller.robot.patient import PatientProfile, Spasm
from controller.robot.sim import (
    ActuatorRunaway,
    ActuatorStall,
    CommLoss,
    DriveTrip,
    ForceDropout,
    ForceFrozen,
    ForceNaN,
    ForceSpike,
    PositionNaN,
    SimFault,
    SimRobot,
    StrokeOverrun,
)
from controller.safety import Action, SafetyEvent, SupervisorFlags
from controller.session import DEFAULT_SAFETY
from controller.states import State
from controller.trajectory import DEFAULT_CIRCLE
from controller.watchdog import Watchdog
from tests.controller.test_loop import DEVICE, LIMITS, LINE_START, RecordingRobot, Rig, spec

T = 0.002
ZERO = (0.0, 0.0, 0.0)


class Session:
    """A rig whose session started at tick 0 at clock time ``t0``."""

    def __init__(self, rig: Rig, t0: float) -> None:
        self.rig = rig
        self.t0 = t0

    def at(self, rel_s: float) -> float:
        return self.t0 + rel_s

    def safety(self) -> list[SafetyEvent]:
        return self.rig.of(SafetyEvent)

    def event(self, kind: str) -> SafetyEvent:
        found = [e for e in self.safety() if e.kind == kind]
        assert found, f"no {kind} event among {[e.kind for e in self.safety()]}"
        return found[0]

    def abs_time(self, event: SafetyEvent) -> float:
        return self.t0 + event.time_s

    def assert_zero_at(self, event: SafetyEvent) -> None:
        """The command sent in the tick that detected ``event`` is zero."""
        assert self.rig.robot.command_at(self.abs_time(event)) == ZERO


async def running(rig: Rig | None = None, **overrides: object) -> Session:
    rig = rig or Rig()
    await rig.ready()
    rig.begin(spec(duration_s=60.0, **overrides))
    await rig.loop.run_for(1)
    assert rig.loop.state is State.RUNNING
    return Session(rig, rig.clock.now())


async def inject(session: Session, fault: SimFault, at_rel_s: float, until_rel_s: float) -> None:
    rig = session.rig
    await rig.play(session.at(until_rel_s), {session.at(at_rel_s): lambda: rig.sim.inject(fault)})


@pytest.mark.parametrize(
    ("fault", "kind", "latency_s", "threshold"),
    [
        (ForceSpike(value_n=280.0), "mcf_limit", T, LIMITS.max_mcf_n),
        (ForceNaN(), "non_finite", T, 0.0),
        (PositionNaN(actuator=2), "non_finite", T, 0.0),
        (DriveTrip(), "drive_fault", T, 0.0),
        (ForceDropout(), "stale_force", 3 * T, 2 * T),
        (CommLoss(), "stale_position", 3 * T, 2 * T),
        (ForceFrozen(), "frozen_force", 0.1 + T, 0.1),
    ],
)
async def test_sensor_and_drive_faults_zero_the_command_at_detection(
    fault: SimFault, kind: str, latency_s: float, threshold: float
) -> None:
    session = await running()
    await inject(session, fault, 1.0, 1.5)
    event = session.event(kind)
    assert event.action is Action.FAULT
    assert event.threshold == pytest.approx(threshold)
    assert event.session_id == "s-1"
    assert math.isfinite(event.value) and event.value > 0.0
    detected = session.abs_time(event)
    assert session.at(1.0) < detected <= session.at(1.0) + latency_s + 1e-9
    if not isinstance(fault, CommLoss):
        session.assert_zero_at(event)
    assert session.rig.loop.state is State.FAULT
    # The command stays zero while latched.
    assert all(c == ZERO for t, c in session.rig.robot.commands if t >= detected)
    # The session ends with the fault and is closed once the actuators are at rest.
    await session.rig.play(session.at(4.0))
    (summary,) = session.rig.of(SessionSummary)
    assert summary.final_state is State.FAULT and summary.reason.startswith(f"fault: {kind}")


async def test_force_spike_value_is_the_measured_force() -> None:
    session = await running()
    await inject(session, ForceSpike(value_n=275.0), 0.5, 0.6)
    event = session.event("mcf_limit")
    assert event.value == 275.0 and event.threshold == 250.0


async def test_actuator_stall_is_caught_after_the_stall_window() -> None:
    session = await running()
    await inject(session, ActuatorStall(actuator=1), 1.5, 3.0)
    event = session.event("stall")
    assert event.action is Action.FAULT and "actuator 1" in event.message
    assert event.threshold == 20.0 and event.value > 20.0
    assert session.at(1.5) + 0.3 <= session.abs_time(event) <= session.at(1.5) + 0.6
    session.assert_zero_at(event)


async def test_runaway_is_caught_after_the_runaway_window() -> None:
    session = await running()
    await inject(session, ActuatorRunaway(actuator=2, speed_mm_s=60.0), 1.0, 2.0)
    event = session.event("runaway")
    assert "actuator 2" in event.message and event.threshold == 20.0 and event.value > 20.0
    assert session.at(1.0) + 0.1 <= session.abs_time(event) <= session.at(1.0) + 0.25
    session.assert_zero_at(event)


async def test_runaway_with_the_drives_off_is_caught_too() -> None:
    rig = Rig(patient=False)
    await rig.ready()
    await rig.loop.run_for(10)
    await rig.sim.disable()
    t0 = rig.clock.now()
    await rig.play(t0 + 1.0, {t0 + 0.2: lambda: rig.sim.inject(ActuatorRunaway(actuator=3))})
    (event,) = [e for e in rig.of(SafetyEvent) if e.kind == "runaway"]
    assert event.session_id is None and event.action is Action.FAULT
    assert rig.loop.state is State.FAULT


async def test_stroke_overrun_faults_before_the_actuator_leaves_its_stroke() -> None:
    session = await running()
    await inject(session, StrokeOverrun(actuator=3, end="max", speed_mm_s=80.0), 0.5, 4.0)
    event = session.event("stroke_limit")
    high = DEVICE.geometry.stroke_max_mm - 0.5 * LIMITS.stroke_margin_mm
    assert event.threshold == high and event.value > high
    assert "actuator 3" in event.message
    session.assert_zero_at(event)


async def test_near_singular_configuration_faults_at_once() -> None:
    # cond(J_i) stays within 1.6–2.8 on the default circle; a robot whose device file accepts
    # at most 2.0 must refuse the part of the circle beyond it.
    geometry = dataclasses.replace(DEVICE.geometry, max_condition=2.0)
    device = dataclasses.replace(DEVICE, geometry=geometry)
    start = next(p for p in DEFAULT_CIRCLE.sample(72) if condition_number(p, geometry) > 2.1)
    rig = Rig(start=start, patient=False, device=device)
    await rig.ready()
    rig.loop.start(spec())
    await rig.loop.run_for(3)
    (event,) = [e for e in rig.of(SafetyEvent) if e.kind == "kinematics"]
    assert "singular" in event.message and event.action is Action.FAULT
    assert (event.tick, event.value, event.threshold) == (0, 1.0, 0.0)
    assert rig.loop.state is State.FAULT
    assert all(c == ZERO for _, c in rig.robot.commands)


async def test_emergency_stop_request_brakes_the_robot_in_the_next_tick() -> None:
    session = await running()
    rig = session.rig
    await rig.play(session.at(1.5), {session.at(1.0): lambda: rig.loop.estop(request_id="e")})
    event = session.event("estop_request")
    assert (event.action, event.value, event.threshold) == (Action.ESTOP, 1.0, 0.0)
    assert session.abs_time(event) == pytest.approx(session.at(1.0) + T)
    session.assert_zero_at(event)
    assert rig.robot.estops == 1
    assert rig.loop.state is State.ESTOP
    assert rig.sim.true_velocities_mm_s == ZERO
    # Latched until reset; reset never moves the robot and re-arms once healthy.
    with pytest.raises(ValueError, match="cannot start in state estop"):
        rig.loop.start(spec(session_id="s-2"))
    rig.loop.reset(by="dr-a")
    await rig.loop.run_for(5)
    assert rig.loop.state is State.READY
    resets = [e for e in rig.of(StateChanged) if e.to_state is State.IDLE]
    assert resets[0].reason == "reset by dr-a"
    assert all(c == ZERO for t, c in rig.robot.commands if t >= session.abs_time(event))


async def test_hardware_estop_input_latches_estop() -> None:
    session = await running()
    rig = session.rig
    await rig.play(
        session.at(1.2), {session.at(1.0): lambda: asyncio.ensure_future(rig.sim.estop())}
    )
    event = session.event("estop_input")
    assert event.action is Action.ESTOP
    session.assert_zero_at(event)
    assert rig.loop.state is State.ESTOP


async def test_reset_with_the_fault_still_present_faults_again() -> None:
    session = await running()
    rig = session.rig
    await inject(session, DriveTrip(), 0.5, 1.0)
    rig.loop.reset()
    await rig.loop.run_for(5)
    assert rig.loop.state is State.FAULT
    # Reported again after the reset re-armed the supervisor, and by the failed enable().
    kinds = [e.kind for e in session.safety()]
    assert kinds.count("drive_fault") == 3
    assert any("enable failed" in e.message for e in session.safety())
    rig.sim.clear_faults()
    rig.loop.reset()
    await rig.loop.run_for(5)
    assert rig.loop.state is State.READY


async def test_lost_link_is_a_controlled_stop_then_hold() -> None:
    session = await running()
    rig = session.rig
    await rig.play(session.at(3.0), {session.at(1.0): rig.loop.link_lost})
    event = session.event("link_lost")
    assert (event.action, event.value, event.threshold) == (Action.HOLD, 1.0, 0.0)
    assert session.abs_time(event) == pytest.approx(session.at(1.0) + T)
    assert rig.loop.state is State.PAUSED
    # Desired velocity zero at once; the command ramps down at the acceleration cap.
    data = rig_telemetry(rig)
    tick = event.tick
    assert np.all(data["v_t_mm_s"][tick:] == 0.0) and np.all(data["v_n_mm_s"][tick:] == 0.0)
    speed = np.max(np.abs(np.stack([data[f"cmd{i}_mm_s"] for i in (1, 2, 3)])), axis=0)
    ramp_ticks = math.ceil(speed[tick - 1] / (LIMITS.max_actuator_accel_mm_s2 * T))
    assert np.all(np.diff(speed[tick - 1 : tick + ramp_ticks + 1]) <= 1e-9)
    assert np.all(speed[tick + ramp_ticks :] == 0.0)
    assert np.all(data["flags"][tick:] & SupervisorFlags.LINK_LOST)


def rig_telemetry(rig: Rig) -> dict[str, np.ndarray]:
    chunks = rig.loop.telemetry.record.drain()
    buffered = rig.loop.telemetry.last_sample()
    arrays = [c.to_arrays() for c in chunks]
    data = {name: np.concatenate([a[name] for a in arrays]) for name in arrays[0]}
    assert buffered is None or data["tick"][-1] < buffered["tick"]
    return data


def spasm_rig(*spasms: Spasm) -> Rig:
    # A patient whose voluntary force (≤ 40 N) can neither reach the 120 N spasm threshold
    # alone nor, added to a 180 N spasm, the 250 N MCF limit, nor cancel the spasm by pulling.
    return Rig(profile=PatientProfile(strength_n=40.0, spasms=spasms), seed=5)


async def test_spasm_ramps_to_rest_holds_then_resumes_at_reduced_speed() -> None:
    session = await running(spasm_rig(Spasm(at_s=2.0, amplitude_n=180.0, duration_s=0.6)))
    rig = session.rig
    await rig.play(session.at(8.0))
    event = session.event("spasm")
    assert event.action is Action.SPASM_PAUSE
    assert event.threshold == 120.0 and event.value > 120.0
    assert 2.0 + 0.1 <= event.time_s <= 2.0 + 0.25
    data = rig_telemetry(rig)
    tick = event.tick
    states = data["state"]
    assert states[tick] == 3  # paused in the detecting tick
    assert data["v_t_mm_s"][tick] == 0.0 and data["v_n_mm_s"][tick] == 0.0
    speed = np.max(np.abs(np.stack([data[f"cmd{i}_mm_s"] for i in (1, 2, 3)])), axis=0)
    ramp_ticks = math.ceil(speed[tick - 1] / (LIMITS.max_actuator_accel_mm_s2 * T))
    assert np.all(speed[tick + ramp_ticks : tick + 1400] == 0.0)
    # Held for the 3 s pause, then running again with the reduced-speed flag.
    resumed = [e for e in rig.of(StateChanged) if e.to_state is State.RUNNING and e.tick > tick]
    assert resumed and resumed[0].tick - tick >= round(3.0 / T)
    after = resumed[0].tick
    assert resumed[0].reason.startswith("spasm pause over")
    assert np.all(data["flags"][after : after + 100] & SupervisorFlags.REDUCED_SPEED)
    assert np.all(data["flags"][tick:after] & SupervisorFlags.SPASM_HOLD)
    assert rig.loop.state is State.RUNNING


async def test_more_than_three_spasms_in_a_minute_end_the_session() -> None:
    spasms = [Spasm(at_s=1.0 + 4.5 * i, amplitude_n=180.0, duration_s=0.5) for i in range(4)]
    session = await running(spasm_rig(*spasms))
    rig = session.rig
    await rig.play(session.at(20.0))
    kinds = [e.kind for e in session.safety()]
    assert kinds == ["spasm", "spasm", "spasm", "spasm_limit"]
    event = session.event("spasm_limit")
    assert (event.action, event.value, event.threshold) == (Action.SAFE_STOP, 4.0, 3.0)
    (summary,) = rig.of(SessionSummary)
    assert summary.final_state is State.STOPPED and summary.spasms == 3
    assert summary.reason == "safe stop: spasm_limit"


async def test_missed_deadline_streak_faults_a_real_robot() -> None:
    class LateClock(SimClock):
        """Virtual time that wakes 1.5 periods late once ``late`` is set."""

        late = False

        async def sleep_until(self, deadline_s: float) -> None:
            await super().sleep_until(deadline_s + (1.5 * T if self.late else 0.0))

    clock = LateClock()
    sim = SimRobot(DEVICE, clock.now)
    sim.place(LINE_START)
    modbus = dataclasses.replace(DEVICE, driver="modbus")  # a real robot keeps the fault
    loop = ControlLoop(RecordingRobot(sim, clock), modbus, clock)  # type: ignore[arg-type]
    await loop.run_for(200)
    assert loop.state is State.READY
    clock.late = True
    streak = DEFAULT_SAFETY.max_missed_deadlines
    await loop.run_for(streak + 7)
    events = [e for e in loop.events.drain() if isinstance(e, SafetyEvent)]
    assert [e.kind for e in events] == ["deadline_streak"]
    assert (events[0].value, events[0].threshold) == (float(streak), float(streak))
    assert loop.state is State.FAULT
    assert loop.overruns >= streak


@pytest.mark.slow
async def test_watchdog_halts_the_robot_when_the_loop_stalls() -> None:
    clock = RealClock()
    try:
        sim = SimRobot(DEVICE, clock.now)
        sim.place(LINE_START)
        robot = RecordingRobot(sim, clock)  # type: ignore[arg-type]
        loop = ControlLoop(robot, DEVICE, clock, period_s=0.005, watchdog_timeout_s=0.2)
        runner = asyncio.create_task(loop.run())
        for _ in range(100):  # armed after its on-time ticks (controller.arming)
            if loop.state is State.READY:
                break
            await asyncio.sleep(0.05)
        assert loop.state is State.READY and sim.enabled
        # Block the event loop's thread: no tick can run, only the watchdog thread can act.
        time.sleep(0.6)
        halted_while_blocked = not sim.enabled
        unblocked_s = clock.now()
        await asyncio.sleep(0.1)
        loop.request_exit()
        await runner
    finally:
        clock.close()
    assert halted_while_blocked
    events = [e for e in loop.events.drain() if isinstance(e, SafetyEvent)]
    stall = next(e for e in events if e.kind == "loop_stall")
    assert stall.action is Action.FAULT
    assert stall.threshold == 0.2 and 0.2 <= stall.value <= 0.6
    assert "halted" in stall.message
    assert loop.state in (State.FAULT, State.ESTOP)
    assert loop.watchdog is not None and loop.watchdog.stall_count == 1
    # Every command after the stall is zero, from the first tick that ran again.
    after = [c for t, c in robot.commands if t >= unblocked_s]
    assert after and all(c == ZERO for c in after)
    assert int((await sim.read()).flags) & RobotFlags.ESTOP_INPUT


def test_watchdog_thread_halts_once_per_stall_and_rearms() -> None:
    halts: list[float] = []
    # Generous times: the beats must never look like a stall on a busy machine.
    watchdog = Watchdog(lambda: halts.append(time.monotonic()), timeout_s=0.2, poll_s=0.02)
    watchdog.start()
    watchdog.start()  # a second start is a no-op
    try:
        for _ in range(10):
            watchdog.beat()
            time.sleep(0.01)
        assert halts == []
        time.sleep(0.5)
        assert len(halts) == 1
        (stall,) = watchdog.take_stalls()
        assert stall.halted and stall.timeout_s == 0.2 and stall.silent_s >= 0.2
        for _ in range(5):
            watchdog.beat()
            time.sleep(0.01)
        time.sleep(0.5)
        assert len(halts) == 2 and watchdog.stall_count == 2
    finally:
        watchdog.stop()
        watchdog.stop()
    assert not watchdog.running


def test_a_failing_halt_is_still_reported(caplog: pytest.LogCaptureFixture) -> None:
    def broken() -> None:
        raise RuntimeError("bus gone")

    watchdog = Watchdog(broken, timeout_s=0.02, poll_s=0.005)
    watchdog.start()
    try:
        time.sleep(0.1)
    finally:
        watchdog.stop()
    (stall,) = watchdog.take_stalls()
    assert not stall.halted
    assert "emergency_halt() failed" in caplog.text


def test_watchdog_rejects_bad_timings() -> None:
    with pytest.raises(ValueError, match="timeout_s"):
        Watchdog(lambda: None, timeout_s=0.0)
    with pytest.raises(ValueError, match="poll_s"):
        Watchdog(lambda: None, timeout_s=0.1, poll_s=0.2)
