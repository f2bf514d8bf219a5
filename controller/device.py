"""The robot device file: geometry, actuator stroke window, hard limits and driver choice.

A device file is a frozen, versioned TOML document (``controller/devices/*.toml``) describing one
physical robot (or the simulator). It is read once at start-up into a ``DeviceConfig``; session
values are validated against its ``HardLimits`` by the backend and again by the controller.

File layout (every key is required; unknown keys are rejected so that a misspelt limit cannot be
silently ignored)::

    schema = 1                 # device-file format
    name = "..."               # robot name
    version = "..."            # revision of this robot's configuration
    driver = "sim" | "modbus" | "canopen"
    enforce_deadlines = true   # optional: a missed-deadline streak faults (default: modbus
                               # robots fault, the simulator records a timing warning)

    [geometry]                 # controller.kinematics.Geometry fields, mm
    [limits]                   # HardLimits fields
    [driver_options]           # driver-specific scalars (may be empty)
    [seat]                     # optional: the patient's seat (Seat fields, mm), from which
                               # controller.leg places a seated patient's hip by default
    [canopen]                  # driver = "canopen" only: bus, nodes, EDS files, scaling
                               # (controller.robot.canopen_config)
"""

from __future__ import annotations

import logging
import math
import tomllib
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from types import MappingProxyType
from typing import Final, Literal, get_args

from controller.commission.config import (
    DEFAULT_COMMISSIONING,
    CommissioningConfig,
    CommissioningConfigError,
    parse_commissioning,
)
from controller.kinematics import Geometry, KinematicsError
from controller.robot.canopen_config import CanopenConfig, CanopenConfigError, parse_canopen

logger = logging.getLogger(__name__)

DEVICE_SCHEMA: Final = 1
"""The device-file format this loader reads (the file's ``schema`` key)."""

DEVICES_DIR: Final = Path(__file__).resolve().parent / "devices"
DEFAULT_DEVICE_PATH: Final = DEVICES_DIR / "helrr-sim.toml"

DriverName = Literal["sim", "modbus", "canopen"]
DriverOption = str | int | float | bool
"""A driver option value: a TOML scalar (nested tables and arrays are not accepted)."""


class DeviceError(ValueError):
    """A device file that cannot be read or does not describe a valid robot; the message names the
    file and the offending key."""


