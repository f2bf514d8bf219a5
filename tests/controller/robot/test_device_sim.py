"""The device simulator's register-level behaviour, in process on a hand-driven clock."""

from __future__ import annotations

import asyncio
import math
from dataclasses import dataclass

import pytest
from pymodbus.constants import ExcCodes

from controller.device import load_default_device
from controller.kinematics import Vec3
from controller.robot import registers as r
from controller.robot.device_sim import (
    DeviceSimulator,
    build_simulator,
    fault_for,
    injection_for,
    main,
)
from controller.robot.registers import ControlBits, DeviceState, DeviceStatus, FaultKind, Injection
from controller.robot.sim import (
    FAULT_TYPES,
    ActuatorRunaway,
    DriveTrip,
    ForceDropout,
    SimConfig,
    SimFault,
    SimRobot,
    StrokeOverrun,
)
from controller.trajectory import DEFAULT_CIRCLE, DEFAULT_LINE, Trajectory

BLOCK_SIZE = r.InjectRegister.PLACE + r.PLACE_COUNT


@dataclass
class FakeClock:
    t_s: float = 0.0

    def now(self) -> float:
        return self.t_s


class Harness:
    """A DeviceSimulator driven through its pymodbus hook, as the server would call it."""

    def __init__(self, *, time_origin_us: int = 0) -> None:
        self.clock = FakeClock()
        self.robot = SimRobot(
            load_default_device(), self.clock.now, config=SimConfig(force_noise_n=0.0)
        )
        self.sim = DeviceSimulator(self.robot, self.clock.now, time_origin_us=time_origin_us)
        self.registers = [0] * BLOCK_SIZE
        self.heartbeat = 0

    async def state(self) -> DeviceState:
        result = await self.sim.handle(4, 0, 0, r.STATE_COUNT, self.registers, None)
        assert result is None
        return r.decode_state(self.registers[: r.STATE_COUNT])

    async def write(self, address: int, words: list[int]) -> ExcCodes | None:
        return await self.sim.handle(16, 0, address, len(words), self.registers, list(words))

    async def control(self, bits: ControlBits) -> None:
        assert await self.write(r.HoldingRegister.CONTROL, [r.encode_control(bits)]) is None

    async def command(self, velocities_mm_s: Vec3, *, new_heartbeat: bool = True) -> None:
        if new_heartbeat:
            self.heartbeat = r.next_heartbeat(self.heartbeat)
        words = r.encode_velocity_command(velocities_mm_s, self.heartbeat)
        assert await self.write(r.COMMAND_ADDRESS, words) is None

    async def inject(self, injection: Injection) -> ExcCodes | None:
        return await self.write(r.InjectRegister.FAULT_KIND, r.encode_injection(injection))

    async def advance(self, dt_s: float) -> None:
        self.clock.t_s += dt_s
        await self.sim.step()


async def test_state_block_describes_the_robot() -> None:
    h = Harness()
    state = await h.state()
    assert state.map_version == r.MAP_VERSION
    assert state.status == DeviceStatus.SIMULATED | DeviceStatus.BRAKE_ENGAGED
    assert state.watchdog_ms == r.WATCHDOG_DEFAULT_MS
    for measured, true in zip(state.lengths_mm, h.robot.true_lengths_mm, strict=True):
        assert measured == pytest.approx(true, abs=0.01)
    assert state.applied_mm_s == (0.0, 0.0, 0.0)


async def test_device_time_counts_microseconds_and_wraps() -> None:
    h = Harness(time_origin_us=(1 << 32) - 1000)
    assert (await h.state()).device_time_us == (1 << 32) - 1000
    h.clock.t_s = 0.0025
    state = await h.state()
    assert state.device_time_us == 1500
    assert state.force_time_us == 1500


