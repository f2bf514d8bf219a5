"""The shared-memory CAN bus between processes (``controller.robot.can_shm``): broadcast to
every other member in send order, no echo, frames only from joining on, receive overruns
counted, blocking receives woken by a send (also from another process), members of dead
processes reclaimed, and the CANopen driver and drive simulator over it."""

from __future__ import annotations

import asyncio
import dataclasses
import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import can
import canopen
import pytest

from backend.link.worker import die_with_parent
from controller.device import DEVICES_DIR, load_device
from controller.robot.can_bus import open_bus
from controller.robot.can_reader import BusReader
from controller.robot.can_shm import MAX_MEMBERS, SharedMemoryBus, bus_path
from controller.robot.canopen import CanopenRobot
from controller.robot.drive_sim import DriveSimulator
from controller.robot.sync_receiver import SyncReceiver

DEVICE = load_device(DEVICES_DIR / "helrr-canopen.toml")


def _frame(can_id: int, data: bytes = b"", **flags: bool) -> can.Message:
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=False, **flags)


def _ids(bus: can.BusABC) -> list[int]:
    ids = []
    while (msg := bus.recv(0.0)) is not None:
        ids.append(msg.arbitration_id)
    return ids


@pytest.fixture
def directory(tmp_path: Path) -> Path:
    return tmp_path


@pytest.fixture
def pair(directory: Path) -> Iterator[tuple[SharedMemoryBus, SharedMemoryBus]]:
    first = SharedMemoryBus("pair", directory=directory)
    second = SharedMemoryBus("pair", directory=directory)
    yield first, second
    first.shutdown()
    second.shutdown()


def test_every_other_member_receives_a_frame_and_the_sender_does_not(directory: Path) -> None:
    buses = [SharedMemoryBus("three", directory=directory) for _ in range(3)]
    try:
        buses[0].send(_frame(0x080))
        buses[1].send(_frame(0x181, b"\x01\x02"))
        buses[2].send(_frame(0x182, b"\x03"))
        assert _ids(buses[0]) == [0x181, 0x182]
        assert _ids(buses[1]) == [0x080, 0x182]
        assert _ids(buses[2]) == [0x080, 0x181]  # in the order they were sent
    finally:
        for bus in buses:
            bus.shutdown()


def test_a_frame_keeps_its_fields_and_its_send_time(
    pair: tuple[SharedMemoryBus, SharedMemoryBus],
) -> None:
    first, second = pair
    before = time.time()
    first.send(can.Message(arbitration_id=0x1ABCDEF, data=b"\x01\x02\x03", is_extended_id=True))
    first.send(_frame(0x701, is_remote_frame=True))
    first.send(can.Message(arbitration_id=0x20000004, is_error_frame=True, data=bytes(8)))
    first.send(_frame(0x181, bytes(range(8))))
    extended, remote, error, full = (second.recv(0.0) for _ in range(4))
    assert extended is not None and extended.is_extended_id
    assert (extended.arbitration_id, bytes(extended.data)) == (0x1ABCDEF, b"\x01\x02\x03")
    assert before <= extended.timestamp <= time.time()
    assert remote is not None and remote.is_remote_frame and remote.arbitration_id == 0x701
    assert error is not None and error.is_error_frame
    assert full is not None and bytes(full.data) == bytes(range(8)) and full.dlc == 8
    assert second.recv(0.0) is None


def test_filters_apply(directory: Path) -> None:
    sender = SharedMemoryBus("filters", directory=directory)
    receiver = open_bus("helrr_shm", "filters", 1_000_000, directory=directory,
                        can_filters=[{"can_id": 0x180, "can_mask": 0x780}])  # fmt: skip
    try:
        for can_id in (0x080, 0x181, 0x281, 0x182):
            sender.send(_frame(can_id))
        assert _ids(receiver) == [0x181, 0x182]
    finally:
        sender.shutdown()
        receiver.shutdown()


def test_a_member_receives_only_what_was_sent_after_it_joined(directory: Path) -> None:
    first = SharedMemoryBus("late", directory=directory)
    first.send(_frame(0x100))
    second = SharedMemoryBus("late", directory=directory)
    first.send(_frame(0x101))
    third = SharedMemoryBus("late", directory=directory)
    second.send(_frame(0x102))  # sent before the first member ever looked at the bus again
    try:
        assert _ids(second) == [0x101]
        assert _ids(third) == [0x102]
        assert _ids(first) == [0x102]
    finally:
        for bus in (first, second, third):
            bus.shutdown()


def test_a_reader_that_falls_a_whole_log_behind_counts_what_it_lost(directory: Path) -> None:
    sender = SharedMemoryBus("overrun", directory=directory, slots=16)
    receiver = SharedMemoryBus("overrun", directory=directory)
    try:
        assert receiver._slots == 16  # the first member set the layout
        for n in range(40):
            sender.send(_frame(0x100 + n))
        received = _ids(receiver)
        assert received == [0x100 + n for n in range(40 - 15, 40)]
        assert receiver.overruns == 25
        sender.send(_frame(0x7FF))
        assert _ids(receiver) == [0x7FF]
    finally:
        sender.shutdown()
        receiver.shutdown()


def test_a_blocking_receive_waits_for_a_frame_and_times_out_without_one(
    pair: tuple[SharedMemoryBus, SharedMemoryBus],
) -> None:
    first, second = pair
    started = time.monotonic()
    assert second.recv(0.05) is None
    assert time.monotonic() - started >= 0.05
    sender = threading.Timer(0.1, lambda: first.send(_frame(0x181)))
    sender.start()
    started = time.monotonic()
    msg = second.recv(5.0)
    waited = time.monotonic() - started
    sender.join()
    assert msg is not None and msg.arbitration_id == 0x181
    assert 0.09 <= waited < 2.0


