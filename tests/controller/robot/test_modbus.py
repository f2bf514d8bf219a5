"""The Modbus driver: its pure parts, and the driver against the device simulator in a separate
process (started on a free port, torn down even when a test fails)."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import itertools
import math
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import AsyncIterator, Iterator
from pathlib import Path

import pytest
from pymodbus.client import AsyncModbusTcpClient
from pymodbus.server import ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from controller.device import DeviceConfig, DeviceError, load_default_device
from controller.kinematics import Vec3, inverse
from controller.robot import registers as r
from controller.robot.base import CommandRejected, CommTimeout, DriveFault, RobotFlags, RobotState
from controller.robot.factory import make_robot
from controller.robot.modbus import DeviceClock, ModbusRobot
from controller.robot.registers import ControlBits, DriverError, FaultKind, Injection

TIMEOUT_S = 0.25
"""Per-request timeout in these tests: generous, the machine running them is shared."""
WATCHDOG_MS = 100
"""The device watchdog in these tests: twice the default, for the same reason."""
HOME_MM: Vec3 = (0.0, -670.0, 470.0)
STARTUP_TIMEOUT_S = 20.0


# --- the device simulator as a subprocess ------------------------------------------------------


class SimProcess:
    def __init__(self, directory: Path, *extra_args: str) -> None:
        self.port_file = directory / "port"
        self.log_path = directory / "device_sim.log"
        self._log = self.log_path.open("wb")
        self.process = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "controller.robot.device_sim",
                "--port",
                "0",
                "--port-file",
                str(self.port_file),
                *extra_args,
            ],
            stdin=subprocess.DEVNULL,
            stdout=self._log,
            stderr=subprocess.STDOUT,
        )
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        while not self.port_file.exists():
            if self.process.poll() is not None or time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"device simulator did not start:\n{self.log()}")
            time.sleep(0.02)
        self.port = int(self.port_file.read_text(encoding="utf-8"))

    def log(self) -> str:
        return self.log_path.read_text(encoding="utf-8", errors="replace")

    def stop(self) -> None:
        if self.process.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.process.pid, signal.SIGCONT)
            self.process.terminate()
            try:
                self.process.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(timeout=5.0)
        self._log.close()


@pytest.fixture(scope="module")
def device_sim(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SimProcess]:
    sim = SimProcess(tmp_path_factory.mktemp("device_sim"))
    try:
        yield sim
    finally:
        sim.stop()


@pytest.fixture
def own_sim(tmp_path: Path) -> Iterator[SimProcess]:
    """A simulator for one test (for tests that freeze or kill it)."""
    sim = SimProcess(tmp_path)
    try:
        yield sim
    finally:
        sim.stop()


class SimControl:
    """Raw access to the simulator's fault-injection block, as a test bench would have."""

    def __init__(self, port: int) -> None:
        self.client = AsyncModbusTcpClient(
            "127.0.0.1", port=port, timeout=2.0, retries=0, reconnect_delay=0
        )

    async def __aenter__(self) -> SimControl:
        assert await self.client.connect()
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        self.client.close()

    async def write(self, address: int, words: list[int]) -> None:
        response = await self.client.write_registers(address, words, device_id=1)
        assert not response.isError(), response

    async def inject(self, injection: Injection) -> None:
        await self.write(r.InjectRegister.FAULT_KIND, r.encode_injection(injection))

    async def reset(self) -> None:
        await self.write(r.InjectRegister.CLEAR, [1])
        await self.write(r.HoldingRegister.CONTROL, [r.encode_control(ControlBits.FAULT_RESET)])
        await self.write(r.HoldingRegister.CONTROL, [r.encode_control(ControlBits.DISABLE)])
        await self.write(r.InjectRegister.EXTERNAL_FORCE, r.encode_force(0.0))
        await self.write(r.InjectRegister.PLACE, r.encode_point(HOME_MM))


def make_driver(port: int, **kwargs: object) -> ModbusRobot:
    return ModbusRobot(
        load_default_device(),
        "127.0.0.1",
        port,
        timeout_s=TIMEOUT_S,
        reconnect_interval_s=0.2,
        watchdog_ms=WATCHDOG_MS,
        **kwargs,  # type: ignore[arg-type]
    )