async def test_only_whole_blocks_can_be_written() -> None:
    h = Harness()
    assert await h.write(r.COMMAND_ADDRESS, [1, 0, 0]) == ExcCodes.ILLEGAL_ADDRESS
    assert await h.write(r.HoldingRegister.VELOCITY_COMMAND_2, [0, 0]) == ExcCodes.ILLEGAL_ADDRESS
    assert await h.write(r.HoldingRegister.CONTROL, [1, 1]) == ExcCodes.ILLEGAL_ADDRESS
    assert await h.write(r.InjectRegister.FAULT_ACTUATOR, [1]) == ExcCodes.ILLEGAL_ADDRESS


async def test_out_of_range_values_are_answered_with_exception_03() -> None:
    h = Harness()
    assert await h.write(r.COMMAND_ADDRESS, [0, 0, 0, 0, 0, 0, 0]) == ExcCodes.ILLEGAL_VALUE
    assert await h.write(r.HoldingRegister.CONTROL, [0x0010]) == ExcCodes.ILLEGAL_VALUE
    assert await h.write(r.HoldingRegister.WATCHDOG_MS, [4]) == ExcCodes.ILLEGAL_VALUE
    assert await h.write(r.InjectRegister.CLEAR, [2]) == ExcCodes.ILLEGAL_VALUE
    unreachable = r.encode_point((0.0, -5000.0, 0.0))
    assert await h.write(r.InjectRegister.PLACE, unreachable) == ExcCodes.ILLEGAL_VALUE
    stall_without_actuator = Injection(FaultKind.ACTUATOR_STALL)
    assert await h.inject(stall_without_actuator) == ExcCodes.ILLEGAL_VALUE
    assert await h.inject(Injection(FaultKind.COMM_TIMEOUT)) == ExcCodes.ILLEGAL_VALUE


async def test_commands_apply_only_while_enabled() -> None:
    h = Harness()
    await h.command((10.0, 0.0, 0.0))
    await h.advance(0.01)
    assert (await h.state()).applied_mm_s == (0.0, 0.0, 0.0)
    await h.control(ControlBits.ENABLE)
    await h.command((10.0, 0.0, -5.0))
    await h.advance(0.01)
    state = await h.state()
    assert state.status & DeviceStatus.ENABLED
    assert state.applied_mm_s == (10.0, 0.0, -5.0)
    assert state.heartbeat_echo == h.heartbeat
    assert h.robot.true_velocities_mm_s[0] > 0.0 > h.robot.true_velocities_mm_s[2]
    await h.control(ControlBits.DISABLE)
    state = await h.state()
    assert not state.status & DeviceStatus.ENABLED
    assert state.applied_mm_s == (0.0, 0.0, 0.0)


async def test_watchdog_trips_when_the_heartbeat_stops() -> None:
    h = Harness()
    await h.control(ControlBits.ENABLE)
    await h.command((20.0, 0.0, 0.0))
    await h.advance(0.049)
    assert not (await h.state()).status & DeviceStatus.WATCHDOG_TRIPPED
    await h.advance(0.002)  # 51 ms without a heartbeat
    state = await h.state()
    assert state.status & DeviceStatus.WATCHDOG_TRIPPED and h.sim.watchdog_tripped
    assert not state.status & DeviceStatus.ENABLED
    assert state.applied_mm_s == (0.0, 0.0, 0.0)
    await h.command((20.0, 0.0, 0.0))  # too late: ignored until reset and enable
    assert (await h.state()).applied_mm_s == (0.0, 0.0, 0.0)
    await h.control(ControlBits.ENABLE)
    assert not (await h.state()).status & DeviceStatus.ENABLED
    await h.control(ControlBits.FAULT_RESET | ControlBits.ENABLE)
    state = await h.state()
    assert state.status & DeviceStatus.ENABLED
    assert not state.status & DeviceStatus.WATCHDOG_TRIPPED


async def test_a_repeated_heartbeat_does_not_feed_the_watchdog() -> None:
    h = Harness()
    await h.control(ControlBits.ENABLE)
    await h.command((5.0, 0.0, 0.0))
    for _ in range(6):
        await h.advance(0.01)
        await h.command((5.0, 0.0, 0.0), new_heartbeat=False)
    assert (await h.state()).status & DeviceStatus.WATCHDOG_TRIPPED


