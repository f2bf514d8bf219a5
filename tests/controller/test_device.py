"""The device file: loading, validation with named keys, and that the shipped hard limits are
consistent with the kinematics of the reference trajectories they must let run."""

from __future__ import annotations

import dataclasses
import json
import math
import time
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from controller.device import (
    DEFAULT_DEVICE_PATH,
    DEVICES_DIR,
    DeviceConfig,
    DeviceError,
    HardLimits,
    load_default_device,
    load_device,
    parse_device,
)
from controller.kinematics import DEFAULT_GEOMETRY, KinematicsError, Vec3, inverse, inverse_jacobian
from controller.trajectory import DEFAULT_CIRCLE, DEFAULT_LINE

MODBUS_PATH = DEVICES_DIR / "helrr-modbus.toml"


def sim_data() -> dict[str, Any]:
    with DEFAULT_DEVICE_PATH.open("rb") as stream:
        return tomllib.load(stream)


def test_default_device_loads_with_the_design_geometry() -> None:
    device = load_default_device()
    assert device.geometry == DEFAULT_GEOMETRY
    assert device.driver == "sim"
    assert device.version
    assert dict(device.driver_options) == {}


def test_modbus_device_differs_only_in_driver_and_identity() -> None:
    sim = load_default_device()
    modbus = load_device(MODBUS_PATH)
    assert modbus.driver == "modbus"
    assert modbus.geometry == sim.geometry
    assert modbus.limits == sim.limits
    assert modbus.version == sim.version
    assert set(modbus.driver_options) == {"host", "port", "unit_id", "timeout_s", "watchdog_ms"}
    assert isinstance(modbus.driver_options["port"], int)


def test_modbus_driver_accepts_the_shipped_options() -> None:
    from controller.robot.modbus import ModbusRobot

    robot = ModbusRobot.from_device(load_device(MODBUS_PATH), now=time.monotonic)
    assert robot.endpoint == "192.168.10.20:502 unit 1"
    assert robot.timeout_s == 0.003


def test_every_value_line_of_the_device_files_carries_a_unit_comment() -> None:
    for path in (DEFAULT_DEVICE_PATH, MODBUS_PATH):
        for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            stripped = line.strip()
            if not stripped or stripped.startswith(("#", "[")):
                continue
            assert "#" in stripped, f"{path.name}:{number} has no comment: {line!r}"
            comment = stripped.split("#", 1)[1]
            assert "(" in comment and comment.rstrip().endswith(")"), (
                f"{path.name}:{number} states no unit: {line!r}"
            )


def test_device_is_frozen() -> None:
    device = load_default_device()
    with pytest.raises(dataclasses.FrozenInstanceError):
        device.name = "other"  # type: ignore[misc]
    with pytest.raises(TypeError):
        device.driver_options["host"] = "x"  # type: ignore[index]


def test_to_dict_is_json_and_parses_back() -> None:
    device = load_device(MODBUS_PATH)
    data = json.loads(json.dumps(device.to_dict()))
    assert parse_device(data) == device


def test_driver_options_are_copied_so_the_source_cannot_change_them() -> None:
    options: dict[str, Any] = {"host": "a"}
    device = dataclasses.replace(load_default_device(), driver_options=options)
    options["host"] = "b"
    assert device.driver_options["host"] == "a"


# --- errors name the file and the key ------------------------------------------------------


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "robot.toml"
    path.write_text(text, encoding="utf-8")
    return path


def dump(data: dict[str, Any]) -> str:
    """A minimal TOML writer for the flat two-level documents of a device file."""
    lines: list[str] = []
    tables = {key: value for key, value in data.items() if isinstance(value, dict)}
    for key, value in data.items():
        if not isinstance(value, dict):
            lines.append(f"{key} = {json.dumps(value)}")
    for name, table in tables.items():
        lines.append(f"[{name}]")
        for key, value in table.items():
            if isinstance(value, dict):
                lines.append(f"{key} = {{ a = 1 }}")
            else:
                lines.append(f"{key} = {json.dumps(value)}")
    return "\n".join(lines) + "\n"


def test_dump_round_trips_the_shipped_file(tmp_path: Path) -> None:
    assert load_device(write(tmp_path, dump(sim_data()))) == load_default_device()


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(DeviceError, match="does not exist"):
        load_device(tmp_path / "absent.toml")


def test_invalid_toml(tmp_path: Path) -> None:
    with pytest.raises(DeviceError, match="not valid TOML"):
        load_device(write(tmp_path, "name = \n"))


@pytest.mark.parametrize("section", ["geometry", "limits"])
def test_missing_key_is_named(tmp_path: Path, section: str) -> None:
    data = sim_data()
    key = next(iter(data[section]))
    del data[section][key]
    with pytest.raises(DeviceError, match=rf"robot\.toml: missing key {section}\.{key}"):
        load_device(write(tmp_path, dump(data)))


@pytest.mark.parametrize("key", ["name", "version", "driver"])
def test_missing_top_level_key_is_named(tmp_path: Path, key: str) -> None:
    data = sim_data()
    del data[key]
    with pytest.raises(DeviceError, match=f"missing key {key}"):
        load_device(write(tmp_path, dump(data)))