@pytest.fixture
async def control(device_sim: SimProcess) -> AsyncIterator[SimControl]:
    async with SimControl(device_sim.port) as sim_control:
        await sim_control.reset()
        yield sim_control


@pytest.fixture
async def robot(device_sim: SimProcess, control: SimControl) -> AsyncIterator[ModbusRobot]:
    driver = make_driver(device_sim.port)
    try:
        yield driver
    finally:
        await driver.close()


async def drive(robot: ModbusRobot, velocities_mm_s: Vec3, duration_s: float) -> RobotState:
    """Command ``velocities_mm_s`` every 5 ms for ``duration_s``, reading the state each time."""
    end_s = time.monotonic() + duration_s
    state = await robot.read()
    while time.monotonic() < end_s:
        await robot.command(velocities_mm_s)
        await asyncio.sleep(0.005)
        state = await robot.read()
    return state


async def read_until_it_fails(robot: ModbusRobot) -> None:
    """Read every 5 ms, as a loop would, until ``read()`` raises (it returns the last state it
    has while answers are missing, and raises once one is overdue)."""
    deadline_s = time.monotonic() + 10 * TIMEOUT_S
    while time.monotonic() < deadline_s:
        await robot.read()
        await asyncio.sleep(0.005)
    raise AssertionError("read() kept answering")


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


# --- pure parts --------------------------------------------------------------------------------


def test_device_clock_first_reading_maps_to_its_arrival() -> None:
    clock = DeviceClock()
    assert clock.observe(5_000_000, received_s=100.0) == pytest.approx(100.0)
    assert clock.to_local(4_998_000) == pytest.approx(99.998)


def test_device_clock_keeps_the_fastest_answer() -> None:
    clock = DeviceClock()
    clock.observe(0, received_s=10.003)  # a slow first answer: 3 ms latency
    assert clock.observe(10_000, received_s=10.0105) == pytest.approx(10.0105)  # 0.5 ms
    # A slow answer later barely moves the mapping: the sample is dated 10 ms after the fast
    # one (plus the 1 ms/s drift allowance over 19.5 ms), not at its own late arrival.
    expected_s = 10.0205 + 1e-3 * (10.030 - 10.0105)
    assert clock.observe(20_000, received_s=10.030) == pytest.approx(expected_s, abs=1e-9)


def test_device_clock_unwraps_the_counter() -> None:
    clock = DeviceClock()
    start = (1 << 32) - 1500
    clock.observe(start, received_s=1.0)
    assert clock.observe(500, received_s=1.002) == pytest.approx(1.002)
    assert clock.to_local(start) == pytest.approx(1.0)
    assert clock.restarts == 0


def test_device_clock_follows_a_slow_device_clock() -> None:
    clock = DeviceClock()
    worst_lag_s = 0.0
    for k in range(50_001):  # 100 s at 500 Hz, the device clock 500 ppm slow, 0.3 ms latency
        t_s = k * 0.002
        device_us = round(t_s * (1 - 500e-6) * 1e6)
        mapped = clock.observe(device_us, received_s=t_s + 0.0003)
        assert mapped <= t_s + 0.0003 + 1e-9
        worst_lag_s = max(worst_lag_s, t_s - mapped)
    assert worst_lag_s < 0.001


def test_device_clock_detects_a_restart() -> None:
    clock = DeviceClock()
    clock.observe(900_000_000, received_s=900.0)
    assert clock.observe(1_000, received_s=900.002) == pytest.approx(900.002)
    assert clock.restarts == 1


