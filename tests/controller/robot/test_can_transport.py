"""The simulated bus between processes and the driver's receive path on it: the echo-free
``udp_multicast`` bus, ``BusReader``, the drive simulator's SYNC window, and a TPDO's
attribution to the SYNC it answered by its arrival time."""

from __future__ import annotations

import asyncio
import dataclasses
import random
import threading
import time
from collections.abc import Iterator

import can
import canopen
import pytest

from controller.device import DEVICES_DIR, load_device
from controller.robot.can_reader import BusReader
from controller.robot.can_udp import EchoFreeUdpMulticastBus
from controller.robot.canopen import CanopenRobot, _Slot
from controller.robot.drive_sim import DriveSimulator
from controller.robot.sync_receiver import IDLE_TIMEOUT_S, SyncReceiver, receive_timeout_s

DEVICE = load_device(DEVICES_DIR / "helrr-canopen.toml")


def _group() -> tuple[str, int]:
    return f"239.76.{random.randint(1, 254)}.{random.randint(1, 254)}", random.randint(20000, 60000)


def _frame(can_id: int, data: bytes = b"") -> can.Message:
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=False)


def _recv_all(bus: can.BusABC, wait_s: float = 0.5) -> list[int]:
    """The ids of the frames ``bus`` receives until it has been quiet for a moment."""
    ids: list[int] = []
    deadline_s = time.monotonic() + wait_s
    while time.monotonic() < deadline_s:
        msg = bus.recv(0.05)
        if msg is not None:
            ids.append(msg.arbitration_id)
    return ids


@pytest.fixture
def buses() -> Iterator[tuple[EchoFreeUdpMulticastBus, EchoFreeUdpMulticastBus, can.BusABC]]:
    group, port = _group()
    first = EchoFreeUdpMulticastBus(group, port=port, fd=False)
    second = EchoFreeUdpMulticastBus(group, port=port, fd=False)
    plain = can.Bus(interface="udp_multicast", channel=group, port=port, fd=False)
    yield first, second, plain
    for bus in (first, second, plain):
        bus.shutdown()


def test_an_echo_free_bus_never_receives_its_own_frames(
    buses: tuple[EchoFreeUdpMulticastBus, EchoFreeUdpMulticastBus, can.BusABC],
) -> None:
    first, second, plain = buses
    first.send(_frame(0x080))
    second.send(_frame(0x181, b"\x01\x02"))
    assert _recv_all(first) == [0x181]
    assert _recv_all(second) == [0x080]
    assert sorted(_recv_all(plain)) == [0x080, 0x181]  # python-can's own member sees both


def test_a_non_blocking_read_looks_past_an_own_frame(
    buses: tuple[EchoFreeUdpMulticastBus, EchoFreeUdpMulticastBus, can.BusABC],
) -> None:
    first, second, _ = buses
    first.send(_frame(0x080))  # queued first on first's socket, and dropped there
    second.send(_frame(0x181))
    time.sleep(0.2)
    msg = first.recv(0.0)
    assert msg is not None and msg.arbitration_id == 0x181
    assert first.recv(0.0) is None


def test_bus_reader_delivers_on_the_draining_thread_and_in_the_background_when_idle(
    buses: tuple[EchoFreeUdpMulticastBus, EchoFreeUdpMulticastBus, can.BusABC],
) -> None:
    first, second, _ = buses
    delivered: list[tuple[int, str]] = []
    reader = BusReader(
        first,
        lambda msg: delivered.append((msg.arbitration_id, threading.current_thread().name)),
        lambda exc: pytest.fail(f"receive failed: {exc}"),
        idle_s=0.05,
    )
    reader.start()
    try:
        # Drained every 10 ms (well within idle_s): the thread stays out of it.
        for can_id in (0x181, 0x182, 0x183):
            second.send(_frame(can_id))
            deadline_s = time.monotonic() + 2.0
            while len(delivered) < 1 + (can_id - 0x181) and time.monotonic() < deadline_s:
                reader.drain()
                time.sleep(0.01)
        assert [d[0] for d in delivered] == [0x181, 0x182, 0x183]
        assert {d[1] for d in delivered} == {threading.current_thread().name}
        assert reader.drained == 3
        # No drain any more: the thread takes the next frame by itself.
        second.send(_frame(0x701, b"\x05"))
        deadline_s = time.monotonic() + 2.0
        while len(delivered) < 4 and time.monotonic() < deadline_s:
            time.sleep(0.01)
        assert delivered[3] == (0x701, "can-reader")
    finally:
        reader.stop()