async def test_a_fresh_heartbeat_every_tick_keeps_the_drives_on() -> None:
    h = Harness()
    await h.control(ControlBits.ENABLE)
    for _ in range(100):
        await h.command((5.0, 0.0, 0.0))
        await h.advance(0.002)
    state = await h.state()
    assert state.status & DeviceStatus.ENABLED
    assert not state.status & DeviceStatus.WATCHDOG_TRIPPED


async def test_watchdog_timeout_is_configurable() -> None:
    h = Harness()
    assert await h.write(r.HoldingRegister.WATCHDOG_MS, [10]) is None
    assert (await h.state()).watchdog_ms == 10
    await h.control(ControlBits.ENABLE)
    await h.command((5.0, 0.0, 0.0))
    await h.advance(0.012)
    assert (await h.state()).status & DeviceStatus.WATCHDOG_TRIPPED


async def test_estop_latches_until_fault_reset() -> None:
    h = Harness()
    await h.control(ControlBits.ENABLE)
    await h.command((30.0, 0.0, 0.0))
    await h.advance(0.02)
    await h.control(ControlBits.ESTOP | ControlBits.ENABLE)  # ESTOP wins
    assert h.sim.estop_latched
    state = await h.state()
    assert state.status & DeviceStatus.ESTOP_LATCHED
    assert not state.status & DeviceStatus.ENABLED
    await h.command((30.0, 0.0, 0.0))
    await h.advance(0.2)
    state = await h.state()
    assert state.applied_mm_s == (0.0, 0.0, 0.0)
    assert h.robot.true_velocities_mm_s == (0.0, 0.0, 0.0)
    await h.control(ControlBits.ENABLE)
    assert (await h.state()).status & DeviceStatus.ESTOP_LATCHED
    await h.control(ControlBits.FAULT_RESET | ControlBits.ENABLE)
    state = await h.state()
    assert state.status & DeviceStatus.ENABLED
    assert not state.status & DeviceStatus.ESTOP_LATCHED


async def test_estop_button_blocks_reset_while_pressed() -> None:
    h = Harness()
    await h.control(ControlBits.ENABLE)
    assert await h.inject(Injection(FaultKind.ESTOP_BUTTON)) is None
    await h.advance(0.002)
    state = await h.state()
    assert state.status & DeviceStatus.ESTOP_INPUT
    assert state.status & DeviceStatus.ESTOP_LATCHED
    await h.control(ControlBits.FAULT_RESET | ControlBits.ENABLE)
    assert not (await h.state()).status & DeviceStatus.ENABLED
    assert await h.write(r.InjectRegister.CLEAR, [1]) is None
    await h.control(ControlBits.FAULT_RESET | ControlBits.ENABLE)
    state = await h.state()
    assert state.status & DeviceStatus.ENABLED
    assert not state.status & (DeviceStatus.ESTOP_INPUT | DeviceStatus.ESTOP_LATCHED)


async def test_drive_fault_names_the_actuator_and_refuses_enable() -> None:
    h = Harness()
    assert await h.inject(Injection(FaultKind.DRIVE_FAULT, actuator=2, duration_s=0.05)) is None
    state = await h.state()
    assert state.status & r.DRIVE_FAULTS == DeviceStatus.DRIVE2_FAULT
    await h.control(ControlBits.ENABLE)
    assert not (await h.state()).status & DeviceStatus.ENABLED
    await h.advance(0.06)
    await h.control(ControlBits.ENABLE)
    state = await h.state()
    assert state.status & DeviceStatus.ENABLED
    assert not state.status & r.DRIVE_FAULTS


async def test_force_counter_advances_per_sample_and_freezes_on_dropout() -> None:
    h = Harness()
    first = await h.state()
    await h.advance(0.002)
    second = await h.state()
    assert second.force_counter == (first.force_counter + 1) & 0xFFFF
    assert await h.inject(injection_for(ForceDropout())) is None
    frozen = await h.state()
    for _ in range(3):
        await h.advance(0.002)
    later = await h.state()
    assert later.force_counter == frozen.force_counter
    assert later.force_time_us == frozen.force_time_us
    assert later.device_time_us > frozen.device_time_us


