"""The CiA 402 drive simulator seen over SDO alone, as commissioning uses it: identity,
modes, homing (mode 6) and the home offset, on python-can's virtual bus in this process."""

from __future__ import annotations

import time
import uuid
from collections.abc import Iterator

import can
import canopen
import pytest

from controller.device import DEVICES_DIR, load_device
from controller.robot.canopen_od import sdo_entry
from controller.robot.cia402 import PowerState, Statusword, power_state
from controller.robot.drive_sim import SERIAL_BASE, DriveSimulator


@pytest.fixture
def bus() -> Iterator[tuple[DriveSimulator, canopen.Network]]:
    device = load_device(DEVICES_DIR / "helrr-canopen.toml")
    channel = f"helrr-test-{uuid.uuid4().hex}"
    sim_network = canopen.Network(can.Bus(interface="virtual", channel=channel))
    sim_network.connect()
    sim = DriveSimulator(device, sim_network, homed=False, seed=3)
    sim.start()
    master = canopen.Network(can.Bus(interface="virtual", channel=channel))
    master.connect()
    try:
        yield sim, master
    finally:
        sim.stop()
        sim_network.disconnect()
        master.disconnect()


def _node(master: canopen.Network, node_id: int, eds: str) -> canopen.RemoteNode:
    node = master.add_node(node_id, str(DEVICES_DIR.parent / "robot" / "eds" / eds))
    node.sdo.RESPONSE_TIMEOUT = 1.0
    return node


def _enable(node: canopen.RemoteNode) -> None:
    for word in (0x06, 0x07, 0x0F):
        sdo_entry(node, 0x6040).raw = word
    assert power_state(int(sdo_entry(node, 0x6041).raw)) is PowerState.OPERATION_ENABLED


def test_identity_of_every_node(bus: tuple[DriveSimulator, canopen.Network]) -> None:
    _, master = bus
    for node_id, eds, product in ((1, "helrr-drive.eds", 0x402), (4, "helrr-force.eds", 0x404)):
        node = _node(master, node_id, eds)
        assert sdo_entry(node, 0x1018, 1).raw == 0x484
        assert sdo_entry(node, 0x1018, 2).raw == product
        assert sdo_entry(node, 0x1018, 3).raw == 0x00010000
        assert sdo_entry(node, 0x1018, 4).raw == SERIAL_BASE + node_id
    assert sdo_entry(_node(master, 2, "helrr-drive.eds"), 0x1000).raw == 0x00020192


def test_homing_on_the_negative_stroke_end_sets_the_home_offset(
    bus: tuple[DriveSimulator, canopen.Network],
) -> None:
    sim, master = bus
    node = _node(master, 2, "helrr-drive.eds")
    sdo_entry(node, 0x6060).raw = 6
    assert sdo_entry(node, 0x6061).raw == 6
    sdo_entry(node, 0x6098).raw = 17
    sdo_entry(node, 0x6099, 1).raw = 100_000  # 100 mm/s toward the short end
    sdo_entry(node, 0x607C).raw = 1_500
    _enable(node)
    start_mm = sim.robot.true_lengths_mm[1]
    sdo_entry(node, 0x6040).raw = 0x1F  # bit 4 rises: start homing
    deadline = time.monotonic() + 10.0
    while not int(sdo_entry(node, 0x6041).raw) & Statusword.HOMING_ATTAINED:
        assert time.monotonic() < deadline, "homing did not finish"
        time.sleep(0.02)
    status = int(sdo_entry(node, 0x6041).raw)
    assert status & Statusword.TARGET_REACHED and not status & Statusword.HOMING_ERROR
    home_mm = sim.robot.true_lengths_mm[1]
    assert home_mm < start_mm - 50.0  # it travelled to the stop
    assert home_mm == pytest.approx(sim.device.geometry.stroke_min_mm, abs=1.0)
    position = int(sdo_entry(node, 0x6064).raw)
    assert position == pytest.approx(1_500, abs=20)  # the home offset, at home
    # The others held still while drive 2 homed.
    assert sim.robot.true_velocities_mm_s[0] == 0.0


def test_an_unsupported_homing_method_is_a_homing_error(
    bus: tuple[DriveSimulator, canopen.Network],
) -> None:
    _, master = bus
    node = _node(master, 1, "helrr-drive.eds")
    sdo_entry(node, 0x6060).raw = 6
    sdo_entry(node, 0x6098).raw = 1
    _enable(node)
    sdo_entry(node, 0x6040).raw = 0x1F
    assert int(sdo_entry(node, 0x6041).raw) & Statusword.HOMING_ERROR


def test_homing_at_the_current_position(bus: tuple[DriveSimulator, canopen.Network]) -> None:
    _, master = bus
    node = _node(master, 3, "helrr-drive.eds")
    before = int(sdo_entry(node, 0x6064).raw)
    sdo_entry(node, 0x6060).raw = 6
    sdo_entry(node, 0x6098).raw = 37
    sdo_entry(node, 0x607C).raw = -250
    _enable(node)
    sdo_entry(node, 0x6040).raw = 0x1F
    assert int(sdo_entry(node, 0x6041).raw) & Statusword.HOMING_ATTAINED
    assert int(sdo_entry(node, 0x6064).raw) == pytest.approx(-250, abs=20)
    assert before != pytest.approx(-250, abs=20)  # the unhomed encoder read something else
