"""Commissioning: the pure verdicts, and the whole walk-through on the simulated buses (the
CiA 402 drive simulator on python-can's virtual bus in this process, the Modbus device simulator
as a separate process), down to ``helrr controller`` accepting the calibration it wrote."""

from __future__ import annotations

import math
import re
import uuid
from collections.abc import Iterator
from pathlib import Path

import can
import canopen
import pytest

from controller.calibration import (
    calibration_path,
    load_for_controller,
    read_calibration,
    report_path,
)
from controller.commission.analysis import MIN_TARE_SAMPLES, axis_check, tare
from controller.commission.config import CommissioningConfigError, parse_commissioning
from controller.commission.run import commission
from controller.device import DEVICES_DIR, DeviceError, load_device
from controller.link.runner import ControllerApp, ControllerOptions
from controller.robot.calibrated import CalibratedRobot
from controller.robot.drive_sim import DriveSimulator
from tests.controller.robot.test_modbus import SimProcess

FAST = """
[commissioning]
check_travel_mm = 2.0
check_speed_mm_s = 4.0
tare_s = 0.5
homing_speed_mm_s = 40.0
"""


# --- pure verdicts ---------------------------------------------------------------------------


def test_tare_is_the_mean_and_the_noise_the_standard_deviation() -> None:
    forces = [1.0, 1.2, 0.8, 1.1, 0.9] * 4
    result = tare(forces, noise_limit_n=0.5, max_offset_n=100.0)
    assert result.offset_n == pytest.approx(1.0)
    assert result.noise_n == pytest.approx(0.1451, abs=1e-4)
    assert result.samples == 20


