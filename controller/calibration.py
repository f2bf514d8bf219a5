"""The calibration file: what commissioning measured, and what the controller applies.

``helrr robot commission --device FILE`` writes it beside the device file, as
``<stem>.calibration.toml`` (``helrr-modbus.toml`` → ``helrr-modbus.calibration.toml``), with
its report ``<stem>.commissioning.txt``. ``helrr controller`` loads it for a hardware driver
(``modbus``, ``canopen``) and refuses to start without one unless told ``--uncalibrated``; the
simulator needs none. Format (TOML, every quantity with its unit)::

    schema = 1
    device_name = "HE-LRR"            # the device file's name, version and driver it was made
    device_version = "2024.1"         # for: a device file whose version was bumped (any change
    driver = "modbus"                 # to it) needs a new commissioning
    commissioned_utc = "2026-12-20T00:40:00Z"
    report = "helrr-modbus.commissioning.txt"

    [[actuators]]                     # actuators 1, 2, 3 in the order of DESIGN.md §5
    sign = 1                          # confirmed: the encoder counts up as the actuator extends
    counts_per_mm = 1000.0            # confirmed encoder scale (the device file's, counts/mm)
    measured_ratio = 0.998            # travel the encoder reported / travel commanded
    home_offset_mm = 0.0              # added to every length the driver reports (mm)

    [force]
    offset_n = -0.42                  # sensor reading at rest, subtracted from every reading (N)
    noise_n = 0.21                    # standard deviation of the reading at rest (N)
    noise_limit_n = 2.0               # the largest noise commissioning accepted (N)

What the controller applies (``controller.robot.calibrated.CalibratedRobot``): the home offsets
(lengths) and the force offset (tare). Sign and counts per mm are not applied twice: the driver
scales with the device file's values, and the calibration records those values as confirmed by
the direction and scale check; a device file whose sign or scale differ from the confirmed ones
is refused (:func:`check_against`), as is one of another name, version or driver.
"""

from __future__ import annotations

import math
import os
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

from controller.device import DeviceConfig

SCHEMA: Final = 1
HARDWARE_DRIVERS: Final = frozenset({"modbus", "canopen"})
"""Drivers that need a calibration file to run (the simulator needs none)."""
MAX_HOME_OFFSET_MM: Final = 50.0
MAX_FORCE_OFFSET_N: Final = 100.0


class CalibrationError(ValueError):
    """A calibration file that is missing, malformed, or made for another device file."""


@dataclass(frozen=True, slots=True)
class ActuatorCalibration:
    """One actuator: confirmed ``sign`` (±1) and ``counts_per_mm``, the ``measured_ratio`` of
    reported to commanded travel, and ``home_offset_mm`` added to its length (mm)."""

    sign: int
    counts_per_mm: float
    measured_ratio: float
    home_offset_mm: float


@dataclass(frozen=True, slots=True)
class ForceCalibration:
    """The force sensor's tare: ``offset_n`` subtracted from readings, ``noise_n`` measured at
    rest against ``noise_limit_n`` (N)."""

    offset_n: float
    noise_n: float
    noise_limit_n: float


@dataclass(frozen=True, slots=True)
class Calibration:
    """A calibration file's content (module docstring)."""

    device_name: str
    device_version: str
    driver: str
    commissioned_utc: str
    report: str
    actuators: tuple[ActuatorCalibration, ActuatorCalibration, ActuatorCalibration]
    force: ForceCalibration


def calibration_path(device_path: Path) -> Path:
    """Where the calibration of the device file ``device_path`` lives (beside it)."""
    return device_path.with_name(f"{device_path.stem}.calibration.toml")


def report_path(device_path: Path) -> Path:
    """Where the commissioning report of ``device_path`` lives (beside it)."""
    return device_path.with_name(f"{device_path.stem}.commissioning.txt")


def _number(table: dict[str, Any], key: str, where: str) -> float:
    value = table.get(key)
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise CalibrationError(f"{where}.{key} must be a finite number, got {value!r}")
    return float(value)


def _text(table: dict[str, Any], key: str) -> str:
    value = table.get(key)
    if not isinstance(value, str) or not value:
        raise CalibrationError(f"{key} must be non-empty text, got {value!r}")
    return value


def parse_calibration(data: dict[str, Any]) -> Calibration:
    """Validate a parsed calibration file; CalibrationError names the bad field."""
    if data.get("schema") != SCHEMA:
        raise CalibrationError(f"schema must be {SCHEMA}, got {data.get('schema')!r}")
    rows = data.get("actuators")
    if not isinstance(rows, list) or len(rows) != 3:
        raise CalibrationError("actuators must list exactly 3 actuators")
    actuators: list[ActuatorCalibration] = []
    for number, row in enumerate(rows, start=1):
        where = f"actuators[{number}]"
        if not isinstance(row, dict):
            raise CalibrationError(f"{where} must be a table")
        sign = row.get("sign")
        if sign not in (1, -1) or isinstance(sign, bool):
            raise CalibrationError(f"{where}.sign must be 1 or -1, got {sign!r}")
        counts = _number(row, "counts_per_mm", where)
        if counts <= 0.0:
            raise CalibrationError(f"{where}.counts_per_mm must be > 0, got {counts}")
        ratio = _number(row, "measured_ratio", where)
        offset = _number(row, "home_offset_mm", where)
        if abs(offset) > MAX_HOME_OFFSET_MM:
            raise CalibrationError(
                f"{where}.home_offset_mm {offset} is beyond ±{MAX_HOME_OFFSET_MM} mm"
            )
        actuators.append(ActuatorCalibration(int(sign), counts, ratio, offset))
    force = data.get("force")
    if not isinstance(force, dict):
        raise CalibrationError("force must be a table")
    offset_n = _number(force, "offset_n", "force")
    if abs(offset_n) > MAX_FORCE_OFFSET_N:
        raise CalibrationError(f"force.offset_n {offset_n} is beyond ±{MAX_FORCE_OFFSET_N} N")
    noise_n = _number(force, "noise_n", "force")
    noise_limit_n = _number(force, "noise_limit_n", "force")
    if not 0.0 <= noise_n <= noise_limit_n:
        raise CalibrationError(
            f"force.noise_n {noise_n} is not within 0..noise_limit_n ({noise_limit_n})"
        )
    return Calibration(
        device_name=_text(data, "device_name"),
        device_version=_text(data, "device_version"),
        driver=_text(data, "driver"),
        commissioned_utc=_text(data, "commissioned_utc"),
        report=_text(data, "report"),
        actuators=(actuators[0], actuators[1], actuators[2]),
        force=ForceCalibration(offset_n, noise_n, noise_limit_n),
    )


