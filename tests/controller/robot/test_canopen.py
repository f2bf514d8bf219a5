"""CanopenRobot against the CiA 402 drive simulator, both in this process on python-can's
virtual bus (a fresh channel per test), with a third bus member that records the frames."""

from __future__ import annotations

import asyncio
import dataclasses
import time
import uuid
from collections.abc import AsyncIterator
from pathlib import Path

import can
import canopen
import pytest

from controller.device import DEVICES_DIR, DeviceConfig, DeviceError, load_device
from controller.kinematics import Vec3
from controller.robot.base import CommandRejected, CommTimeout, DriveFault, RobotFlags, RobotState
from controller.robot.canopen import (
    CAN_ERR_BUSOFF,
    CAN_ERR_CRTL,
    CAN_ERR_RESTARTED,
    CanopenRobot,
    classify_error_frame,
)
from controller.robot.canopen_config import ForceConfig
from controller.robot.canopen_od import pdo_maps, sdo_entry
from controller.robot.cia402 import PowerState, decode_rpdo
from controller.robot.drive_sim import DriveSimulator
from controller.robot.factory import make_robot
from controller.robot.patient import VirtualPatient
from controller.safety import Kind
from controller.trajectory import DEFAULT_CIRCLE

PERIOD_S = 0.002
DEVICE_PATH = DEVICES_DIR / "helrr-canopen.toml"