def test_device_clock_needs_a_reading_first() -> None:
    with pytest.raises(DriverError, match="no reading"):
        DeviceClock().to_local(0)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"port": 0}, "port must be in 1..65535"),
        ({"unit_id": 256}, "unit_id must be in 0..255"),
        ({"timeout_s": 0.0}, "timeout_s must be a finite number > 0"),
        ({"timeout_s": math.nan}, "timeout_s"),
        ({"watchdog_ms": 3}, "watchdog_ms: 3 is outside 5..1000"),
        ({"host": " "}, "host must not be empty"),
    ],
)
def test_constructor_names_the_bad_argument(kwargs: dict[str, object], message: str) -> None:
    arguments: dict[str, object] = {"host": "127.0.0.1", **kwargs}
    with pytest.raises(ValueError, match=message):
        ModbusRobot(load_default_device(), **arguments)  # type: ignore[arg-type]


def modbus_device(**options: str | int | float | bool) -> DeviceConfig:
    return dataclasses.replace(load_default_device(), driver="modbus", driver_options=options)


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({}, "driver_options.host must be"),
        ({"host": "h", "baud": 9600}, "unknown option.*baud"),
        ({"host": "h", "port": "502"}, "driver_options.port must be an integer"),
        ({"host": "h", "unit_id": True}, "driver_options.unit_id must be an integer"),
        ({"host": "h", "timeout_s": "fast"}, "driver_options.timeout_s must be a number"),
        ({"host": "h", "port": 70000}, "driver_options: port must be in 1..65535"),
    ],
)
def test_from_device_names_the_bad_option(
    options: dict[str, str | int | float | bool], message: str
) -> None:
    with pytest.raises(DeviceError, match=message):
        ModbusRobot.from_device(modbus_device(**options), now=time.monotonic)


async def test_nothing_listening_is_a_comm_timeout_and_retries_are_spaced() -> None:
    robot = make_driver(free_port())
    with pytest.raises(CommTimeout, match="cannot connect"):
        await robot.read()
    start = time.monotonic()
    with pytest.raises(CommTimeout, match="next attempt in"):
        await robot.command((0.0, 0.0, 0.0))
    assert time.monotonic() - start < 0.05  # fails fast instead of blocking the loop
    with pytest.raises(CommTimeout, match="cannot connect"):
        await robot.estop()  # an e-stop is always tried, spacing or not
    assert not robot.connected


# --- a device that does not speak this map -----------------------------------------------------


async def _serve(device: SimDevice) -> tuple[ModbusTcpServer, int]:
    server = ModbusTcpServer(device, address=("127.0.0.1", 0))
    await server.serve_forever(background=True)
    sockets = getattr(server.transport, "sockets", ())
    return server, int(sockets[0].getsockname()[1])


async def test_a_device_without_the_map_is_a_driver_error() -> None:
    server, port = await _serve(
        SimDevice(id=0, simdata=[SimData(0, count=40, datatype=DataType.REGISTERS)])
    )
    try:
        with pytest.raises(DriverError, match=r"set watchdog.*exception 2 \(illegal data address"):
            await make_driver(port).connect()
    finally:
        await server.shutdown()  # type: ignore[no-untyped-call]


async def test_a_device_speaking_another_map_version_is_refused() -> None:
    words = [0x0200] + [0] * 6 + [r.WATCHDOG_DEFAULT_MS] + [0] * 22
    server, port = await _serve(
        SimDevice(
            id=0,
            simdata=[
                SimData(0, values=words, datatype=DataType.REGISTERS),
                SimData(0x100, count=9, datatype=DataType.REGISTERS),
            ],
        )
    )
    try:
        robot = make_driver(port)
        with pytest.raises(DriverError, match=r"register map 2\.0"):
            await robot.connect()
        assert not robot.connected
    finally:
        await server.shutdown()  # type: ignore[no-untyped-call]


async def test_a_device_that_ignores_the_watchdog_setting_is_refused() -> None:
    words = [r.MAP_VERSION] + [0] * 6 + [r.WATCHDOG_DEFAULT_MS] + [0] * 22
    server, port = await _serve(
        SimDevice(
            id=0,
            simdata=[
                SimData(0, values=words, datatype=DataType.REGISTERS),
                SimData(0x100, count=9, datatype=DataType.REGISTERS),
            ],
        )
    )
    try:
        with pytest.raises(DriverError, match="runs a 50 ms watchdog, 100 ms was set"):
            await make_driver(port).connect()
    finally:
        await server.shutdown()  # type: ignore[no-untyped-call]