def format_calibration(calibration: Calibration) -> str:
    """The TOML text of ``calibration`` (what :func:`parse_calibration` reads back)."""
    lines = [
        "# HE-LRR calibration, written by `helrr robot commission`; read by `helrr controller`.",
        "# Do not edit: commission the robot again (docs/commissioning.md).",
        f"schema = {SCHEMA}",
        f"device_name = {_quote(calibration.device_name)}",
        f"device_version = {_quote(calibration.device_version)}",
        f"driver = {_quote(calibration.driver)}",
        f"commissioned_utc = {_quote(calibration.commissioned_utc)}",
        f"report = {_quote(calibration.report)}",
    ]
    for number, actuator in enumerate(calibration.actuators, start=1):
        lines += [
            "",
            f"[[actuators]]  # actuator {number}",
            f"sign = {actuator.sign}",
            f"counts_per_mm = {actuator.counts_per_mm!r}",
            f"measured_ratio = {actuator.measured_ratio!r}",
            f"home_offset_mm = {actuator.home_offset_mm!r}",
        ]
    force = calibration.force
    lines += [
        "",
        "[force]",
        f"offset_n = {force.offset_n!r}",
        f"noise_n = {force.noise_n!r}",
        f"noise_limit_n = {force.noise_limit_n!r}",
        "",
    ]
    return "\n".join(lines)


def _quote(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def read_calibration(path: Path) -> Calibration:
    """Read and validate a calibration file; CalibrationError names the file and the field."""
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise CalibrationError(f"cannot read {path}: {exc.strerror}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise CalibrationError(f"{path}: not valid TOML: {exc}") from exc
    try:
        return parse_calibration(data)
    except CalibrationError as exc:
        raise CalibrationError(f"{path}: {exc}") from exc


def write_calibration(path: Path, calibration: Calibration) -> None:
    """Write ``calibration`` atomically (a temporary file renamed over the old one, fsynced)."""
    text = format_calibration(calibration)
    parse_calibration(tomllib.loads(text))  # never write what could not be read back
    write_text_atomically(path, text)


def write_text_atomically(path: Path, text: str) -> None:
    """Replace ``path`` with ``text`` so that a crash leaves the old or the new file whole."""
    temporary = path.with_name(f".{path.name}.tmp")
    with temporary.open("w", encoding="utf-8") as handle:
        handle.write(text)
        handle.flush()
        os.fsync(handle.fileno())
    temporary.replace(path)


def expected_scaling(device: DeviceConfig) -> tuple[tuple[int, float], ...]:
    """The (sign, counts per mm) of each actuator the device file makes the driver use: the
    ``[canopen]`` drives' own for CANopen, the register map's fixed 0.001 mm for Modbus."""
    from controller.robot.registers import POSITION_COUNTS_PER_MM  # noqa: PLC0415

    if device.canopen is not None:
        return tuple((drive.sign, drive.counts_per_mm) for drive in device.canopen.drives)
    return tuple((1, float(POSITION_COUNTS_PER_MM)) for _ in range(3))


def check_against(calibration: Calibration, device: DeviceConfig, path: Path) -> None:
    """Refuse a calibration made for another device file (name, version, driver) or whose
    confirmed sign and scale are not the ones the device file makes the driver use."""
    for field, made_for, now in (
        ("name", calibration.device_name, device.name),
        ("version", calibration.device_version, device.version),
        ("driver", calibration.driver, device.driver),
    ):
        if made_for != now:
            raise CalibrationError(
                f"{path} was made for device {field} {made_for!r}, the device file says "
                f"{now!r}: commission the robot again (helrr robot commission)"
            )
    confirmed = tuple((a.sign, a.counts_per_mm) for a in calibration.actuators)
    if confirmed != expected_scaling(device):
        raise CalibrationError(
            f"{path} confirmed sign and counts/mm {confirmed}, the device file now gives "
            f"{expected_scaling(device)}: commission the robot again"
        )


def load_for_controller(
    device: DeviceConfig, device_path: Path, *, uncalibrated: bool = False
) -> Calibration | None:
    """The calibration ``helrr controller`` applies to ``device``: None for the simulator, and
    for a hardware driver run ``uncalibrated`` (nothing is applied then, not even a calibration
    file that exists). Raises CalibrationError when a hardware driver has no valid calibration
    beside its device file and ``uncalibrated`` is not set."""
    if device.driver not in HARDWARE_DRIVERS or uncalibrated:
        return None
    path = calibration_path(device_path)
    if not path.exists():
        raise CalibrationError(
            f"no calibration for {device_path} ({path.name} beside it): commission the robot "
            "first (helrr robot commission --device FILE), or start with --uncalibrated"
        )
    calibration = read_calibration(path)
    check_against(calibration, device, path)
    return calibration