@dataclass(frozen=True)
class HardLimits:
    """Caps no session may exceed; the command limiter and the safety supervisor enforce them.

    Fields:
        max_actuator_speed_mm_s: largest commanded actuator speed, mm/s.
        max_actuator_accel_mm_s2: largest change of commanded actuator speed, mm/s².
        max_pedal_speed_mm_s: largest desired pedal speed |V_d|, mm/s.
        max_mcf_n: largest |MCF| before a safe stop, N (the force sensor saturates beyond).
        max_position_error_mm: largest |signed trajectory error| before a safe stop, mm.
        stroke_margin_mm: the command limiter keeps every actuator this far inside its stroke
            window, mm.

    Raises:
        DeviceError: a field that is not a finite positive number (stroke_margin_mm may be 0).
    """

    max_actuator_speed_mm_s: float
    max_actuator_accel_mm_s2: float
    max_pedal_speed_mm_s: float
    max_mcf_n: float
    max_position_error_mm: float
    stroke_margin_mm: float

    def __post_init__(self) -> None:
        for field in fields(self):
            value = getattr(self, field.name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise DeviceError(f"limits {field.name} must be a number, got {value!r}")
            if not math.isfinite(value):
                raise DeviceError(f"limits {field.name} must be finite, got {value}")
            if field.name == "stroke_margin_mm":
                if value < 0.0:
                    raise DeviceError(f"limits {field.name} must be ≥ 0, got {value}")
            elif value <= 0.0:
                raise DeviceError(f"limits {field.name} must be > 0, got {value}")


@dataclass(frozen=True)
class Seat:
    """Where the robot's seat puts a seated patient, {O-XYZ} mm (sagittal plane).

    Fields:
        hip_y_mm: the hip joints' line along Y with the patient sitting back against the
            backrest, mm.
        surface_z_mm: height of the seat surface, mm (``controller.leg.default_hip_mm`` adds
            the hip's height above it from the patient's body height).

    Raises:
        DeviceError: a field that is not a finite number.
    """

    hip_y_mm: float
    surface_z_mm: float

    def __post_init__(self) -> None:
        for field in fields(self):
            value = getattr(self, field.name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise DeviceError(f"seat {field.name} must be a number, got {value!r}")
            if not math.isfinite(value):
                raise DeviceError(f"seat {field.name} must be finite, got {value}")


@dataclass(frozen=True)
class DeviceConfig:
    """One robot: its identity, geometry, hard limits and the driver that talks to it.

    ``driver_options`` is a read-only mapping of TOML scalars (``dataclasses.asdict`` cannot copy
    it; use ``to_dict``).

    Raises:
        DeviceError: an empty name or version, an unknown driver, a non-scalar driver option, or a
            stroke margin that leaves no usable stroke.
    """

    name: str
    version: str
    geometry: Geometry
    limits: HardLimits
    driver: DriverName
    driver_options: Mapping[str, DriverOption]
    enforce_deadlines: bool | None = None
    """Real-time enforcement asked by the device file; None: the driver's default."""
    seat: Seat | None = None
    """The patient's seat, if the device file describes one (the default hip position)."""
    canopen: CanopenConfig | None = None
    """The ``[canopen]`` section: required in a device file for driver "canopen" (not in a
    robot's device report, which carries geometry and limits only), refused for the others."""
    commissioning: CommissioningConfig = DEFAULT_COMMISSIONING
    """The ``[commissioning]`` section (``controller.commission.config``), all optional."""

    @property
    def deadlines_enforced(self) -> bool:
        """Whether a missed-deadline streak faults: a real robot's late command is a hazard, a
        simulator's late tick endangers no one (a timing warning), unless the file asks."""
        if self.enforce_deadlines is not None:
            return self.enforce_deadlines
        return self.driver != "sim"

    def __post_init__(self) -> None:
        if not self.name.strip():
            raise DeviceError("device name must not be empty")
        if not self.version.strip():
            raise DeviceError("device version must not be empty")
        if self.driver not in get_args(DriverName):
            raise DeviceError(
                f"device driver must be one of {', '.join(get_args(DriverName))}, "
                f"got {self.driver!r}"
            )
        options: dict[str, DriverOption] = {}
        for key, value in self.driver_options.items():
            if not isinstance(value, str | int | float | bool):
                raise DeviceError(
                    f"driver_options.{key} must be a string, number or boolean, got {value!r}"
                )
            options[str(key)] = value
        object.__setattr__(self, "driver_options", MappingProxyType(options))
        if self.canopen is not None and self.driver != "canopen":
            raise DeviceError(f"a [canopen] section is only for driver canopen, not {self.driver}")
        usable_mm = self.geometry.stroke_max_mm - self.geometry.stroke_min_mm
        if 2.0 * self.limits.stroke_margin_mm >= usable_mm:
            raise DeviceError(
                f"limits stroke_margin_mm ({self.limits.stroke_margin_mm}) leaves no usable "
                f"stroke in the {usable_mm:g} mm window"
            )

    def to_dict(self) -> dict[str, object]:
        """The configuration as plain JSON-compatible data (for the robot link's ``hello``)."""
        return {
            "schema": DEVICE_SCHEMA,
            "name": self.name,
            "version": self.version,
            "driver": self.driver,
            "geometry": asdict(self.geometry),
            "limits": asdict(self.limits),
            "driver_options": dict(self.driver_options),
            **({} if self.seat is None else {"seat": asdict(self.seat)}),
        }


def _section(data: Mapping[str, object], key: str, source: str) -> Mapping[str, object]:
    if key not in data:
        raise DeviceError(f"{source}: missing table [{key}]")
    value = data[key]
    if not isinstance(value, dict):
        raise DeviceError(f"{source}: {key} must be a table, got {value!r}")
    return value


def _numbers(
    table: Mapping[str, object], names: tuple[str, ...], section: str, source: str
) -> dict[str, float]:
    unknown = sorted(set(table) - set(names))
    if unknown:
        raise DeviceError(f"{source}: unknown key {section}.{unknown[0]}")
    values: dict[str, float] = {}
    for name in names:
        if name not in table:
            raise DeviceError(f"{source}: missing key {section}.{name}")
        value = table[name]
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise DeviceError(f"{source}: {section}.{name} must be a number, got {value!r}")
        values[name] = float(value)
    return values


def _string(data: Mapping[str, object], key: str, source: str) -> str:
    if key not in data:
        raise DeviceError(f"{source}: missing key {key}")
    value = data[key]
    if not isinstance(value, str):
        raise DeviceError(f"{source}: {key} must be a string, got {value!r}")
    return value


def _driver_name(value: str) -> DriverName:
    if value == "sim":
        return "sim"
    if value == "modbus":
        return "modbus"
    if value == "canopen":
        return "canopen"
    raise DeviceError(f"driver must be one of {', '.join(get_args(DriverName))}, got {value!r}")


_TOP_LEVEL: Final = frozenset(
    {"schema", "name", "version", "driver", "enforce_deadlines", "geometry", "limits"}
    | {"driver_options", "seat", "canopen", "commissioning"}
)


def parse_device(
    data: Mapping[str, object],
    source: str = "device file",
    directory: Path | None = None,
    *,
    report: bool = False,
) -> DeviceConfig:
    """Build a DeviceConfig from parsed TOML data.

    Args:
        data: the document as ``tomllib`` returns it.
        source: how to name the document in error messages (usually its path).
        directory: the device file's folder (a ``[canopen]`` section's EDS files are looked
            up there first).
        report: the document is a robot's device report (the link's ``hello``), which has no
            driver sections: a CANopen robot's is accepted without its ``[canopen]``.

    Returns:
        the validated, frozen configuration.

    Raises:
        DeviceError: naming the source and the missing, unknown or invalid key.
    """
    unknown = sorted(set(data) - _TOP_LEVEL)
    if unknown:
        raise DeviceError(f"{source}: unknown key {unknown[0]}")
    schema = data.get("schema")
    if schema != DEVICE_SCHEMA or isinstance(schema, bool):
        raise DeviceError(f"{source}: schema must be {DEVICE_SCHEMA}, got {schema!r}")
    name = _string(data, "name", source)
    version = _string(data, "version", source)
    driver = _string(data, "driver", source)
    geometry_names = tuple(field.name for field in fields(Geometry))
    limit_names = tuple(field.name for field in fields(HardLimits))
    geometry_values = _numbers(
        _section(data, "geometry", source), geometry_names, "geometry", source
    )
    limit_values = _numbers(_section(data, "limits", source), limit_names, "limits", source)
    options = data.get("driver_options", {})
    if not isinstance(options, dict):
        raise DeviceError(f"{source}: driver_options must be a table, got {options!r}")
    enforce = data.get("enforce_deadlines")
    if enforce is not None and not isinstance(enforce, bool):
        raise DeviceError(f"{source}: enforce_deadlines must be true or false, got {enforce!r}")
    seat_values = None
    if data.get("seat") is not None:  # a JSON report may carry null
        seat_names = tuple(field.name for field in fields(Seat))
        seat_values = _numbers(_section(data, "seat", source), seat_names, "seat", source)
    canopen_table = data.get("canopen")
    if canopen_table is not None and not isinstance(canopen_table, dict):
        raise DeviceError(f"{source}: canopen must be a table, got {canopen_table!r}")
    try:
        canopen = None if canopen_table is None else parse_canopen(canopen_table, directory)
    except CanopenConfigError as exc:
        raise DeviceError(f"{source}: {exc}") from exc
    if driver == "canopen" and canopen is None and not report:
        raise DeviceError(f"{source}: a [canopen] section is required for driver canopen")
    commissioning_table = data.get("commissioning", {})
    if not isinstance(commissioning_table, dict):
        raise DeviceError(f"{source}: commissioning must be a table, got {commissioning_table!r}")
    try:
        commissioning = parse_commissioning(commissioning_table)
    except CommissioningConfigError as exc:
        raise DeviceError(f"{source}: {exc}") from exc
    try:
        geometry = Geometry(**geometry_values)
        limits = HardLimits(**limit_values)
        return DeviceConfig(
            name=name,
            version=version,
            geometry=geometry,
            limits=limits,
            driver=_driver_name(driver),
            driver_options=options,
            enforce_deadlines=enforce,
            seat=None if seat_values is None else Seat(**seat_values),
            canopen=canopen,
            commissioning=commissioning,
        )
    except KinematicsError as exc:
        raise DeviceError(f"{source}: {exc}") from exc
    except DeviceError as exc:
        raise DeviceError(f"{source}: {exc}") from exc


def load_device(path: str | Path) -> DeviceConfig:
    """Read and validate a device file.

    Args:
        path: the TOML file.

    Returns:
        the validated, frozen configuration.

    Raises:
        DeviceError: the file is missing, unreadable, not TOML, or fails validation; the message
            names the file and the key.
    """
    file = Path(path)
    try:
        with file.open("rb") as stream:
            data = tomllib.load(stream)
    except FileNotFoundError as exc:
        raise DeviceError(f"device file {file} does not exist") from exc
    except OSError as exc:
        raise DeviceError(f"device file {file} cannot be read: {exc.strerror}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise DeviceError(f"device file {file} is not valid TOML: {exc}") from exc
    device = parse_device(data, str(file), file.resolve().parent)
    logger.debug("loaded device %s version %s from %s", device.name, device.version, file)
    return device


def load_default_device() -> DeviceConfig:
    """The simulated HE-LRR of ``controller/devices/helrr-sim.toml``."""
    return load_device(DEFAULT_DEVICE_PATH)