async def test_an_unchanged_force_counter_keeps_the_force_timestamp() -> None:
    """A device whose force time register runs on but whose counter stands still repeats an
    old sample: the driver keeps that sample's timestamp."""
    ticks = [0]

    async def advance_times(  # noqa: PLR0917 -- the signature pymodbus calls
        function_code: int,
        start_address: int,
        address: int,
        count: int,
        registers: list[int],
        values: list[int] | list[bool] | None,
    ) -> None:
        if values is None and function_code == 4:
            ticks[0] += 1
            now_us = 1_000_000 + 10_000 * ticks[0]
            registers[2:4] = [now_us >> 16, now_us & 0xFFFF]
            registers[8:10] = [now_us >> 16, now_us & 0xFFFF]  # "fresh", says the register

    words = [r.MAP_VERSION] + [0] * 6 + [WATCHDOG_MS] + [0] * 22
    words[r.InputRegister.FORCE_COUNTER] = 41
    server, port = await _serve(
        SimDevice(
            id=0,
            simdata=[
                SimData(0, values=words, datatype=DataType.REGISTERS),
                SimData(0x100, count=9, datatype=DataType.REGISTERS),
            ],
            action=advance_times,
        )
    )
    try:
        robot = make_driver(port)
        first = await robot.read()
        await asyncio.sleep(0.02)
        later = await robot.read()
        assert later.timestamp_s > first.timestamp_s
        assert later.force_timestamp_s == first.force_timestamp_s
        await robot.close()
    finally:
        await server.shutdown()  # type: ignore[no-untyped-call]


# --- against the device simulator --------------------------------------------------------------


async def test_reads_the_simulated_robot(robot: ModbusRobot) -> None:
    before_s = time.monotonic()
    state = await robot.read()
    after_s = time.monotonic()
    assert state.flags & RobotFlags.SIMULATED
    assert state.flags & RobotFlags.BRAKE_ENGAGED
    assert not state.flags & (RobotFlags.ENABLED | RobotFlags.COMM_FAULT)
    home_lengths = inverse(HOME_MM, load_default_device().geometry)
    assert state.lengths_mm == pytest.approx(home_lengths, abs=0.011)
    assert state.velocities_mm_s == (0.0, 0.0, 0.0)
    assert before_s - 0.05 < state.timestamp_s <= after_s
    assert state.force_timestamp_s == pytest.approx(state.timestamp_s, abs=0.003)
    assert abs(state.mcf_n) < 5.0  # sensor noise and tremor only
    device_state = robot.last_device_state
    assert device_state is not None and device_state.map_version == r.MAP_VERSION


async def test_enable_and_command_move_the_actuators_as_commanded(robot: ModbusRobot) -> None:
    start = await robot.read()
    await robot.enable()
    state = await drive(robot, (20.0, 0.0, -10.0), 0.3)
    assert state.flags & RobotFlags.ENABLED
    assert not state.flags & RobotFlags.COMM_FAULT
    assert state.velocities_mm_s == pytest.approx((20.0, 0.0, -10.0), abs=0.5)
    assert state.lengths_mm[0] - start.lengths_mm[0] > 4.0
    assert state.lengths_mm[1] == pytest.approx(start.lengths_mm[1], abs=0.02)
    assert start.lengths_mm[2] - state.lengths_mm[2] > 2.0
    device_state = robot.last_device_state
    assert device_state is not None
    assert device_state.applied_mm_s == (20.0, 0.0, -10.0)
    # A read echoes the last command the device had received when it was read (sent half way
    # between two calls, and one command in flight at most): the driver checks it against the
    # heartbeat it recorded with the read (no COMM_FAULT above); never a heartbeat not sent.
    assert 0 < device_state.heartbeat_echo <= robot.heartbeat
    assert state.timestamp_s > start.timestamp_s + 0.25