async def test_invalid_readings_are_flagged() -> None:
    h = Harness()
    assert await h.inject(Injection(FaultKind.FORCE_NAN)) is None
    assert await h.inject(Injection(FaultKind.POSITION_NAN, actuator=3)) is None
    state = await h.state()
    assert state.status & DeviceStatus.FORCE_INVALID
    assert state.status & DeviceStatus.POSITION3_INVALID
    assert not state.status & DeviceStatus.POSITION1_INVALID
    assert math.isnan(state.force_n) and math.isnan(state.lengths_mm[2])
    assert math.isfinite(state.lengths_mm[0])


async def test_external_force_and_place() -> None:
    h = Harness()
    assert await h.write(r.InjectRegister.EXTERNAL_FORCE, r.encode_force(40.0)) is None
    assert await h.write(r.InjectRegister.PLACE, r.encode_point((0.0, -670.0, 570.0))) is None
    await h.advance(0.002)
    state = await h.state()
    assert state.force_n == pytest.approx(40.0, abs=0.5)
    assert h.robot.pedal_mm == pytest.approx((0.0, -670.0, 570.0), abs=0.05)


async def test_comm_timeout_silences_the_device() -> None:
    h = Harness()
    assert await h.inject(Injection(FaultKind.COMM_TIMEOUT, duration_s=0.01)) is None
    result = await h.sim.handle(4, 0, 0, r.STATE_COUNT, h.registers, None)
    assert result == ExcCodes.DEVICE_BUSY


@pytest.mark.parametrize(
    "fault",
    [
        cls()
        for cls in FAULT_TYPES.values()
        if cls not in (StrokeOverrun, ActuatorRunaway, DriveTrip)
    ]
    + [
        ActuatorRunaway(actuator=3, speed_mm_s=-12.5),
        StrokeOverrun(actuator=2, end="min", speed_mm_s=30.0, overshoot_mm=2.5),
        DriveTrip(actuator=None),
        DriveTrip(actuator=1),
    ],
    ids=lambda fault: fault.kind,
)
def test_every_sim_fault_survives_the_fault_block(fault: SimFault) -> None:
    words = r.encode_injection(injection_for(fault, duration_s=0.25))
    decoded = r.decode_injection(words)
    assert decoded.duration_s == 0.25
    if decoded.kind == FaultKind.COMM_TIMEOUT:
        assert fault_for(decoded) is None
    else:
        assert fault_for(decoded) == fault


@pytest.mark.parametrize(("task", "path"), [("motomed", DEFAULT_CIRCLE), ("cpm", DEFAULT_LINE)])
async def test_built_simulator_puts_the_pedal_on_the_patients_path(
    task: str, path: Trajectory
) -> None:
    sim = build_simulator(load_default_device(), task=task, seed=3)
    assert sim.robot.patient is not None and sim.robot.patient.in_task
    assert path.distance_mm(sim.robot.pedal_mm) < 0.1
    await asyncio.sleep(0.01)
    state = await sim.step()  # the patient feels the pedal: no undefined tangent
    assert math.isfinite(state.mcf_n)


def test_build_simulator_rejects_an_unknown_task() -> None:
    with pytest.raises(ValueError, match="task must be none, motomed or cpm"):
        build_simulator(load_default_device(), task="cycling")


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--port", "70000"], "--port must be in 0..65535"),
        (["--port", "0", "--tick-ms", "0"], "--tick-ms must be in 0.1..100"),
        (["--port", "0", "--watchdog-ms", "2"], "watchdog_ms: 2 is outside 5..1000"),
        (["--port", "0", "--time-origin-us", "-1"], "time_origin_us must be in"),
        (["--port", "0", "--device", "/nonexistent/robot.toml"], "robot.toml"),
    ],
)
def test_command_line_errors_are_one_line_and_status_2(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    error = capsys.readouterr().err.strip().splitlines()[-1]
    assert message in error
    assert "Traceback" not in capsys.readouterr().err