@pytest.mark.parametrize(
    ("forces", "message"),
    [
        ([0.0] * (MIN_TARE_SAMPLES - 1), "force samples at rest"),
        ([0.0, 5.0] * 10, "noise .* above the device's 2 N"),
        ([150.0, 150.5] * 10, "offset 150.2 N at rest is beyond"),
        ([0.0] * 10 + [math.nan], "non-finite"),
    ],
)
def test_tare_refuses_what_a_sensor_at_rest_does_not_do(forces: list[float], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        tare(forces, noise_limit_n=2.0, max_offset_n=100.0)


def test_an_axis_that_follows_its_command_passes() -> None:
    check = axis_check(2, -5.0, (400.0, 420.0, 430.0), (400.01, 415.1, 430.0), tolerance=0.1)
    assert check.sign == 1 and check.ratio == pytest.approx(0.98)
    assert check.crosstalk_mm == pytest.approx(0.01)


@pytest.mark.parametrize(
    ("end", "message"),
    [
        ((400.0, 425.0, 430.0), "the sign in the device file is wrong"),
        ((400.0, 417.5, 430.0), r"×0\.500\): check counts_per_mm"),
        ((401.0, 415.0, 430.0), "actuator 1 moved 1.00 mm: are the drives' node ids"),
        ((400.0, math.nan, 430.0), "no usable travel"),
    ],
)
def test_an_axis_check_names_what_is_wrong(end: tuple[float, float, float], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        axis_check(2, -5.0, (400.0, 420.0, 430.0), end, tolerance=0.1)


def test_the_commissioning_section_is_validated(tmp_path: Path) -> None:
    assert parse_commissioning({"homing_method": 18}).homing_method == 18
    with pytest.raises(CommissioningConfigError, match="homing_method must be one of"):
        parse_commissioning({"homing_method": 1})
    with pytest.raises(CommissioningConfigError, match=r"unknown key commissioning\.speed"):
        parse_commissioning({"speed": 1})
    with pytest.raises(CommissioningConfigError, match=r"check_travel_mm must be within \(0, 20\]"):
        parse_commissioning({"check_travel_mm": 50.0})
    path = tmp_path / "robot.toml"
    path.write_text(
        (DEVICES_DIR / "helrr-modbus.toml").read_text(encoding="utf-8")
        + "\n[commissioning]\ntare_s = true\n",
        encoding="utf-8",
    )
    with pytest.raises(DeviceError, match=r"commissioning\.tare_s must be a number"):
        load_device(path)


# --- CANopen: the drive simulator on a virtual bus -------------------------------------------


@pytest.fixture
def canopen_bus(tmp_path: Path) -> Iterator[tuple[Path, str]]:
    """An unhomed drive simulator on a fresh virtual channel, and a device file naming it."""
    channel = f"helrr-commission-{uuid.uuid4().hex}"
    text = (DEVICES_DIR / "helrr-canopen.toml").read_text(encoding="utf-8")
    text = text.replace('interface = "socketcan"', 'interface = "virtual"', 1)
    text = text.replace('channel = "can0"', f'channel = "{channel}"', 1)
    path = tmp_path / "robot.toml"
    path.write_text(text + FAST, encoding="utf-8")
    network = canopen.Network(can.Bus(interface="virtual", channel=channel))
    network.connect()
    sim = DriveSimulator(load_device(DEVICES_DIR / "helrr-canopen.toml"), network, homed=False,
                         seed=7)  # fmt: skip
    sim.start()
    try:
        yield path, channel
    finally:
        sim.stop()
        network.disconnect()


async def test_a_canopen_robot_is_commissioned_on_the_simulated_bus(
    canopen_bus: tuple[Path, str], tmp_path: Path
) -> None:
    path, _ = canopen_bus
    lines: list[str] = []
    questions: list[str] = []

    def confirm(question: str) -> bool:
        questions.append(question)
        return True

    assert await commission(path, out=lines.append, confirm=confirm)
    text = "\n".join(lines)
    for number in range(1, 7):
        assert f"[{number}/6]" in text
    assert "FAILED" not in text
    for node in (1, 2, 3):  # identity of each drive, serial from 0x1018:4
        assert re.search(rf"node {node} \(drive {node}\): vendor 0x00000484, product 0x00000402, "
                         rf"revision 0x00010000, serial 0x4c52000{node}", text)  # fmt: skip
    assert "node 4 (force sensor)" in text
    assert text.count("(expected 365.000 mm, within the stroke)") == 3  # homed to the short end
    assert "mode 9, heartbeat 20 ms, SYNC 10000 µs" in text
    assert len(questions) == 4  # the move, then each actuator's direction seen by the engineer
    assert "the engineer saw each actuator move the right way" in text

    calibration = read_calibration(calibration_path(path))
    device = load_device(path)
    assert load_for_controller(device, path) == calibration
    for actuator in calibration.actuators:
        assert (actuator.sign, actuator.counts_per_mm) == (1, 1000.0)
        assert actuator.measured_ratio == pytest.approx(1.0, abs=0.1)
        assert abs(actuator.home_offset_mm) <= 0.1
    assert abs(calibration.force.offset_n) < 10.0
    assert 0.0 < calibration.force.noise_n <= calibration.force.noise_limit_n
    report = report_path(path).read_text(encoding="utf-8")
    assert "result: PASSED (6 of 6 steps passed)" in report

    app = ControllerApp(ControllerOptions(
        device_path=path, backend_url="http://127.0.0.1:1", token="t" * 32,
        data_dir=tmp_path / "data", view_port=None,
    ))  # fmt: skip
    assert isinstance(app.robot, CalibratedRobot) and app.robot.calibration == calibration


async def test_a_missing_node_stops_commissioning_and_removes_the_old_calibration(
    canopen_bus: tuple[Path, str],
) -> None:
    path, _ = canopen_bus
    stale = calibration_path(path)
    stale.write_text("from an earlier commissioning", encoding="utf-8")
    text = path.read_text(encoding="utf-8").replace("node_id = 3", "node_id = 9", 1)
    path.write_text(text, encoding="utf-8")
    lines: list[str] = []
    assert not await commission(path, out=lines.append, confirm=lambda _q: True)
    assert any("FAILED: node(s) 9 did not answer the bus scan" in line for line in lines)
    assert not any(line.startswith("[2/6]") for line in lines)  # nothing after the failure
    assert not stale.exists()
    report = report_path(path).read_text(encoding="utf-8")
    assert "result: FAILED (0 of 6 steps passed)" in report


async def test_no_actuator_moves_without_the_engineers_yes(canopen_bus: tuple[Path, str]) -> None:
    path, _ = canopen_bus
    lines: list[str] = []
    assert not await commission(path, out=lines.append, confirm=lambda _q: False)
    assert any("FAILED: the engineer did not confirm the move" in line for line in lines)
    assert not calibration_path(path).exists()
    assert "result: FAILED (4 of 6 steps passed)" in report_path(path).read_text(encoding="utf-8")


# --- Modbus: the device simulator in its own process ------------------------------------------


def test_a_modbus_robot_is_commissioned_through_the_cli(tmp_path: Path) -> None:
    from helrr.cli import main

    sim = SimProcess(tmp_path)
    try:
        text = (DEVICES_DIR / "helrr-modbus.toml").read_text(encoding="utf-8")
        text = re.sub(r'(?m)^host = "[^"]*"', 'host = "127.0.0.1"', text)
        text = re.sub(r"(?m)^port = \d+", f"port = {sim.port}", text)
        # Generous for a shared machine (a robot PC keeps 3 ms).
        text = re.sub(r"(?m)^timeout_s = [0-9.]+", "timeout_s = 0.25", text)
        text = re.sub(r"(?m)^watchdog_ms = \d+", "watchdog_ms = 200", text)
        path = tmp_path / "robot.toml"
        path.write_text(text + FAST, encoding="utf-8")
        assert main(["robot", "commission", "--device", str(path), "--yes"]) == 0, sim.log()
    finally:
        sim.stop()
    report = report_path(path).read_text(encoding="utf-8")
    assert "result: PASSED (6 of 6 steps passed)" in report
    assert "register map 1.0, firmware 1 (the device simulator)" in report
    assert "heartbeat watchdog 200 ms written, 200 ms read back" in report
    assert "NOT observed (--yes)" in report
    calibration = read_calibration(calibration_path(path))
    assert calibration.driver == "modbus"
    assert load_for_controller(load_device(path), path) == calibration


def test_the_simulator_needs_no_commissioning() -> None:
    from helrr.cli import main

    assert main(["robot", "commission", "--device", str(DEVICES_DIR / "helrr-sim.toml")]) == 2