async def test_heartbeat_loss_zeroes_the_outputs(robot: ModbusRobot) -> None:
    await robot.enable()
    await drive(robot, (0.0, 0.0, 20.0), 0.1)
    await asyncio.sleep(3 * WATCHDOG_MS * 1e-3)  # no heartbeat for three watchdog periods
    state = await robot.read_fresh()
    assert state.flags & RobotFlags.COMM_FAULT
    assert not state.flags & RobotFlags.ENABLED
    device_state = robot.last_device_state
    assert device_state is not None
    assert device_state.status & r.DeviceStatus.WATCHDOG_TRIPPED
    assert device_state.applied_mm_s == (0.0, 0.0, 0.0)
    state = await drive(robot, (0.0, 0.0, 20.0), 0.2)  # commands after the trip are ignored
    assert state.velocities_mm_s == (0.0, 0.0, 0.0)
    device_state = robot.last_device_state
    assert device_state is not None and device_state.applied_mm_s == (0.0, 0.0, 0.0)
    await robot.enable()  # an explicit enable resets the trip
    state = await drive(robot, (0.0, 0.0, 5.0), 0.1)
    assert state.flags & RobotFlags.ENABLED
    assert not state.flags & RobotFlags.COMM_FAULT


async def test_estop_latches(robot: ModbusRobot) -> None:
    await robot.enable()
    await drive(robot, (30.0, 0.0, 0.0), 0.1)
    await robot.estop()
    state = await drive(robot, (30.0, 0.0, 0.0), 0.2)
    assert state.flags & RobotFlags.ESTOP_INPUT
    assert not state.flags & RobotFlags.ENABLED
    assert state.velocities_mm_s == (0.0, 0.0, 0.0)
    device_state = robot.last_device_state
    assert device_state is not None and device_state.applied_mm_s == (0.0, 0.0, 0.0)
    await asyncio.sleep(0.1)
    assert (await robot.read()).flags & RobotFlags.ESTOP_INPUT  # still latched
    await robot.enable()
    state = await robot.read()
    assert state.flags & RobotFlags.ENABLED
    assert not state.flags & RobotFlags.ESTOP_INPUT


async def test_enable_refused_while_the_estop_button_is_pressed(
    robot: ModbusRobot, control: SimControl
) -> None:
    await control.inject(Injection(FaultKind.ESTOP_BUTTON))
    with pytest.raises(DriveFault, match="e-stop circuit is open"):
        await robot.enable()
    assert (await robot.read()).flags & RobotFlags.ESTOP_INPUT
    await control.write(r.InjectRegister.CLEAR, [1])
    await robot.enable()
    assert (await robot.read()).flags & RobotFlags.ENABLED


async def test_enable_refused_during_a_drive_fault(robot: ModbusRobot, control: SimControl) -> None:
    await control.inject(Injection(FaultKind.DRIVE_FAULT, actuator=3))
    with pytest.raises(DriveFault, match="fault on drive 3"):
        await robot.enable()
    assert (await robot.read()).flags & RobotFlags.DRIVE_FAULT


async def test_a_force_dropout_freezes_the_force_timestamp(
    robot: ModbusRobot, control: SimControl
) -> None:
    await control.inject(Injection(FaultKind.FORCE_DROPOUT))
    first = await robot.read_fresh()
    await asyncio.sleep(0.05)
    later = await robot.read_fresh()
    assert later.timestamp_s - first.timestamp_s > 0.04
    assert later.force_timestamp_s == first.force_timestamp_s
    assert later.mcf_n == first.mcf_n


async def test_invalid_readings_come_back_as_nan(robot: ModbusRobot, control: SimControl) -> None:
    await control.inject(Injection(FaultKind.FORCE_NAN))
    await control.inject(Injection(FaultKind.POSITION_NAN, actuator=2))
    state = await robot.read()
    assert math.isnan(state.mcf_n)
    assert math.isnan(state.lengths_mm[1])
    assert math.isfinite(state.lengths_mm[0]) and math.isfinite(state.lengths_mm[2])


async def test_external_force_reaches_the_reading(robot: ModbusRobot, control: SimControl) -> None:
    await control.write(r.InjectRegister.EXTERNAL_FORCE, r.encode_force(-60.0))
    await asyncio.sleep(0.01)
    assert (await robot.read()).mcf_n == pytest.approx(-60.0, abs=5.0)