class Rig:
    """The drive simulator, the driver and a frame recorder on one virtual channel."""

    def __init__(self, device: DeviceConfig, patient: VirtualPatient | None = None) -> None:
        channel = f"helrr-test-{uuid.uuid4().hex}"
        self.sim_network = canopen.Network(can.Bus(interface="virtual", channel=channel))
        self.sim_network.connect()
        task = "none" if patient is None else "motomed"
        self.sim = DriveSimulator(device, self.sim_network, patient=patient, task=task)
        self.sim.start()
        self.robot_network = canopen.Network(can.Bus(interface="virtual", channel=channel))
        self.robot_network.connect()
        # A generous enable budget: this machine is shared (the default is 0.2 s, inside the
        # loop watchdog's 250 ms).
        self.robot = CanopenRobot(
            device, time.monotonic, network=self.robot_network, enable_timeout_s=2.0
        )
        self.events: list[tuple[Kind, str, float, float]] = []
        self.robot.report_to(lambda *event: self.events.append(event))
        self.sniffer = can.Bus(interface="virtual", channel=channel)
        self.frames: list[can.Message] = []

    def record(self) -> list[can.Message]:
        """The frames seen since the last call (the recorder's queue, drained)."""
        while (message := self.sniffer.recv(0.0)) is not None:
            self.frames.append(message)
        return self.frames

    async def tick(self, count: int = 1, velocities: Vec3 = (0.0, 0.0, 0.0)) -> RobotState:
        """``count`` loop ticks: read, command, wait one period."""
        state: RobotState | None = None
        for _ in range(count):
            state = await self.robot.read()
            await self.robot.command(velocities)
            await asyncio.sleep(PERIOD_S)
        assert state is not None
        return state

    async def until(self, condition: object, timeout_s: float = 3.0,
                    velocities: Vec3 = (0.0, 0.0, 0.0)) -> RobotState:  # fmt: skip
        """Tick until ``condition(state)`` holds (a generous bound: the machine is shared)."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                state = await self.tick(1, velocities)
            except CommTimeout:
                if time.monotonic() > deadline:
                    raise
                await asyncio.sleep(PERIOD_S)
                continue
            if condition(state):  # type: ignore[operator]
                return state
            assert time.monotonic() < deadline, f"not reached: last state {state}"

    def close(self) -> None:
        self.sim.stop()
        self.sim_network.disconnect()
        self.robot_network.disconnect()
        self.sniffer.shutdown()


@pytest.fixture
def device() -> DeviceConfig:
    return load_device(DEVICE_PATH)


@pytest.fixture
async def rig(device: DeviceConfig) -> AsyncIterator[Rig]:
    rig = Rig(device)
    try:
        await rig.robot.connect()
        yield rig
    finally:
        rig.close()


def test_error_frames_are_classified() -> None:
    assert classify_error_frame(CAN_ERR_BUSOFF, b"").bus_off
    lost = classify_error_frame(CAN_ERR_CRTL, bytes([0, 0x01, 0, 0, 0, 0, 0, 0]))
    assert lost.lost_frames and not lost.bus_off
    assert not classify_error_frame(CAN_ERR_CRTL, bytes([0, 0x10])).lost_frames  # warning only
    assert classify_error_frame(CAN_ERR_RESTARTED, b"").restarted


def test_the_factory_builds_the_canopen_driver(device: DeviceConfig) -> None:
    robot = make_robot(device, time.monotonic, period_s=0.005)
    assert isinstance(robot, CanopenRobot) and robot.period_s == 0.005
    with pytest.raises(DeviceError, match="virtual patient"):
        make_robot(device, time.monotonic, patient=object())  # type: ignore[arg-type]


async def test_start_up_configures_every_node_by_sdo(rig: Rig, device: DeviceConfig) -> None:
    for drive in rig.sim.drives:
        node = drive.node
        assert sdo_entry(node, 0x6060).raw == 9
        assert sdo_entry(node, 0x1017).raw == 20
        assert sdo_entry(node, 0x1006).raw == 2000
        assert sdo_entry(node, 0x607D, 1).raw == 0
        assert sdo_entry(node, 0x607D, 2).raw == 210_000
        assert sdo_entry(node, 0x607F).raw == 160_000
        assert node.nmt.state == "OPERATIONAL"
        tpdo = pdo_maps(node.tpdo)
        assert [(v.index, v.subindex) for v in tpdo[1].map] == [(0x6041, 0), (0x6064, 0)]
        assert [(v.index, v.subindex) for v in tpdo[2].map] == [(0x606C, 0)]
        assert [(v.index, v.subindex) for v in pdo_maps(node.rpdo)[1].map] == [
            (0x6040, 0), (0x60FF, 0)]  # fmt: skip
        assert tpdo[1].trans_type == 1
    state = await rig.until(lambda s: True)
    assert state.flags & RobotFlags.BRAKE_ENGAGED and not state.flags & RobotFlags.ENABLED
    # The pedal at the simulator's home (the circle's centre): lengths from counts.
    assert state.lengths_mm == pytest.approx(
        rig.sim.robot.true_lengths_mm, abs=0.006
    )  # 10 µm encoder


async def test_read_starts_the_configuration_without_waiting(device: DeviceConfig) -> None:
    rig = Rig(device)
    try:
        started = time.monotonic()
        with pytest.raises(CommTimeout, match="being configured"):
            await rig.robot.read()
        assert time.monotonic() - started < 0.05  # it never waits for the SDO exchange
        state = await rig.until(lambda s: True, timeout_s=10.0)
        assert state.flags & RobotFlags.BRAKE_ENGAGED
    finally:
        rig.close()


async def test_power_state_machine_through_enable_disable_and_quick_stop(rig: Rig) -> None:
    await rig.until(lambda s: True)
    await rig.robot.command((50.0, 50.0, 50.0))  # ignored: not enabled
    assert rig.robot._targets == [0, 0, 0]
    rig.record()
    await rig.robot.enable()
    assert [d.state for d in rig.sim.drives] == [PowerState.OPERATION_ENABLED] * 3
    rpdos = [decode_rpdo(bytes(m.data)) for m in rig.record() if 0x201 <= m.arbitration_id <= 0x203]
    # shutdown, switch on, enable operation, each with a zero target: never enabled moving.
    assert {0x06, 0x07, 0x0F} <= {word for word, _ in rpdos}
    assert all(target == 0 for _, target in rpdos)
    state = await rig.tick(3)
    assert state.flags & RobotFlags.ENABLED

    await rig.robot.disable()
    await rig.until(lambda s: not s.flags & RobotFlags.ENABLED)
    assert [d.state for d in rig.sim.drives] == [PowerState.SWITCHED_ON] * 3

    await rig.robot.enable()
    await rig.until(lambda s: s.flags & RobotFlags.ENABLED, velocities=(20.0, 0.0, 0.0))
    moving = await rig.until(lambda s: s.velocities_mm_s[0] > 15.0, velocities=(20.0, 0.0, 0.0))
    assert moving.velocities_mm_s[0] == pytest.approx(20.0, abs=5.0)
    await rig.robot.estop()
    assert rig.sim.drives[0].state in (PowerState.QUICK_STOP_ACTIVE, PowerState.OPERATION_ENABLED)
    stopped = await rig.until(
        lambda s: s.velocities_mm_s == (0.0, 0.0, 0.0), velocities=(20.0, 0.0, 0.0)
    )
    assert stopped.flags & RobotFlags.ESTOP_INPUT and not stopped.flags & RobotFlags.ENABLED
    assert [d.state for d in rig.sim.drives] == [PowerState.SWITCH_ON_DISABLED] * 3
    await rig.robot.enable()  # from switch-on disabled again, clearing the e-stop
    state = await rig.tick(2)
    assert state.flags & RobotFlags.ENABLED and not state.flags & RobotFlags.ESTOP_INPUT


async def test_commands_wait_for_the_next_sync(rig: Rig) -> None:
    await rig.until(lambda s: True)
    await rig.robot.enable()
    await rig.tick(2)
    rig.record()
    rig.frames.clear()
    await rig.robot.command((12.5, -3.0, 0.0))
    await asyncio.sleep(0.02)
    assert not [m for m in rig.record() if m.arbitration_id == 0x201]  # queued, not sent
    await rig.robot.read()
    await asyncio.sleep(0.02)
    frames = rig.record()
    ids = [m.arbitration_id for m in frames]
    assert ids.index(0x080) < ids.index(0x201)  # SYNC first, then the RPDOs
    assert decode_rpdo(bytes(frames[ids.index(0x201)].data)) == (0x0F, 12_500)
    assert decode_rpdo(bytes(frames[ids.index(0x202)].data)) == (0x0F, -3_000)


async def test_motion_follows_the_command_with_scale_and_sign(device: DeviceConfig) -> None:
    drives = device.canopen.drives  # type: ignore[union-attr]
    flipped = dataclasses.replace(drives[1], sign=-1, zero_length_mm=575.0)
    canopen_config = dataclasses.replace(device.canopen, drives=(drives[0], flipped, drives[2]))  # type: ignore[arg-type]
    rig = Rig(dataclasses.replace(device, canopen=canopen_config))
    try:
        await rig.robot.connect()
        start = await rig.until(lambda s: True)
        await rig.robot.enable()
        velocities: Vec3 = (10.0, -10.0, 0.0)
        began = time.monotonic()
        state = await rig.until(lambda s: s.lengths_mm[0] > start.lengths_mm[0] + 5.0,
                                velocities=velocities)  # fmt: skip
        assert time.monotonic() - began > 0.4  # 5 mm at 10 mm/s
        assert state.lengths_mm[1] == pytest.approx(start.lengths_mm[1] - (
            state.lengths_mm[0] - start.lengths_mm[0]), abs=0.5)  # fmt: skip
        assert state.lengths_mm == pytest.approx(rig.sim.robot.true_lengths_mm, abs=0.5)
        assert rig.sim.drives[1].velocity_counts_s == pytest.approx(10_000, abs=200)
    finally:
        rig.close()


async def test_a_drive_fault_during_motion_is_an_emergency_and_a_fault(rig: Rig) -> None:
    await rig.until(lambda s: True)
    await rig.robot.enable()
    await rig.until(lambda s: s.velocities_mm_s[0] > 15.0, velocities=(20.0, 0.0, 0.0))
    rig.sim.trip(2, 0x2310)
    # The EMCY and the statusword's fault bit come in separate frames: the fault is flagged as
    # soon as either arrives, and the drive is shown disabled once its statusword says so.
    await rig.until(lambda s: s.flags & RobotFlags.DRIVE_FAULT, velocities=(20.0, 0.0, 0.0))
    await rig.until(
        lambda s: s.flags & RobotFlags.DRIVE_FAULT and not s.flags & RobotFlags.ENABLED,
        velocities=(20.0, 0.0, 0.0),
    )
    kinds = [(kind, message, value) for kind, message, value, _ in rig.events]
    assert (Kind.DRIVE_FAULT, "drive 2 (node 2): EMCY 0x2310 continuous over-current (device "
            "output side) (error register 0x03)", float(0x2310)) in kinds  # fmt: skip
    # The shared power stage brakes: every actuator comes to rest.
    await rig.until(lambda s: s.velocities_mm_s == (0.0, 0.0, 0.0))
    assert rig.sim.drives[1].state is PowerState.FAULT
    with pytest.raises(DriveFault, match=r"drive 2 \(node 2\) stays in fault.*0x2310"):
        await rig.robot.enable()
    rig.sim.clear_trip(2)
    await rig.robot.enable()  # fault reset, then the way up again
    state = await rig.until(lambda s: s.flags & RobotFlags.ENABLED)
    assert not state.flags & RobotFlags.DRIVE_FAULT  # the EMCY reset cleared it
    assert any(e.is_reset for n, e in rig.robot.emergencies if n == 2)


async def test_a_silent_drive_is_a_fault_within_its_heartbeat_budget(rig: Rig) -> None:
    await rig.until(lambda s: True)
    await rig.robot.enable()
    await rig.tick(5)
    silenced = time.monotonic()
    rig.sim.silence(3)
    await rig.until(lambda s: s.flags & RobotFlags.DRIVE_FAULT)
    detected = time.monotonic() - silenced
    lost = [m for kind, m, _, _ in rig.events if "heartbeat lost" in m]
    assert lost and lost[0].startswith("drive 3 (node 3): heartbeat lost")
    # 3 × 20 ms allowed since the last heartbeat, which came up to 20 ms before the silence;
    # the rest is this shared machine's scheduling.
    assert 0.04 <= detected < 1.0
    rig.sim.silence(3, silent=False)
    await rig.until(lambda s: not s.flags & RobotFlags.DRIVE_FAULT)


async def test_a_pdo_that_stops_arriving_ages_and_is_flagged(rig: Rig) -> None:
    first = await rig.until(lambda s: True)
    rig.sim.stop_tpdo(1)
    await asyncio.sleep(0.05)
    late_before = rig.robot.late_pdos
    state = await rig.tick(10)
    assert state.flags & RobotFlags.COMM_FAULT
    assert rig.robot.late_pdos >= late_before + 9  # the first still answered its SYNC
    assert time.monotonic() - state.timestamp_s > 0.05  # its age shows: the supervisor's stale
    assert state.timestamp_s >= first.timestamp_s
    assert state.force_timestamp_s > state.timestamp_s  # the force node still answers
    assert not state.flags & RobotFlags.DRIVE_FAULT  # its heartbeat goes on
    rig.sim.stop_tpdo(1, stopped=False)
    await rig.until(lambda s: time.monotonic() - s.timestamp_s < 0.05)


async def test_bus_off_raises_and_reports_until_the_bus_restarts(rig: Rig) -> None:
    await rig.until(lambda s: True)
    rig.sniffer.send(can.Message(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True, data=b""))
    deadline = time.monotonic() + 3.0
    while not rig.robot.bus_off:
        assert time.monotonic() < deadline
        await asyncio.sleep(0.005)
    with pytest.raises(CommTimeout, match="bus-off"):
        await rig.robot.read()
    with pytest.raises(CommTimeout, match="bus-off"):
        await rig.robot.read()
    assert [m for _, m, _, _ in rig.events].count("CAN bus-off: the drives cannot be reached") == 1
    rig.sniffer.send(can.Message(arbitration_id=CAN_ERR_RESTARTED, is_error_frame=True, data=b""))
    await rig.until(lambda s: True)


async def test_failing_sends_count_as_lost_frames_then_bus_off(rig: Rig) -> None:
    await rig.until(lambda s: True)
    bus = rig.robot_network.bus
    assert bus is not None
    original = bus.send

    def refuse(msg: can.Message, timeout: float | None = None) -> None:
        raise can.CanOperationError("No buffer space available [Error Code 105]")

    bus.send = refuse  # type: ignore[method-assign]
    try:
        with pytest.raises(CommTimeout, match="bus-off"):
            await rig.robot.read()  # SYNC and three RPDOs fail: four in a row
        assert rig.robot.lost_frames == 4
    finally:
        bus.send = original  # type: ignore[method-assign]
    await asyncio.sleep(0.15)
    await rig.until(lambda s: True)  # a probe SYNC went through: the bus is back


async def test_the_open_sto_is_an_estop_input_and_refuses_enable(rig: Rig) -> None:
    await rig.until(lambda s: True)
    await rig.robot.enable()
    rig.sim.open_sto()
    state = await rig.until(lambda s: s.flags & RobotFlags.ESTOP_INPUT)
    assert not state.flags & RobotFlags.ENABLED
    assert any("0x5441" in m for _, m, _, _ in rig.events)
    with pytest.raises(DriveFault, match="STO"):
        await rig.robot.enable()
    rig.sim.close_sto()
    await rig.robot.enable()


async def test_drives_fault_themselves_when_the_rpdos_stop(rig: Rig) -> None:
    await rig.until(lambda s: True)
    await rig.robot.enable()
    await rig.tick(3)
    await asyncio.sleep(0.3)  # the controller stalls: no SYNC, no RPDO (25 × 2 ms allowed)
    assert all(d.state in (PowerState.FAULT, PowerState.FAULT_REACTION_ACTIVE)
               for d in rig.sim.drives)  # fmt: skip
    await rig.until(lambda s: s.flags & RobotFlags.DRIVE_FAULT)
    assert any("0x8250 RPDO timeout" in m for _, m, _, _ in rig.events)


async def test_non_finite_commands_are_rejected_and_zeroed(rig: Rig) -> None:
    await rig.until(lambda s: True)
    await rig.robot.enable()
    await rig.robot.command((5.0, 5.0, 5.0))
    with pytest.raises(CommandRejected):
        await rig.robot.command((float("nan"), 0.0, 0.0))
    assert rig.robot._targets == [0, 0, 0]


async def test_the_force_sensor_on_a_drive_analogue_input(device: DeviceConfig) -> None:
    assert device.canopen is not None
    force = ForceConfig("drive", counts_per_n=10.0, sign=1, range_n=300.0, drive=3)
    rig = Rig(dataclasses.replace(device, canopen=dataclasses.replace(device.canopen, force=force)))
    try:
        await rig.robot.connect()
        assert rig.sim.force_node is None
        rig.sim.robot.external_force_n = 42.0
        state = await rig.until(lambda s: abs(s.mcf_n - 42.0) < 3.0)
        assert state.force_timestamp_s == pytest.approx(state.timestamp_s, abs=0.01)
        maps = pdo_maps(rig.sim.drives[2].node.tpdo)
        assert [(v.index, v.subindex) for v in maps[2].map] == [(0x606C, 0), (0x2400, 1)]
    finally:
        rig.close()


def test_the_canopen_section_is_validated(tmp_path: Path) -> None:
    text = DEVICE_PATH.read_text(encoding="utf-8")
    cases = {
        "node_id = 2": ("node_id = 1", "node ids must differ"),
        'eds = "helrr-force.eds"': ('eds = "missing.eds"', "no file 'missing.eds'"),
        "bitrate = 1000000": ("bitrate = 900000", "bitrate must be one of"),
        'mode = "csv"': ('mode = "csp"', 'mode must be "csv" or "pv"'),
        "counts_per_n = 10.0": ("counts_per_n = 0", "counts_per_n must be a finite number > 0"),
    }
    for original, (replacement, message) in cases.items():
        path = tmp_path / "device.toml"
        path.write_text(text.replace(original, replacement, 1), encoding="utf-8")
        with pytest.raises(DeviceError, match=message):
            load_device(path)
    path.write_text(text.replace('driver = "canopen"', 'driver = "sim"'), encoding="utf-8")
    with pytest.raises(DeviceError, match=r"\[canopen\] section is only for driver canopen"):
        load_device(path)


async def test_the_patient_pedals_once_the_drives_run_and_the_pedal_is_on_its_path(
    device: DeviceConfig,
) -> None:
    patient = VirtualPatient(seed=1)
    rig = Rig(device, patient)
    try:
        await rig.robot.connect()
        await rig.robot.enable()
        # At the circle's centre (the rest position, on the circle's axis) it waits.
        await rig.tick(20)
        assert not patient.in_task
        with rig.sim._lock:
            rig.sim.robot.place(DEFAULT_CIRCLE.point_at(0.25))
        await rig.until(lambda s: patient.in_task)
        await rig.robot.disable()
        await rig.until(lambda s: not patient.in_task)
    finally:
        rig.close()