ECHO = """
import sys
from controller.robot.can_shm import SharedMemoryBus
import can
bus = SharedMemoryBus(sys.argv[1], directory=sys.argv[2])
print("ready", flush=True)
while True:
    msg = bus.recv(1.0)
    if msg is None:
        continue
    if msg.arbitration_id == 0x7FF:
        break
    bus.send(can.Message(arbitration_id=msg.arbitration_id + 1, data=msg.data,
                         is_extended_id=False))
bus.shutdown()
"""


def test_frames_cross_processes_both_ways(directory: Path) -> None:
    bus = SharedMemoryBus("processes", directory=directory)
    child = subprocess.Popen(
        [sys.executable, "-c", ECHO, "processes", str(directory)],
        stdout=subprocess.PIPE, text=True, start_new_session=True,
        preexec_fn=die_with_parent,  # noqa: PLW1509 - one prctl call before exec
    )  # fmt: skip
    try:
        assert child.stdout is not None and child.stdout.readline().strip() == "ready"
        for n in range(20):
            bus.send(_frame(0x100, bytes([n])))
            msg = bus.recv(5.0)
            assert msg is not None and (msg.arbitration_id, bytes(msg.data)) == (0x101, bytes([n]))
        bus.send(_frame(0x7FF))
        assert child.wait(10.0) == 0
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
        if child.stdout is not None:
            child.stdout.close()
        bus.shutdown()
    assert not bus_path("processes", directory).exists()  # the last member removed it


def test_a_dead_process_s_member_is_reclaimed_and_the_last_member_removes_the_bus(
    directory: Path,
) -> None:
    child = subprocess.run(
        [sys.executable, "-c",
         "from controller.robot.can_shm import SharedMemoryBus as B; import os; "
         f"b = B('dead', directory={str(directory)!r}); os._exit(0)"],
        check=True,
    )  # fmt: skip
    assert child.returncode == 0
    path = bus_path("dead", directory)
    assert path.exists()  # left behind by a process that never shut its bus down
    buses = [SharedMemoryBus("dead", directory=directory) for _ in range(MAX_MEMBERS)]
    try:
        with pytest.raises(can.CanInitializationError, match="members already"):
            SharedMemoryBus("dead", directory=directory)
        buses[0].send(_frame(0x080))
        assert all(_ids(bus) == [0x080] for bus in buses[1:])
    finally:
        for bus in buses:
            bus.shutdown()
    assert not path.exists()


def test_bad_channels_and_files_are_refused(directory: Path) -> None:
    with pytest.raises(ValueError, match="helrr_shm channel"):
        SharedMemoryBus("../etc", directory=directory)
    bus_path("junk", directory).write_bytes(b"not a bus" * 100)
    with pytest.raises(can.CanInitializationError, match="not a helrr_shm CAN bus"):
        SharedMemoryBus("junk", directory=directory)
    with pytest.raises(ValueError, match="slots"):
        SharedMemoryBus("small", directory=directory, slots=4)


def test_python_can_opens_it_by_name(directory: Path) -> None:
    bus = can.Bus(interface="helrr_shm", channel="by-name", directory=directory)
    try:
        assert isinstance(bus, SharedMemoryBus)
    finally:
        bus.shutdown()


def test_bus_reader_takes_its_frames(pair: tuple[SharedMemoryBus, SharedMemoryBus]) -> None:
    first, second = pair
    delivered: list[int] = []
    reader = BusReader(second, lambda msg: delivered.append(msg.arbitration_id),
                       lambda exc: pytest.fail(f"receive failed: {exc}"))  # fmt: skip
    first.send(_frame(0x181))
    first.send(_frame(0x182))
    assert reader.drain() == 2
    assert delivered == [0x181, 0x182]


def test_the_driver_and_the_drive_simulator_over_shared_memory(directory: Path) -> None:
    """The end-to-end test's path in one process: the driver's BusReader on one member, the
    simulator's SyncReceiver on another; after a pause in the exchange the first read resumes
    it rather than return a sample as old as the pause."""
    channel = f"driver-{os.getpid()}"
    sim_bus = SharedMemoryBus(channel, directory=directory)
    sim_network = canopen.Network(sim_bus)
    simulator = DriveSimulator(DEVICE, sim_network, task="none")
    receiver = SyncReceiver(sim_bus, sim_network, lambda: simulator.sync_period_s)
    receiver.start()
    simulator.start()
    assert DEVICE.canopen is not None
    bus = dataclasses.replace(DEVICE.canopen, interface="helrr_shm", channel=channel,
                              bus_options={"directory": str(directory)})  # fmt: skip
    device = dataclasses.replace(DEVICE, canopen=bus)
    robot = CanopenRobot(device, time.monotonic, period_s=0.002)

    async def run() -> None:
        await robot.connect()
        await robot.enable()
        for _ in range(50):
            state = await robot.read()
            await robot.command((0.0, 0.0, 0.0))
            await asyncio.sleep(0.002)
        resumed = robot.resumes
        await asyncio.sleep(0.05)  # the loop stops reading for 25 periods
        read_s = time.monotonic()
        state = await robot.read()
        assert robot.resumes == resumed + 1
        assert read_s - state.timestamp_s < 0.02  # the resuming SYNC's answer, not 50 ms old
        await robot.close()
        assert state.lengths_mm == pytest.approx(simulator.robot.true_lengths_mm, abs=0.1)

    try:
        asyncio.run(run())
        assert receiver.frames > 50 and simulator.syncs > 50
    finally:
        receiver.stop()
        simulator.stop()
        sim_network.disconnect()