def test_a_receiver_that_raises_does_not_reach_the_draining_thread(
    buses: tuple[EchoFreeUdpMulticastBus, EchoFreeUdpMulticastBus, can.BusABC],
) -> None:
    first, second, _ = buses
    delivered: list[int] = []

    def deliver(msg: can.Message) -> None:
        if msg.arbitration_id == 0x181:
            raise RuntimeError("a receiver's bug")
        delivered.append(msg.arbitration_id)

    reader = BusReader(first, deliver, lambda exc: pytest.fail(f"receive failed: {exc}"))
    second.send(_frame(0x181))
    second.send(_frame(0x182))
    time.sleep(0.2)
    assert reader.drain() == 2
    assert delivered == [0x182]


def test_bus_reader_refuses_a_bus_without_a_file_descriptor() -> None:
    bus = can.Bus(interface="virtual", channel=f"reader-{random.random()}")
    try:
        with pytest.raises(ValueError, match="no file descriptor"):
            BusReader(bus, lambda msg: None, lambda exc: None)
    finally:
        bus.shutdown()


@pytest.mark.parametrize(
    ("now_s", "last_sync_s", "period_s", "spin_s", "expected_s"),
    [
        (10.0, None, 0.002, 0.0005, IDLE_TIMEOUT_S),  # no SYNC seen yet: wait for one
        (10.0, 9.999, None, 0.0005, IDLE_TIMEOUT_S),  # no period known
        (10.0, 9.999, 0.002, 0.0, IDLE_TIMEOUT_S),  # no spin asked for: always block
        (10.0, 10.0, 0.002, 0.0005, 0.0015),  # block until the window opens
        (10.0016, 10.0, 0.002, 0.0005, 0.0),  # inside the window: poll
        (10.0035, 10.0, 0.002, 0.0005, 0.0),  # overdue by less than a period: poll on
        (10.0041, 10.0, 0.002, 0.0005, IDLE_TIMEOUT_S),  # the controller stopped: block
        (10.0, 10.0, 0.002, 0.002, 0.0),  # a window of a whole period: poll always
    ],
)
def test_the_sync_window(
    now_s: float, last_sync_s: float | None, period_s: float | None, spin_s: float,
    expected_s: float,
) -> None:  # fmt: skip
    assert receive_timeout_s(now_s, last_sync_s, period_s, spin_s) == pytest.approx(expected_s)


def test_a_tpdo_that_arrived_before_the_newest_sync_answers_the_one_before() -> None:
    robot = CanopenRobot(DEVICE, time.monotonic)
    slot = _Slot()
    receive = robot._receiver(slot)
    robot._exchange()  # no bus: the SYNC goes nowhere, its time is noted all the same
    first_sync_s = robot._sync_s
    robot._exchange()
    receive(0x181, bytearray(6), robot._sync_wall_s - 0.0005)  # handed on after the 2nd SYNC
    assert (slot.sync_index, slot.sync_s) == (1, first_sync_s)
    receive(0x181, bytearray(6), robot._sync_wall_s + 0.0001)
    assert (slot.sync_index, slot.sync_s) == (2, robot._sync_s)
    receive(0x181, bytearray(6), 0.0)  # a bus that stamps nothing: the newest SYNC
    assert slot.sync_index == 2


def test_the_driver_and_the_drive_simulator_over_udp_multicast() -> None:
    """The path of the end-to-end test in one process: the driver's own echo-free bus and
    BusReader, the simulator's SyncReceiver on another member of the group."""
    group, port = _group()
    sim_bus = EchoFreeUdpMulticastBus(group, port=port, fd=False)
    sim_network = canopen.Network(sim_bus)
    simulator = DriveSimulator(DEVICE, sim_network, task="none")
    receiver = SyncReceiver(sim_bus, sim_network, lambda: simulator.sync_period_s)
    receiver.start()
    simulator.start()
    assert DEVICE.canopen is not None
    bus = dataclasses.replace(DEVICE.canopen, interface="udp_multicast", channel=group,
                              bus_options={"port": port, "fd": False})  # fmt: skip
    device = dataclasses.replace(DEVICE, canopen=bus)
    robot = CanopenRobot(device, time.monotonic, period_s=0.002)

    async def run() -> None:
        await robot.connect()
        await robot.enable()
        states = []
        for _ in range(50):
            states.append(await robot.read())
            await robot.command((0.0, 0.0, 0.0))
            await asyncio.sleep(0.002)
        await robot.close()
        assert robot._reader is None  # stopped and let go with the bus
        assert states[-1].lengths_mm == pytest.approx(simulator.robot.true_lengths_mm, abs=0.1)

    try:
        asyncio.run(run())
        assert receiver.frames > 50 and simulator.syncs > 50
    finally:
        receiver.stop()
        simulator.stop()
        sim_network.disconnect()
