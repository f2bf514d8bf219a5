"""One reading of the robot (``RobotState``) and its status bits (``RobotFlags``).

A module of their own, compiled with the pure core (``controller.core.CORE_MODULES``): every
tick builds a ``RobotState``, and compiled its constructor is native. ``controller.robot.base``
re-exports both names, which stay the contract's.
"""

from __future__ import annotations

from enum import IntFlag
from typing import Final, final

from controller.kinematics import Vec3

__all__ = ["ROBOT_FLAGS_MASK", "RobotFlags", "RobotState"]


class RobotFlags(IntFlag):
    """Status bits a robot reports with each state (the telemetry column ``flags``, u32).

    The robot owns bits 0–15 (``ROBOT_FLAGS_MASK``); bits 16–31 are left to the safety
    supervisor, which may OR its own bits into the same telemetry column.
    """

    NONE = 0
    ENABLED = 1 << 0
    """The drives' power stages are on and follow velocity commands."""
    ESTOP_INPUT = 1 << 1
    """An emergency stop is latched (``estop()`` or the hardware input); the brakes hold."""
    DRIVE_FAULT = 1 << 2
    """A drive reports a fault (over-current, over-temperature, encoder error...) and is off."""
    FORCE_SATURATED = 1 << 3
    """The force reading is at the sensor's range limit: the true force may be larger."""
    STROKE_LIMIT = 1 << 4
    """An actuator is at (or past) a mechanical end of its stroke."""
    COMM_FAULT = 1 << 5
    """At least one exchange with the robot failed since the previous successful read."""
    BRAKE_ENGAGED = 1 << 6
    """The holding brakes are closed (drives off and at rest, or an e-stop)."""
    SIMULATED = 1 << 7
    """The state comes from a simulator, not from hardware (never mix it into clinical data)."""


ROBOT_FLAGS_MASK: Final = 0xFFFF
"""The bits of the telemetry ``flags`` column that belong to ``RobotFlags``."""


@final
class RobotState:
    """One reading of the robot (immutable: its fields are read-only).

    Attributes:
        lengths_mm: actuator lengths pin to pin, mm (encoder resolution).
        velocities_mm_s: measured actuator velocities, mm/s, positive = extending.
        mcf_n: contact force along the sensor axis, N, positive = push.
        timestamp_s: when the positions were sampled, s on the injected clock.
        force_timestamp_s: when the force was sampled, s on the same clock; it stops
            advancing when the force sensor stops delivering, so staleness of the force is
            detectable apart from the positions.
        flags: status bits.

    A plain class, not a frozen dataclass: compiled, its constructor is native (≈ 0.2 µs),
    where a frozen dataclass's generated ``__init__`` stays interpreted Python and sets each
    field through ``object.__setattr__`` (≈ 2.5 µs, every tick). It keeps the dataclass's
    contract: positional or keyword construction in field order, read-only fields, equality
    and hashing by value, the same ``repr``.
    """

    __slots__ = (
        "_flags",
        "_force_timestamp_s",
        "_lengths_mm",
        "_mcf_n",
        "_timestamp_s",
        "_velocities_mm_s",
    )

    def __init__(  # noqa: PLR0917 - the dataclass's positional field order is the contract
        self,
        lengths_mm: Vec3,
        velocities_mm_s: Vec3,
        mcf_n: float,
        timestamp_s: float,
        force_timestamp_s: float,
        flags: RobotFlags,
    ) -> None:
        self._lengths_mm = lengths_mm
        self._velocities_mm_s = velocities_mm_s
        self._mcf_n = mcf_n
        self._timestamp_s = timestamp_s
        self._force_timestamp_s = force_timestamp_s
        self._flags = flags

    @property
    def lengths_mm(self) -> Vec3:
        return self._lengths_mm

    @property
    def velocities_mm_s(self) -> Vec3:
        return self._velocities_mm_s

    @property
    def mcf_n(self) -> float:
        return self._mcf_n

    @property
    def timestamp_s(self) -> float:
        return self._timestamp_s

    @property
    def force_timestamp_s(self) -> float:
        return self._force_timestamp_s

    @property
    def flags(self) -> RobotFlags:
        return self._flags

    def _fields(self) -> tuple[Vec3, Vec3, float, float, float, RobotFlags]:
        return (self._lengths_mm, self._velocities_mm_s, self._mcf_n, self._timestamp_s,
                self._force_timestamp_s, self._flags)  # fmt: skip

    def __reduce__(
        self,
    ) -> tuple[type[RobotState], tuple[Vec3, Vec3, float, float, float, RobotFlags]]:
        # Pickled and copied by value, as the dataclass was: a compiled class has no
        # __setstate__ that could restore it attribute by attribute.
        return RobotState, self._fields()

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, RobotState):
            return NotImplemented
        return self._fields() == other._fields()

    def __hash__(self) -> int:
        return hash(self._fields())

    def __repr__(self) -> str:
        return (
            f"RobotState(lengths_mm={self._lengths_mm!r}, "
            f"velocities_mm_s={self._velocities_mm_s!r}, mcf_n={self._mcf_n!r}, "
            f"timestamp_s={self._timestamp_s!r}, force_timestamp_s={self._force_timestamp_s!r}, "
            f"flags={self._flags!r})"
        )