async def test_a_non_finite_command_is_rejected_and_brakes(robot: ModbusRobot) -> None:
    await robot.enable()
    await drive(robot, (0.0, 0.0, 15.0), 0.05)
    with pytest.raises(CommandRejected, match="not a finite number"):
        await robot.command((0.0, 0.0, math.nan))
    await robot.read_fresh()
    device_state = robot.last_device_state
    assert device_state is not None and device_state.applied_mm_s == (0.0, 0.0, 0.0)


async def test_a_silent_device_times_out_and_the_driver_reconnects(
    robot: ModbusRobot, control: SimControl
) -> None:
    await robot.enable()
    await drive(robot, (5.0, 0.0, 0.0), 0.05)
    await control.inject(Injection(FaultKind.COMM_TIMEOUT, duration_s=0.6))
    start = time.monotonic()
    with pytest.raises(CommTimeout, match="no answer"):
        await read_until_it_fails(robot)
    elapsed_s = time.monotonic() - start
    assert TIMEOUT_S * 0.9 < elapsed_s < TIMEOUT_S + 0.15
    assert not robot.connected
    await asyncio.sleep(0.6)
    state = await robot.read()  # reconnected
    assert robot.connected
    assert state.flags & RobotFlags.COMM_FAULT
    assert not state.flags & RobotFlags.ENABLED  # the device's watchdog stopped the drives
    assert not (await robot.read()).flags & RobotFlags.ENABLED


async def test_emergency_halt_from_another_thread_latches_an_estop(robot: ModbusRobot) -> None:
    await robot.enable()
    await drive(robot, (0.0, 0.0, 25.0), 0.1)
    await asyncio.to_thread(robot.emergency_halt)  # no event loop on that thread
    state = await drive(robot, (0.0, 0.0, 25.0), 0.15)
    assert state.flags & RobotFlags.ESTOP_INPUT
    assert not state.flags & RobotFlags.ENABLED
    assert state.velocities_mm_s == (0.0, 0.0, 0.0)
    await robot.enable()
    assert (await robot.read()).flags & RobotFlags.ENABLED


def test_emergency_halt_without_a_device_is_a_comm_timeout() -> None:
    with pytest.raises(CommTimeout, match="emergency halt"):
        make_driver(free_port()).emergency_halt()


async def test_the_simulator_refuses_writes_outside_the_map(control: SimControl) -> None:
    for address, words in ((0, [1]), (0x0300, [1]), (r.COMMAND_ADDRESS, [1, 0, 0])):
        response = await control.client.write_registers(address, words, device_id=1)
        assert response.isError()
        assert response.exception_code == 2  # illegal data address
    response = await control.client.write_registers(r.HoldingRegister.WATCHDOG_MS, [2000])
    assert response.isError() and response.exception_code == 3  # illegal data value


async def test_the_factory_builds_the_driver_from_the_device_file(device_sim: SimProcess) -> None:
    device = modbus_device(host="127.0.0.1", port=device_sim.port, unit_id=7, timeout_s=TIMEOUT_S)
    robot = make_robot(device, time.monotonic)
    assert isinstance(robot, ModbusRobot)
    try:
        assert (await robot.read()).flags & RobotFlags.SIMULATED
    finally:
        await robot.close()


async def test_a_killed_simulator_is_a_comm_timeout_within_the_timeout(
    own_sim: SimProcess,
) -> None:
    robot = make_driver(own_sim.port)
    await robot.enable()
    await robot.read()
    own_sim.process.kill()
    own_sim.process.wait(timeout=5.0)
    start = time.monotonic()
    with pytest.raises(CommTimeout):
        await read_until_it_fails(robot)  # as soon as the event loop sees the connection close
    assert time.monotonic() - start <= TIMEOUT_S + 0.05
    start = time.monotonic()
    with pytest.raises(CommTimeout):
        await robot.command((0.0, 0.0, 0.0))
    assert time.monotonic() - start <= TIMEOUT_S + 0.05
    await robot.close()


