"""The device file's ``[commissioning]`` section: how commissioning checks this robot.

Every key is optional (the defaults suit the LEC606 actuators of the shipped device files)::

    [commissioning]
    homing_method = 17          # CiA 402 homing method 0x6098 (17: negative stroke end stop,
                                # 18: positive end stop, 35/37: the current position)
    homing_speed_mm_s = 10.0    # homing speed (mm/s)
    homing_timeout_s = 40.0     # a homing run that takes longer fails (s)
    check_travel_mm = 5.0       # travel of the direction and scale check, each actuator (mm)
    check_speed_mm_s = 5.0      # its speed (mm/s): small and slow
    check_force_limit_n = 40.0  # the check stops and fails beyond this force change (N)
    scale_tolerance = 0.1       # accepted |measured / commanded travel − 1|
    tare_s = 1.0                # how long the force is averaged at rest (s)
    force_noise_limit_n = 3.0   # the largest standard deviation of the force at rest (N)

Pure: no I/O; ``controller.device`` parses the section with :func:`parse_commissioning`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Final

HOMING_METHODS: Final = frozenset({17, 18, 35, 37})
"""Homing methods commissioning knows how to check (end stops, current position)."""


class CommissioningConfigError(ValueError):
    """A ``[commissioning]`` key that is unknown or out of range."""


@dataclass(frozen=True, slots=True)
class CommissioningConfig:
    """The ``[commissioning]`` section (module docstring for units and meaning)."""

    homing_method: int = 17
    homing_speed_mm_s: float = 10.0
    homing_timeout_s: float = 40.0
    check_travel_mm: float = 5.0
    check_speed_mm_s: float = 5.0
    check_force_limit_n: float = 40.0
    scale_tolerance: float = 0.1
    tare_s: float = 1.0
    force_noise_limit_n: float = 3.0

    def __post_init__(self) -> None:
        if self.homing_method not in HOMING_METHODS:
            raise CommissioningConfigError(
                f"commissioning.homing_method must be one of {sorted(HOMING_METHODS)}, "
                f"got {self.homing_method}"
            )
        for name, high in (
            ("homing_speed_mm_s", 50.0),
            ("homing_timeout_s", 600.0),
            ("check_travel_mm", 20.0),
            ("check_speed_mm_s", 20.0),
            ("check_force_limit_n", 100.0),
            ("scale_tolerance", 0.5),
            ("tare_s", 30.0),
            ("force_noise_limit_n", 20.0),
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.0 < value <= high):
                raise CommissioningConfigError(
                    f"commissioning.{name} must be within (0, {high:g}], got {value}"
                )


DEFAULT_COMMISSIONING: Final = CommissioningConfig()


def parse_commissioning(table: Mapping[str, object]) -> CommissioningConfig:
    """Build the section from its TOML table; CommissioningConfigError names the bad key."""
    names = {field.name for field in fields(CommissioningConfig)}
    unknown = sorted(set(table) - names)
    if unknown:
        raise CommissioningConfigError(f"unknown key commissioning.{unknown[0]}")
    values: dict[str, int | float] = {}
    for key, value in table.items():
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise CommissioningConfigError(f"commissioning.{key} must be a number, got {value!r}")
        if key == "homing_method":
            if not isinstance(value, int):
                raise CommissioningConfigError(
                    f"commissioning.homing_method must be an integer, got {value!r}"
                )
            values[key] = value
        else:
            values[key] = float(value)
    return CommissioningConfig(**values)  # type: ignore[arg-type]
