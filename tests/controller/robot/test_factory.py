from __future__ import annotations

import dataclasses
import sys

import pytest

from controller.device import DeviceConfig, DeviceError, load_default_device
from controller.robot.factory import make_robot, sim_config_from_options
from controller.robot.patient import VirtualPatient
from controller.robot.sim import SimConfig, SimRobot

SIM_DEVICE = load_default_device()


def with_driver(driver: str, **options: str | int | float | bool) -> DeviceConfig:
    return dataclasses.replace(SIM_DEVICE, driver=driver, driver_options=options)  # type: ignore[arg-type]


def clock() -> float:
    return 12.5


def test_sim_device_gives_a_sim_robot_with_its_patient_seed_and_config() -> None:
    patient = VirtualPatient(seed=3)
    config = SimConfig(force_noise_n=0.0, force_offset_n=2.0)
    robot = make_robot(SIM_DEVICE, clock, patient=patient, seed=5, sim_config=config)
    assert isinstance(robot, SimRobot)
    assert robot.patient is patient
    assert robot.config is config
    assert robot.device is SIM_DEVICE
    assert robot.time_s == pytest.approx(12.5)


async def test_sim_seed_reaches_the_sensor_noise() -> None:
    readings = []
    for seed in (1, 1, 2):
        robot = make_robot(SIM_DEVICE, clock, seed=seed)
        readings.append((await robot.read()).mcf_n)
    assert readings[0] == readings[1] != readings[2]


def test_sim_options_of_the_device_file_set_the_sim_config() -> None:
    device = with_driver("sim", force_noise_n=0.8, substep_s=0.001, patient_period_s=0.002)
    robot = make_robot(device, clock)
    assert isinstance(robot, SimRobot)
    assert robot.config == SimConfig(force_noise_n=0.8, substep_s=0.001, patient_period_s=0.002)
    assert sim_config_from_options(SIM_DEVICE) == SimConfig()


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"force_noise": 0.8}, "unknown simulator option.*force_noise"),
        ({"home_mm": 1.0}, "unknown simulator option.*home_mm"),
        ({"force_noise_n": "loud"}, "force_noise_n must be a number"),
        ({"substep_s": -1.0}, "substep_s must be > 0"),
    ],
)
def test_bad_sim_options_name_the_option(options: dict[str, str | float], message: str) -> None:
    with pytest.raises(DeviceError, match=message):
        make_robot(with_driver("sim", **options), clock)


def test_modbus_device_builds_the_modbus_driver_from_its_options() -> None:
    pytest.importorskip("pymodbus")
    from controller.robot.modbus import ModbusRobot

    robot = make_robot(with_driver("modbus", host="127.0.0.1", port=1502), clock)
    assert isinstance(robot, ModbusRobot)
    assert robot.host == "127.0.0.1"
    assert robot.port == 1502


def test_modbus_driver_missing_is_a_clear_device_error(monkeypatch: pytest.MonkeyPatch) -> None:
    # A None entry makes the import fail as if the module were not installed.
    monkeypatch.setitem(sys.modules, "controller.robot.modbus", None)
    with pytest.raises(DeviceError, match="modbus driver is not available"):
        make_robot(with_driver("modbus", host="127.0.0.1"), clock)


def test_simulator_arguments_for_a_real_robot_are_refused() -> None:
    device = with_driver("modbus", host="127.0.0.1")
    with pytest.raises(DeviceError, match="virtual patient"):
        make_robot(device, clock, patient=VirtualPatient())
    with pytest.raises(DeviceError, match="needs driver 'sim'"):
        make_robot(device, clock, sim_config=SimConfig())