def test_missing_table_is_named(tmp_path: Path) -> None:
    data = sim_data()
    del data["limits"]
    with pytest.raises(DeviceError, match=r"missing table \[limits\]"):
        load_device(write(tmp_path, dump(data)))


def test_unknown_keys_are_refused(tmp_path: Path) -> None:
    data = sim_data()
    data["limits"]["max_mcf_newton"] = 100.0
    with pytest.raises(DeviceError, match=r"unknown key limits\.max_mcf_newton"):
        load_device(write(tmp_path, dump(data)))
    data = sim_data()
    data["colour"] = "red"
    with pytest.raises(DeviceError, match="unknown key colour"):
        load_device(write(tmp_path, dump(data)))


def test_wrong_schema_is_refused(tmp_path: Path) -> None:
    data = sim_data()
    data["schema"] = 2
    with pytest.raises(DeviceError, match="schema must be 1"):
        load_device(write(tmp_path, dump(data)))


def test_non_number_is_named(tmp_path: Path) -> None:
    data = sim_data()
    data["geometry"]["l1_mm"] = "650"
    with pytest.raises(DeviceError, match=r"geometry\.l1_mm must be a number"):
        load_device(write(tmp_path, dump(data)))
    data = sim_data()
    data["limits"]["max_mcf_n"] = True
    with pytest.raises(DeviceError, match=r"limits\.max_mcf_n must be a number"):
        load_device(write(tmp_path, dump(data)))


def test_integers_are_accepted_as_millimetres(tmp_path: Path) -> None:
    data = sim_data()
    data["geometry"]["l1_mm"] = 650
    device = load_device(write(tmp_path, dump(data)))
    assert device.geometry.l1_mm == 650.0
    assert isinstance(device.geometry.l1_mm, float)


def test_invalid_geometry_is_a_device_error_naming_the_field(tmp_path: Path) -> None:
    data = sim_data()
    data["geometry"]["stroke_max_mm"] = 300.0
    with pytest.raises(DeviceError, match=r"robot\.toml: geometry stroke_min_mm") as info:
        load_device(write(tmp_path, dump(data)))
    assert isinstance(info.value.__cause__, KinematicsError)


@pytest.mark.parametrize(
    "field",
    [
        "max_actuator_speed_mm_s",
        "max_actuator_accel_mm_s2",
        "max_pedal_speed_mm_s",
        "max_mcf_n",
        "max_position_error_mm",
    ],
)
def test_limits_must_be_positive(tmp_path: Path, field: str) -> None:
    data = sim_data()
    data["limits"][field] = 0.0
    with pytest.raises(DeviceError, match=f"limits {field} must be > 0"):
        load_device(write(tmp_path, dump(data)))


def test_limits_reject_non_finite_and_negative_margin() -> None:
    limits = load_default_device().limits
    with pytest.raises(DeviceError, match="max_mcf_n must be finite"):
        dataclasses.replace(limits, max_mcf_n=math.inf)
    with pytest.raises(DeviceError, match="stroke_margin_mm must be ≥ 0"):
        dataclasses.replace(limits, stroke_margin_mm=-1.0)
    dataclasses.replace(limits, stroke_margin_mm=0.0)


def test_stroke_margin_must_leave_a_usable_stroke(tmp_path: Path) -> None:
    data = sim_data()
    data["limits"]["stroke_margin_mm"] = 105.0
    with pytest.raises(DeviceError, match="stroke_margin_mm"):
        load_device(write(tmp_path, dump(data)))


def test_unknown_driver(tmp_path: Path) -> None:
    data = sim_data()
    data["driver"] = "ethercat"
    with pytest.raises(
        DeviceError, match="driver must be one of sim, modbus, canopen, got 'ethercat'"
    ):
        load_device(write(tmp_path, dump(data)))
    data["driver"] = "canopen"  # a known driver without its [canopen] section
    with pytest.raises(DeviceError, match=r"a \[canopen\] section is required"):
        load_device(write(tmp_path, dump(data)))


def test_nested_driver_option_is_refused(tmp_path: Path) -> None:
    data = sim_data()
    data["driver_options"] = {"registers": {"a": 1}}
    with pytest.raises(DeviceError, match=r"driver_options\.registers"):
        load_device(write(tmp_path, dump(data)))


def test_empty_name_is_refused(tmp_path: Path) -> None:
    data = sim_data()
    data["name"] = "  "
    with pytest.raises(DeviceError, match="name must not be empty"):
        load_device(write(tmp_path, dump(data)))


def test_device_error_is_a_value_error() -> None:
    assert issubclass(DeviceError, ValueError)
    assert {field.name for field in dataclasses.fields(HardLimits)} >= {
        "max_actuator_speed_mm_s",
        "max_actuator_accel_mm_s2",
        "max_pedal_speed_mm_s",
        "max_mcf_n",
        "max_position_error_mm",
        "stroke_margin_mm",
    }
    assert {field.name for field in dataclasses.fields(DeviceConfig)} == {
        "name",
        "version",
        "geometry",
        "limits",
        "driver",
        "driver_options",
        "enforce_deadlines",
        "seat",
        "canopen",
        "commissioning",
    }


