"""The calibration file: its format read back exactly, its refusals, what the controller
applies, and ``helrr controller``'s refusal to drive a hardware robot without one."""

from __future__ import annotations

import dataclasses
import math
import re
import tomllib
from pathlib import Path

import pytest

from controller.calibration import (
    ActuatorCalibration,
    Calibration,
    CalibrationError,
    ForceCalibration,
    calibration_path,
    format_calibration,
    load_for_controller,
    parse_calibration,
    read_calibration,
    report_path,
    write_calibration,
)
from controller.device import DEFAULT_DEVICE_PATH, load_device
from controller.link.runner import ControllerApp, ControllerOptions
from controller.robot.base import RobotFlags, RobotState
from controller.robot.calibrated import CalibratedRobot

MODBUS_PATH = DEFAULT_DEVICE_PATH.with_name("helrr-modbus.toml")
MODBUS = load_device(MODBUS_PATH)


def calibration(**changes: object) -> Calibration:
    base = Calibration(
        device_name=MODBUS.name,
        device_version=MODBUS.version,
        driver="modbus",
        commissioned_utc="2026-12-20T00:40:00Z",
        report="helrr-modbus.commissioning.txt",
        actuators=(
            ActuatorCalibration(1, 1000.0, 0.998, 0.0),
            ActuatorCalibration(1, 1000.0, 1.002, -0.25),
            ActuatorCalibration(1, 1000.0, 1.0, 0.5),
        ),
        force=ForceCalibration(offset_n=-0.42, noise_n=0.2, noise_limit_n=2.0),
    )
    return dataclasses.replace(base, **changes)  # type: ignore[arg-type]


def test_paths_are_beside_the_device_file() -> None:
    assert calibration_path(Path("/etc/helrr/robot.toml")) == Path(
        "/etc/helrr/robot.calibration.toml"
    )
    assert report_path(Path("/etc/helrr/robot.toml")) == Path("/etc/helrr/robot.commissioning.txt")


def test_the_file_reads_back_exactly(tmp_path: Path) -> None:
    path = tmp_path / "robot.calibration.toml"
    write_calibration(path, calibration())
    assert read_calibration(path) == calibration()
    assert not list(tmp_path.glob(".*.tmp"))


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d.update(schema=2), "schema must be 1"),
        (lambda d: d["actuators"].pop(), "exactly 3 actuators"),
        (lambda d: d["actuators"][1].update(sign=0), r"actuators\[2\].sign must be 1 or -1"),
        (lambda d: d["actuators"][0].update(counts_per_mm=-1.0), "counts_per_mm must be > 0"),
        (lambda d: d["actuators"][2].update(home_offset_mm=80.0), "beyond ±50"),
        (lambda d: d["actuators"][2].update(measured_ratio=math.nan), "finite number"),
        (lambda d: d["force"].update(noise_n=3.0), "not within 0..noise_limit_n"),
        (lambda d: d["force"].update(offset_n="0"), "force.offset_n must be a finite number"),
        (lambda d: d.update(driver=""), "driver must be non-empty text"),
    ],
)
def test_a_bad_field_is_named(edit: object, message: str) -> None:
    data = tomllib.loads(format_calibration(calibration()))
    edit(data)  # type: ignore[operator]
    with pytest.raises(CalibrationError, match=message):
        parse_calibration(data)


def test_the_simulator_needs_no_calibration(tmp_path: Path) -> None:
    sim = load_device(DEFAULT_DEVICE_PATH)
    assert load_for_controller(sim, DEFAULT_DEVICE_PATH) is None


def modbus_copy(directory: Path, version: str | None = None) -> Path:
    text = MODBUS_PATH.read_text(encoding="utf-8")
    if version is not None:
        text = text.replace(f'version = "{MODBUS.version}"', f'version = "{version}"', 1)
    path = directory / "robot.toml"
    path.write_text(text, encoding="utf-8")
    return path


def test_a_hardware_driver_is_refused_without_a_calibration(tmp_path: Path) -> None:
    path = modbus_copy(tmp_path)
    with pytest.raises(CalibrationError, match=r"no calibration for .*--uncalibrated"):
        load_for_controller(load_device(path), path)
    assert load_for_controller(load_device(path), path, uncalibrated=True) is None


def test_a_calibration_for_another_version_is_refused(tmp_path: Path) -> None:
    path = modbus_copy(tmp_path, version="2025.1")
    write_calibration(calibration_path(path), calibration())
    made_for = re.escape(MODBUS.version)
    with pytest.raises(CalibrationError, match=rf"device version '{made_for}'.*'2025\.1'"):
        load_for_controller(load_device(path), path)


def test_a_calibration_confirming_another_scale_is_refused(tmp_path: Path) -> None:
    path = modbus_copy(tmp_path)
    flipped = ActuatorCalibration(-1, 1000.0, 1.0, 0.0)
    bad = calibration(actuators=(flipped, flipped, flipped))
    write_calibration(calibration_path(path), bad)
    with pytest.raises(CalibrationError, match="confirmed sign and counts/mm"):
        load_for_controller(load_device(path), path)


class Halting:
    def __init__(self, state: RobotState) -> None:
        self.state = state
        self.halts = 0

    async def read(self) -> RobotState:
        return self.state

    async def command(self, velocities_mm_s: tuple[float, float, float]) -> None:
        pass

    async def enable(self) -> None:
        pass

    async def disable(self) -> None:
        pass

    async def estop(self) -> None:
        pass

    def emergency_halt(self) -> None:
        self.halts += 1


async def test_the_controller_applies_home_offsets_and_the_tare() -> None:
    raw = RobotState((400.0, 410.0, math.nan), (1.0, 2.0, 3.0), 5.0, 1.5, 1.4, RobotFlags.ENABLED)
    inner = Halting(raw)
    robot = CalibratedRobot(inner, calibration())
    state = await robot.read()
    assert state.lengths_mm[:2] == (400.0, 409.75) and math.isnan(state.lengths_mm[2])
    assert state.mcf_n == pytest.approx(5.42)
    assert (state.velocities_mm_s, state.timestamp_s, state.force_timestamp_s, state.flags) == (
        raw.velocities_mm_s, raw.timestamp_s, raw.force_timestamp_s, raw.flags,
    )  # fmt: skip
    robot.emergency_halt()
    assert inner.halts == 1


def options(path: Path, tmp_path: Path, **extra: object) -> ControllerOptions:
    return ControllerOptions(
        device_path=path, backend_url="http://127.0.0.1:1", token="t" * 32,
        data_dir=tmp_path / "data", view_port=None, **extra,  # type: ignore[arg-type]
    )  # fmt: skip


def test_helrr_controller_refuses_an_uncommissioned_robot(tmp_path: Path) -> None:
    path = modbus_copy(tmp_path)
    with pytest.raises(CalibrationError, match="commission the robot first"):
        ControllerApp(options(path, tmp_path))
    app = ControllerApp(options(path, tmp_path, uncalibrated=True))
    assert not isinstance(app.robot, CalibratedRobot)


def test_helrr_controller_applies_the_calibration_beside_the_device_file(tmp_path: Path) -> None:
    path = modbus_copy(tmp_path)
    write_calibration(calibration_path(path), calibration())
    app = ControllerApp(options(path, tmp_path))
    assert isinstance(app.robot, CalibratedRobot)
    assert app.robot.calibration == calibration()
