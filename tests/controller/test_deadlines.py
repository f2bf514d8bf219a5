"""What a missed deadline means, per robot (issue 9, part 5): a simulated robot's streak is a
recorded timing warning and the session goes on; a real robot's is a fault; and no robot is
armed before the loop has run on time for a while, so none starts in fault."""

from __future__ import annotations

import dataclasses

import pytest

from controller.arming import DEFAULT_ARM_AFTER_TICKS, ArmingGate
from controller.clock import SimClock
from controller.device import DEVICES_DIR, load_device
from controller.loop import ControlLoop, StateChanged
from controller.robot.sim import SimRobot
from controller.safety import Action, SafetyEvent
from controller.session import DEFAULT_SAFETY
from controller.states import State
from tests.controller.test_loop import DEVICE, LINE_START, spec

T = 0.002


class LateClock(SimClock):
    """Virtual time that wakes ``late_periods`` periods late while ``late`` is set."""

    def __init__(self, late_periods: float = 1.5) -> None:
        super().__init__()
        self.late = False
        self.late_periods = late_periods

    async def sleep_until(self, deadline_s: float) -> None:
        await super().sleep_until(deadline_s + (self.late_periods * T if self.late else 0.0))


def make_loop(device: object = DEVICE, **options: object) -> tuple[ControlLoop, LateClock]:
    clock = LateClock()
    robot = SimRobot(DEVICE, clock.now)
    robot.place(LINE_START)
    return ControlLoop(robot, device, clock, **options), clock  # type: ignore[arg-type]


def safety_events(loop: ControlLoop) -> list[SafetyEvent]:
    return [e for e in loop.events.drain() if isinstance(e, SafetyEvent)]


def test_the_device_files_say_who_enforces_deadlines() -> None:
    assert load_device(DEVICES_DIR / "helrr-sim.toml").deadlines_enforced is False
    assert load_device(DEVICES_DIR / "helrr-modbus.toml").deadlines_enforced is True
    assert dataclasses.replace(DEVICE, enforce_deadlines=True).deadlines_enforced is True
    assert dataclasses.replace(DEVICE, driver="modbus").deadlines_enforced is True


async def test_a_simulated_robots_deadline_streak_is_a_warning_and_the_session_goes_on() -> None:
    loop, clock = make_loop()
    await loop.run(until=lambda: loop.state is State.READY, max_ticks=500)
    loop.start(spec(duration_s=60.0))
    await loop.run_for(50)
    assert loop.state is State.RUNNING
    loop.events.drain()
    clock.late = True
    streak = DEFAULT_SAFETY.max_missed_deadlines
    await loop.run_for(streak + 20)
    clock.late = False
    await loop.run_for(200)
    events = safety_events(loop)
    assert [e.kind for e in events] == ["deadline_warning"]
    warning = events[0]
    assert warning.action is Action.NONE and warning.session_id == "s-1"
    assert (warning.value, warning.threshold) == (float(streak), float(streak))
    assert "ms late" in warning.message and "consecutive control deadlines" in warning.message
    assert loop.state is State.RUNNING  # the session went on


async def test_a_second_streak_is_reported_again_once_the_first_has_cleared() -> None:
    loop, clock = make_loop()
    await loop.run(until=lambda: loop.state is State.READY, max_ticks=500)
    for _ in range(2):
        clock.late = True
        await loop.run_for(DEFAULT_SAFETY.max_missed_deadlines + 2)
        clock.late = False
        await loop.run_for(5)
    assert [e.kind for e in safety_events(loop)] == ["deadline_warning"] * 2
    assert loop.state is State.READY


@pytest.mark.parametrize(
    "device",
    [
        dataclasses.replace(DEVICE, driver="modbus"),
        dataclasses.replace(DEVICE, enforce_deadlines=True),
    ],
    ids=["modbus", "sim-enforced"],
)
async def test_a_real_robots_deadline_streak_is_a_fault(device: object) -> None:
    loop, clock = make_loop(device)
    await loop.run(until=lambda: loop.state is State.READY, max_ticks=500)
    loop.start(spec(duration_s=60.0))
    await loop.run_for(20)
    clock.late = True
    await loop.run_for(DEFAULT_SAFETY.max_missed_deadlines + 3)
    events = safety_events(loop)
    assert [e.kind for e in events] == ["deadline_streak"]
    assert events[0].action is Action.FAULT
    assert loop.state is State.FAULT


@pytest.mark.parametrize(
    "device", [DEVICE, dataclasses.replace(DEVICE, driver="modbus")], ids=["sim", "modbus"]
)
async def test_arming_waits_for_on_time_ticks_so_a_late_start_never_faults(device: object) -> None:
    loop, clock = make_loop(device, arm_after_ticks=50)
    clock.late = True  # a slow start-up: every tick late
    await loop.run_for(300)
    assert loop.state is State.IDLE
    assert safety_events(loop) == []  # nothing judged before arming: no fault, no warning
    clock.late = False
    await loop.run_for(49)
    assert loop.state is State.IDLE  # 49 on-time ticks after the streak are not yet enough
    await loop.run_for(2)
    assert loop.state is State.READY
    arm = [e for e in loop.events.drain() if isinstance(e, StateChanged)]
    assert arm[-1].to_state is State.READY


def test_the_arming_gate_counts_on_time_ticks_since_the_last_streak() -> None:
    gate = ArmingGate(3)
    gate.note(True)
    gate.note(False)  # an isolated late tick of a busy machine: not counted, not a restart
    gate.note(True)
    assert not gate.ready
    gate.note(False, in_streak=True)  # a streak the supervisor would judge: start again
    gate.note(True)
    gate.note(True)
    assert not gate.ready
    gate.note(True)
    assert gate.ready
    assert ArmingGate().on_time_ticks == DEFAULT_ARM_AFTER_TICKS
    with pytest.raises(ValueError, match="on_time_ticks"):
        ArmingGate(0)