def test_the_seat_is_optional_and_checked(tmp_path: Path) -> None:
    device = load_default_device()
    assert device.seat is not None and device.to_dict()["seat"] == {
        "hip_y_mm": device.seat.hip_y_mm,
        "surface_z_mm": device.seat.surface_z_mm,
    }
    data = sim_data()
    del data["seat"]
    bare = load_device(write(tmp_path, dump(data)))
    assert bare.seat is None and "seat" not in bare.to_dict()
    data = sim_data()
    data["seat"] = {"hip_y_mm": -1000.0}
    with pytest.raises(DeviceError, match=r"missing key seat\.surface_z_mm"):
        load_device(write(tmp_path, dump(data)))
    data["seat"] = {"hip_y_mm": -1000.0, "surface_z_mm": 800.0, "height": 1.0}
    with pytest.raises(DeviceError, match=r"unknown key seat\.height"):
        load_device(write(tmp_path, dump(data)))


# --- the shipped limits let the paper's experiments run -----------------------------------


def band_points() -> list[Vec3]:
    """Points within 100 mm of both trajectories (sagittal plane) that are inside the stroke."""
    points: list[Vec3] = []
    theta = math.radians(10.0)
    _, cy, cz = DEFAULT_CIRCLE.center
    for offset in np.linspace(-100.0, 100.0, 9):
        for k in range(72):
            angle = 2.0 * math.pi * k / 72
            radius = DEFAULT_CIRCLE.radius_mm + float(offset)
            points.append((0.0, cy + radius * math.cos(angle), cz + radius * math.sin(angle)))
        for k in range(26):
            _, y, z = DEFAULT_LINE.point_at(k / 25)
            points.append(
                (0.0, y + float(offset) * math.sin(theta), z - float(offset) * math.cos(theta))
            )
    inside: list[Vec3] = []
    for point in points:
        try:
            inverse(point, DEFAULT_GEOMETRY)
        except KinematicsError:
            continue
        inside.append(point)
    return inside


def test_actuator_speed_cap_covers_the_pedal_speed_cap_near_the_paths() -> None:
    limits = load_default_device().limits
    points = band_points()
    assert len(points) > 700
    sigma_max = max(
        float(np.linalg.svd(inverse_jacobian(p, DEFAULT_GEOMETRY), compute_uv=False)[0])
        for p in points
    )
    assert sigma_max * limits.max_pedal_speed_mm_s <= limits.max_actuator_speed_mm_s


def test_pedal_speed_cap_admits_the_paper_convergence() -> None:
    limits = load_default_device().limits
    # k_n = 1.0 /s on the largest start error (93.57 mm), plus the 83.8 mm/s average tangential
    # speed of 8 cycles/min on the 100 mm circle, at right angles.
    normal = 1.0 * abs(DEFAULT_LINE.signed_error((0.0, -725.0, 400.0)))
    tangential = 8.0 / 60.0 * DEFAULT_CIRCLE.length_mm
    assert math.hypot(normal, tangential) <= limits.max_pedal_speed_mm_s


def test_position_error_bound_admits_all_paper_starts() -> None:
    limits = load_default_device().limits
    errors = [
        DEFAULT_CIRCLE.signed_error((0.0, -670.0, 620.0)),
        DEFAULT_CIRCLE.signed_error((0.0, -670.0, 520.0)),
        DEFAULT_LINE.signed_error((0.0, -725.0, 400.0)),
        DEFAULT_LINE.signed_error((0.0, -720.0, 215.0)),
    ]
    assert max(abs(e) for e in errors) < limits.max_position_error_mm


def test_braking_fits_between_the_paths_and_the_stroke_margin() -> None:
    device = load_default_device()
    limits = device.limits
    geometry = device.geometry
    lengths = np.array(
        [inverse(p, geometry) for p in DEFAULT_CIRCLE.sample(360) + DEFAULT_LINE.sample(126)]
    )
    clearance = min(lengths.min() - geometry.stroke_min_mm, geometry.stroke_max_mm - lengths.max())
    braking = limits.max_actuator_speed_mm_s**2 / (2.0 * limits.max_actuator_accel_mm_s2)
    assert limits.stroke_margin_mm + braking <= clearance


def test_force_cap_is_below_sensor_saturation() -> None:
    assert load_default_device().limits.max_mcf_n < 300.0


def test_a_canopen_robots_device_report_needs_no_canopen_section() -> None:
    # What the backend rebuilds from the link's hello: geometry and limits, no driver sections.
    report = load_device(DEVICES_DIR / "helrr-canopen.toml").to_dict()
    assert report["driver"] == "canopen" and "canopen" not in report
    device = parse_device(report, source="hello.device", report=True)
    assert device.driver == "canopen" and device.canopen is None
    with pytest.raises(DeviceError, match=r"hello.device: a \[canopen\] section is required"):
        parse_device(report, source="hello.device")