async def test_a_frozen_simulator_is_a_comm_timeout_after_the_timeout(
    own_sim: SimProcess,
) -> None:
    robot = make_driver(own_sim.port)
    await robot.read_fresh()
    os.kill(own_sim.process.pid, signal.SIGSTOP)
    try:
        start = time.monotonic()
        await robot.command((0.0, 0.0, 0.0))  # sent, not awaited: returns at once
        assert time.monotonic() - start < TIMEOUT_S / 2
        with pytest.raises(CommTimeout, match="no answer"):
            await read_until_it_fails(robot)
        elapsed_s = time.monotonic() - start
    finally:
        os.kill(own_sim.process.pid, signal.SIGCONT)
    assert TIMEOUT_S * 0.9 < elapsed_s < TIMEOUT_S + 0.15
    await asyncio.sleep(0.2)
    assert (await robot.read()).flags & RobotFlags.COMM_FAULT  # reconnected, failure reported
    await robot.close()


async def test_timestamps_stay_monotonic_across_the_device_counter_wrap(tmp_path: Path) -> None:
    sim = SimProcess(tmp_path, "--time-origin-us", str((1 << 32) - 300_000))
    try:
        robot = make_driver(sim.port)
        raw: list[int] = []
        stamps: list[float] = []
        end_s = time.monotonic() + 0.6
        while time.monotonic() < end_s:
            # A fresh read each time: read() may repeat its last state when no answer came.
            state = await robot.read_fresh()
            arrived_s = time.monotonic()
            assert state.timestamp_s <= arrived_s
            assert arrived_s - state.timestamp_s < 0.1
            device_state = robot.last_device_state
            assert device_state is not None
            raw.append(device_state.device_time_us)
            stamps.append(state.timestamp_s)
            await asyncio.sleep(0.02)
        await robot.close()
    finally:
        sim.stop()
    assert any(later < earlier for earlier, later in itertools.pairwise(raw))  # wrapped
    assert all(later > earlier for earlier, later in itertools.pairwise(stamps))


@pytest.mark.slow
async def test_an_fpvc_session_runs_through_the_driver(tmp_path: Path) -> None:
    """The control loop, unchanged, runs a MOTomed session on the simulated robot behind the
    register map: only the device file differs from a simulated run."""
    from controller.clock import RealClock
    from controller.loop import ControlLoop, run_session
    from controller.session import SafetyConfig, SessionSpec

    sim = SimProcess(tmp_path, "--task", "motomed", "--seed", "5")
    try:
        device = modbus_device(
            host="127.0.0.1", port=sim.port, timeout_s=TIMEOUT_S, watchdog_ms=WATCHDOG_MS
        )
        clock = RealClock()
        robot = make_robot(device, clock.now)
        # 100 Hz: the machine running the tests is shared, 500 Hz is for bench/ to measure.
        # Deadlines and staleness belong to bench/ too: a loaded machine starves the simulator
        # process for tens of ms, before the session (idle) as during it.
        relaxed = {"max_missed_deadlines": 100, "stale_periods": 10.0, "frozen_force_s": 1.0}
        loop = ControlLoop(
            robot, device, clock, period_s=0.01, watchdog_timeout_s=0.5,
            safety=SafetyConfig(**relaxed),
        )  # fmt: skip
        spec = SessionSpec.model_validate(
            {
                "session_id": "modbus-1",
                "mode": "motomed",
                "duration_s": 2.0,
                "period_s": 0.01,
                # Deadlines belong to bench/: a shared test machine may miss a few in a row.
                "safety": relaxed,
            }
        )
        try:
            summary = await run_session(loop, spec, max_s=20.0)
        except TimeoutError as exc:
            events = "\n".join(str(event) for event in loop.events.drain())
            raise AssertionError(f"{exc}; state {loop.state}; events:\n{events}") from exc
        assert isinstance(robot, ModbusRobot)
        await robot.close()
    finally:
        sim.stop()
    assert summary.reason == "program complete", sim.log()[-2000:]
    assert summary.safety_events == 0
    assert summary.mean_speed_mm_s > 20.0  # the patient in the simulator's process pedals
    assert summary.rms_error_mm < 10.0
