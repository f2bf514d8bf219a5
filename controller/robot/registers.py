"""The HE-LRR Modbus register map and its pure encode/decode functions.

This module is the single source of truth for the map documented in ``docs/register-map.md``;
the driver (``controller.robot.modbus``) and the device simulator
(``controller.robot.device_sim``) both use it, so nothing here does I/O. Every function turns
engineering values into 16-bit register words or back, and fails loudly: a value that does not
fit its register raises :class:`DriverError` naming the field; nothing ever wraps silently.

Conventions (Modbus application protocol; the map is versioned by :data:`MAP_VERSION`):

- a register is a 16-bit word, sent big-endian on the wire (Modbus standard);
- 32-bit values take two consecutive registers, **high word first** (big-endian word order,
  "ABCD"); ``int32`` is two's complement, ``uint32`` is unsigned;
- fixed-point scaling: positions in 0.001 mm, velocities in 0.001 mm/s, force in 0.01 N;
  values are rounded to the nearest count, ties away from zero (as a drive's firmware would);
- input registers (function code 04, read-only) hold the device state, read as one block of
  :data:`STATE_COUNT` words at :data:`STATE_ADDRESS`; holding registers (codes 03/06/16) hold the
  controller's commands; the velocity command and its heartbeat are written together in one
  multi-register write (code 16), so a command can never be refreshed without its heartbeat.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum, IntFlag
from typing import Final, Literal

from controller.kinematics import Vec3
from controller.robot.base import RobotError, RobotFlags

MAP_VERSION: Final = 0x0100
"""Register map version 1.0: high byte major (incompatible changes), low byte minor."""

MAP_VERSION_MAJOR: Final = MAP_VERSION >> 8

POSITION_COUNTS_PER_MM: Final = 1000
VELOCITY_COUNTS_PER_MM_S: Final = 1000
FORCE_COUNTS_PER_N: Final = 100

INT32_MIN: Final = -(1 << 31)
INT32_MAX: Final = (1 << 31) - 1
UINT32_MODULUS: Final = 1 << 32
WORD_MAX: Final = 0xFFFF

HEARTBEAT_MIN: Final = 1
"""Heartbeat values run 1..65535 and wrap to 1; 0 means "never written" on the device."""

WATCHDOG_MIN_MS: Final = 5
WATCHDOG_MAX_MS: Final = 1000
WATCHDOG_DEFAULT_MS: Final = 50


class DriverError(RobotError):
    """A register value that cannot be encoded or decoded, or a device that answered wrongly.

    Raised for out-of-range or non-finite values, malformed register blocks, a register map of
    another major version, and Modbus exception responses; the message names the field.
    """


class InputRegister(IntEnum):
    """Input register addresses (function code 04, read-only): the device state."""

    MAP_VERSION = 0  # uint16, MAP_VERSION of the firmware
    FIRMWARE_VERSION = 1  # uint16, vendor firmware build
    DEVICE_TIME_US = 2  # uint32 (2 words), free-running µs counter, wraps at 2**32
    STATUS = 4  # uint16, DeviceStatus bits
    HEARTBEAT_ECHO = 5  # uint16, last heartbeat received with a velocity command
    FORCE_COUNTER = 6  # uint16, +1 per new force sample, wraps at 2**16
    WATCHDOG_MS = 7  # uint16, active heartbeat watchdog timeout, ms
    FORCE_TIME_US = 8  # uint32 (2 words), DEVICE_TIME_US when the force was sampled
    FORCE = 10  # int32 (2 words), contact force, 0.01 N, + = push
    POSITION_1 = 12  # int32 (2 words) each, actuator lengths pin to pin, 0.001 mm
    POSITION_2 = 14
    POSITION_3 = 16
    VELOCITY_1 = 18  # int32 (2 words) each, measured actuator velocities, 0.001 mm/s
    VELOCITY_2 = 20
    VELOCITY_3 = 22
    APPLIED_1 = 24  # int32 (2 words) each, velocity command the drives apply now, 0.001 mm/s
    APPLIED_2 = 26
    APPLIED_3 = 28


STATE_ADDRESS: Final = int(InputRegister.MAP_VERSION)
STATE_COUNT: Final = 30


class HoldingRegister(IntEnum):
    """Holding register addresses (function codes 03/06/16): the controller's commands."""

    CONTROL = 0x0100  # uint16, ControlBits; acted on at each write, reads back the last word
    HEARTBEAT = 0x0101  # uint16, written with every velocity command, 1..65535
    VELOCITY_COMMAND_1 = 0x0102  # int32 (2 words) each, 0.001 mm/s
    VELOCITY_COMMAND_2 = 0x0104
    VELOCITY_COMMAND_3 = 0x0106
    WATCHDOG_MS = 0x0108  # uint16, heartbeat watchdog timeout, WATCHDOG_MIN_MS..WATCHDOG_MAX_MS


COMMAND_ADDRESS: Final = int(HoldingRegister.HEARTBEAT)
COMMAND_COUNT: Final = 7
"""The velocity command block: heartbeat then three int32 velocities, one write of 7 words."""


class InjectRegister(IntEnum):
    """The device simulator's fault-injection block (holding registers; absent on a real robot).

    A physical drive answers these addresses with Modbus exception 02 (illegal data address).
    """

    FAULT_KIND = 0x0200  # uint16, FaultKind; the 9-word fault block is written in one request
    FAULT_ACTUATOR = 0x0201  # uint16, 1..3, or 0 = all / the common power stage
    FAULT_VALUE = 0x0202  # int32 (2 words): force_spike 0.01 N; runaway, overrun 0.001 mm/s
    FAULT_OVERSHOOT = 0x0204  # int32 (2 words): stroke_overrun overshoot, 0.001 mm
    FAULT_END = 0x0206  # uint16: stroke_overrun end, 0 = min, 1 = max
    FAULT_DURATION_MS = 0x0207  # uint32 (2 words): 0 = until cleared
    CLEAR = 0x0209  # uint16: write 1 to end every injected fault
    EXTERNAL_FORCE = 0x020A  # int32 (2 words), extra force on the pedal axis, 0.01 N, + = push
    PLACE = 0x020C  # 3 x int32 (6 words), put the pedal at x, y, z in {O-XYZ}, 0.001 mm


FAULT_COUNT: Final = 9
PLACE_COUNT: Final = 6


class FaultKind(IntEnum):
    """Codes of :attr:`InjectRegister.FAULT_KIND`: the simulator's faults
    (``controller.robot.sim.FAULT_TYPES``) plus the device's hardware e-stop button."""

    FORCE_DROPOUT = 1
    FORCE_FROZEN = 2
    FORCE_SPIKE = 3
    FORCE_NAN = 4
    POSITION_NAN = 5
    ACTUATOR_STALL = 6
    ACTUATOR_RUNAWAY = 7
    STROKE_OVERRUN = 8
    COMM_TIMEOUT = 9  # the device stops answering (needs a duration)
    DRIVE_FAULT = 10
    ESTOP_BUTTON = 11  # the e-stop circuit opens, as if the button were pressed


class DeviceStatus(IntFlag):
    """Bits of :attr:`InputRegister.STATUS`.

    A force sensor that fails stops delivering samples: FORCE_COUNTER and FORCE_TIME_US freeze,
    which the controller detects as a stale force.
    """

    ENABLED = 1 << 0  # drives powered and following velocity commands
    ESTOP_INPUT = 1 << 1  # the hardware e-stop circuit is open (button pressed) right now
    ESTOP_LATCHED = 1 << 2  # an e-stop happened; FAULT_RESET (with the circuit closed) clears it
    DRIVE1_FAULT = 1 << 3
    DRIVE2_FAULT = 1 << 4
    DRIVE3_FAULT = 1 << 5
    FORCE_SATURATED = 1 << 6  # the force sensor is at the end of its range
    STROKE_LIMIT = 1 << 7  # an actuator sits at an end of its stroke
    WATCHDOG_TRIPPED = 1 << 8  # heartbeat lost: outputs zeroed, drives disabled; latched
    BRAKE_ENGAGED = 1 << 9  # the holding brakes are closed
    SIMULATED = 1 << 10  # set by the device simulator only, never by robot firmware
    FORCE_INVALID = 1 << 11  # the force register holds no valid reading (it reads 0)
    POSITION1_INVALID = 1 << 12  # the actuator's length register holds no valid reading (0)
    POSITION2_INVALID = 1 << 13
    POSITION3_INVALID = 1 << 14


DRIVE_FAULT_BITS: Final = (
    DeviceStatus.DRIVE1_FAULT,
    DeviceStatus.DRIVE2_FAULT,
    DeviceStatus.DRIVE3_FAULT,
)
"""The drive fault bit of actuator 1, 2, 3."""
DRIVE_FAULTS: Final = DRIVE_FAULT_BITS[0] | DRIVE_FAULT_BITS[1] | DRIVE_FAULT_BITS[2]
POSITION_INVALID: Final = (
    DeviceStatus.POSITION1_INVALID,
    DeviceStatus.POSITION2_INVALID,
    DeviceStatus.POSITION3_INVALID,
)
STATUS_DEFINED: Final = int(
    DeviceStatus.ENABLED
    | DeviceStatus.ESTOP_INPUT
    | DeviceStatus.ESTOP_LATCHED
    | DRIVE_FAULTS
    | DeviceStatus.FORCE_SATURATED
    | DeviceStatus.STROKE_LIMIT
    | DeviceStatus.WATCHDOG_TRIPPED
    | DeviceStatus.BRAKE_ENGAGED
    | DeviceStatus.SIMULATED
    | DeviceStatus.FORCE_INVALID
    | POSITION_INVALID[0]
    | POSITION_INVALID[1]
    | POSITION_INVALID[2]
)


def status_to_flags(status: DeviceStatus) -> RobotFlags:
    """The Robot-protocol flags of a device status word.

    Both e-stop bits (circuit open now, or latched) become ``ESTOP_INPUT``; any drive's fault
    becomes ``DRIVE_FAULT``; a tripped heartbeat watchdog is a communication fault seen by the
    device, so it becomes ``COMM_FAULT``.
    """
    flags = RobotFlags.NONE
    if status & DeviceStatus.ENABLED:
        flags |= RobotFlags.ENABLED
    if status & (DeviceStatus.ESTOP_INPUT | DeviceStatus.ESTOP_LATCHED):
        flags |= RobotFlags.ESTOP_INPUT
    if status & DRIVE_FAULTS:
        flags |= RobotFlags.DRIVE_FAULT
    if status & DeviceStatus.FORCE_SATURATED:
        flags |= RobotFlags.FORCE_SATURATED
    if status & DeviceStatus.STROKE_LIMIT:
        flags |= RobotFlags.STROKE_LIMIT
    if status & DeviceStatus.WATCHDOG_TRIPPED:
        flags |= RobotFlags.COMM_FAULT
    if status & DeviceStatus.BRAKE_ENGAGED:
        flags |= RobotFlags.BRAKE_ENGAGED
    if status & DeviceStatus.SIMULATED:
        flags |= RobotFlags.SIMULATED
    return flags


class ControlBits(IntFlag):
    """Bits of :attr:`HoldingRegister.CONTROL`.

    The device acts on the bits of each write, highest priority first: ESTOP, DISABLE,
    FAULT_RESET, ENABLE (so ``FAULT_RESET | ENABLE`` resets then enables in one write).
    """

    ENABLE = 1 << 0
    DISABLE = 1 << 1
    ESTOP = 1 << 2
    FAULT_RESET = 1 << 3


CONTROL_DEFINED: Final = int(
    ControlBits.ENABLE | ControlBits.DISABLE | ControlBits.ESTOP | ControlBits.FAULT_RESET
)


@dataclass(frozen=True, slots=True)
class DeviceState:
    """The input-register block in engineering units.

    Times are the device's own µs counter (``uint32``, wrapping); the driver maps them onto the
    controller's clock. Lengths and velocities are per actuator 1, 2, 3; a reading the device
    flags invalid (``FORCE_INVALID``, ``POSITIONn_INVALID``) is NaN.
    """

    map_version: int
    firmware_version: int
    device_time_us: int
    status: DeviceStatus
    heartbeat_echo: int
    force_counter: int
    watchdog_ms: int
    force_time_us: int
    force_n: float
    lengths_mm: Vec3
    velocities_mm_s: Vec3
    applied_mm_s: Vec3


@dataclass(frozen=True, slots=True)
class VelocityCommand:
    """A decoded velocity command block: actuator velocities (mm/s) and its heartbeat."""

    velocities_mm_s: Vec3
    heartbeat: int


def to_counts(value: float, counts_per_unit: int, field: str) -> int:
    """Scale an engineering value to an int32 register count.

    Inputs: ``value`` in the field's unit, ``counts_per_unit`` (e.g. 1000 counts per mm),
    ``field`` (named in errors). Output: the count, rounded to nearest with ties away from zero.
    Raises :class:`DriverError` for NaN/inf or a count outside the int32 range.
    """
    if not math.isfinite(value):
        raise DriverError(f"{field}: {value} is not a finite number")
    scaled = value * counts_per_unit
    magnitude = math.floor(abs(scaled) + 0.5)
    count = -magnitude if scaled < 0 else magnitude
    if not INT32_MIN <= count <= INT32_MAX:
        low = INT32_MIN / counts_per_unit
        high = INT32_MAX / counts_per_unit
        raise DriverError(f"{field}: {value} is outside the register range [{low}, {high}]")
    return count


def int32_to_words(value: int, field: str) -> tuple[int, int]:
    """Split an int32 into (high word, low word), two's complement. Raises DriverError if out of
    the int32 range."""
    if not INT32_MIN <= value <= INT32_MAX:
        raise DriverError(f"{field}: {value} does not fit in int32")
    raw = value & 0xFFFFFFFF
    return raw >> 16, raw & WORD_MAX


def uint32_to_words(value: int, field: str) -> tuple[int, int]:
    """Split a uint32 into (high word, low word). Raises DriverError if outside 0..2**32-1."""
    if not 0 <= value < UINT32_MODULUS:
        raise DriverError(f"{field}: {value} does not fit in uint32")
    return value >> 16, value & WORD_MAX


def words_to_uint32(high: int, low: int) -> int:
    """Join (high word, low word) into a uint32."""
    return (high << 16) | low


def words_to_int32(high: int, low: int) -> int:
    """Join (high word, low word) into an int32 (two's complement)."""
    raw = (high << 16) | low
    return raw - UINT32_MODULUS if raw & 0x80000000 else raw


def check_words(words: Sequence[int], count: int, block: str) -> None:
    """Check a register block: exactly ``count`` words, each 0..65535; DriverError otherwise."""
    if len(words) != count:
        raise DriverError(f"{block}: expected {count} registers, got {len(words)}")
    for i, word in enumerate(words):
        if not 0 <= word <= WORD_MAX:
            raise DriverError(f"{block}: register {i} holds {word}, not a 16-bit word")


def check_heartbeat(heartbeat: int) -> int:
    """Return ``heartbeat`` if it is a valid heartbeat (1..65535); DriverError otherwise."""
    if not HEARTBEAT_MIN <= heartbeat <= WORD_MAX:
        raise DriverError(f"heartbeat: {heartbeat} is outside {HEARTBEAT_MIN}..{WORD_MAX}")
    return heartbeat


def next_heartbeat(heartbeat: int) -> int:
    """The heartbeat after ``heartbeat``: 1, 2, ..., 65535, 1, ... (0 is never sent)."""
    return heartbeat + 1 if heartbeat < WORD_MAX else HEARTBEAT_MIN


def _vec3_words(values: Vec3, counts_per_unit: int, field: str) -> list[int]:
    words: list[int] = []
    for i, value in enumerate(values):
        name = f"{field}[{i + 1}]"
        words.extend(int32_to_words(to_counts(value, counts_per_unit, name), name))
    return words


def _words_vec3(words: Sequence[int], counts_per_unit: int) -> Vec3:
    return (
        words_to_int32(words[0], words[1]) / counts_per_unit,
        words_to_int32(words[2], words[3]) / counts_per_unit,
        words_to_int32(words[4], words[5]) / counts_per_unit,
    )


def encode_velocity_command(velocities_mm_s: Vec3, heartbeat: int) -> list[int]:
    """Build the velocity command block written at :data:`COMMAND_ADDRESS`.

    Inputs: actuator velocities (mm/s, + = lengthen) and the heartbeat (1..65535). Output: the
    :data:`COMMAND_COUNT` register words ``[heartbeat, v1 hi, v1 lo, v2 hi, v2 lo, v3 hi, v3 lo]``
    in 0.001 mm/s. Raises :class:`DriverError` for a non-finite or out-of-range value.
    """
    words = _vec3_words(velocities_mm_s, VELOCITY_COUNTS_PER_MM_S, "velocity_command_mm_s")
    return [check_heartbeat(heartbeat), *words]


def decode_velocity_command(words: Sequence[int]) -> VelocityCommand:
    """Parse a velocity command block (the device side of :func:`encode_velocity_command`).

    Input: :data:`COMMAND_COUNT` register words. Output: velocities in mm/s and the heartbeat.
    Raises :class:`DriverError` for a block of the wrong size or a heartbeat of 0.
    """
    check_words(words, COMMAND_COUNT, "velocity command")
    return VelocityCommand(
        velocities_mm_s=_words_vec3(words[1:7], VELOCITY_COUNTS_PER_MM_S),
        heartbeat=check_heartbeat(words[0]),
    )


def encode_control(bits: ControlBits) -> int:
    """The control word for ``bits``; DriverError for an empty or undefined bit set."""
    value = int(bits)
    if value == 0 or value & ~CONTROL_DEFINED:
        raise DriverError(f"control: {value:#06x} is not a non-empty set of defined control bits")
    return value


def decode_control(word: int) -> ControlBits:
    """Parse a control word; DriverError if it sets undefined bits or is not a 16-bit word."""
    if not 0 <= word <= WORD_MAX or word & ~CONTROL_DEFINED:
        raise DriverError(f"control: {word:#06x} sets undefined bits")
    return ControlBits(word)


def encode_watchdog_ms(timeout_ms: int) -> int:
    """The watchdog register word; DriverError outside WATCHDOG_MIN_MS..WATCHDOG_MAX_MS."""
    if not WATCHDOG_MIN_MS <= timeout_ms <= WATCHDOG_MAX_MS:
        raise DriverError(
            f"watchdog_ms: {timeout_ms} is outside {WATCHDOG_MIN_MS}..{WATCHDOG_MAX_MS}"
        )
    return timeout_ms


def encode_state(state: DeviceState) -> list[int]:
    """Build the input-register block of ``state`` (the device side of :func:`decode_state`).

    Output: :data:`STATE_COUNT` words; a force or length flagged invalid in ``status`` is
    written as 0 whatever its value. Raises :class:`DriverError` for a value that does not fit.
    """
    for name, word in (
        ("map_version", state.map_version),
        ("firmware_version", state.firmware_version),
        ("heartbeat_echo", state.heartbeat_echo),
        ("force_counter", state.force_counter),
        ("watchdog_ms", state.watchdog_ms),
    ):
        if not 0 <= word <= WORD_MAX:
            raise DriverError(f"{name}: {word} is not a 16-bit word")
    status = int(state.status)
    if status & ~STATUS_DEFINED:
        raise DriverError(f"status: {status:#06x} sets undefined bits")
    # An invalid reading is flagged in STATUS and its register holds 0.
    invalid_force = bool(status & DeviceStatus.FORCE_INVALID)
    force_count = 0 if invalid_force else to_counts(state.force_n, FORCE_COUNTS_PER_N, "force_n")
    lengths = tuple(
        0.0 if status & flag else length
        for flag, length in zip(POSITION_INVALID, state.lengths_mm, strict=True)
    )
    return [
        state.map_version,
        state.firmware_version,
        *uint32_to_words(state.device_time_us, "device_time_us"),
        status,
        state.heartbeat_echo,
        state.force_counter,
        state.watchdog_ms,
        *uint32_to_words(state.force_time_us, "force_time_us"),
        *int32_to_words(force_count, "force_n"),
        *_vec3_words((lengths[0], lengths[1], lengths[2]), POSITION_COUNTS_PER_MM, "lengths_mm"),
        *_vec3_words(state.velocities_mm_s, VELOCITY_COUNTS_PER_MM_S, "velocities_mm_s"),
        *_vec3_words(state.applied_mm_s, VELOCITY_COUNTS_PER_MM_S, "applied_mm_s"),
    ]


def decode_state(words: Sequence[int]) -> DeviceState:
    """Parse the input-register block read at :data:`STATE_ADDRESS`.

    Input: :data:`STATE_COUNT` register words. Output: the :class:`DeviceState` in mm, mm/s, N
    and device µs; a force or length flagged invalid in STATUS decodes as NaN, as SimRobot
    reports such a reading, so the supervisor's non-finite check sees it in the same tick.
    Raises :class:`DriverError` for a block of the wrong size, a register map of another major
    version, or undefined status bits.
    """
    check_words(words, STATE_COUNT, "state")
    map_version = words[InputRegister.MAP_VERSION]
    if map_version >> 8 != MAP_VERSION_MAJOR:
        raise DriverError(
            f"map_version: device speaks register map {map_version >> 8}.{map_version & 0xFF},"
            f" this driver {MAP_VERSION_MAJOR}.x"
        )
    status = words[InputRegister.STATUS]
    if status & ~STATUS_DEFINED:
        raise DriverError(f"status: {status:#06x} sets undefined bits")
    force = InputRegister.FORCE
    force_n = words_to_int32(words[force], words[force + 1]) / FORCE_COUNTS_PER_N
    if status & DeviceStatus.FORCE_INVALID:
        force_n = math.nan
    lengths = _words_vec3(
        words[InputRegister.POSITION_1 : InputRegister.POSITION_3 + 2], POSITION_COUNTS_PER_MM
    )
    if status & (POSITION_INVALID[0] | POSITION_INVALID[1] | POSITION_INVALID[2]):
        nan = math.nan
        lengths = (
            nan if status & POSITION_INVALID[0] else lengths[0],
            nan if status & POSITION_INVALID[1] else lengths[1],
            nan if status & POSITION_INVALID[2] else lengths[2],
        )
    return DeviceState(
        map_version=map_version,
        firmware_version=words[InputRegister.FIRMWARE_VERSION],
        device_time_us=words_to_uint32(
            words[InputRegister.DEVICE_TIME_US], words[InputRegister.DEVICE_TIME_US + 1]
        ),
        status=DeviceStatus(status),
        heartbeat_echo=words[InputRegister.HEARTBEAT_ECHO],
        force_counter=words[InputRegister.FORCE_COUNTER],
        watchdog_ms=words[InputRegister.WATCHDOG_MS],
        force_time_us=words_to_uint32(
            words[InputRegister.FORCE_TIME_US], words[InputRegister.FORCE_TIME_US + 1]
        ),
        force_n=force_n,
        lengths_mm=lengths,
        velocities_mm_s=_words_vec3(
            words[InputRegister.VELOCITY_1 : InputRegister.VELOCITY_3 + 2],
            VELOCITY_COUNTS_PER_MM_S,
        ),
        applied_mm_s=_words_vec3(
            words[InputRegister.APPLIED_1 : InputRegister.APPLIED_3 + 2],
            VELOCITY_COUNTS_PER_MM_S,
        ),
    )


@dataclass(frozen=True, slots=True)
class Injection:
    """A decoded fault block (device simulator only).

    Attributes: ``kind``; ``actuator`` 1..3 or None (all / the common power stage); ``value``
    (N for force_spike, mm/s for actuator_runaway and stroke_overrun, else 0); ``overshoot_mm``
    (stroke_overrun); ``end`` ("min"/"max", stroke_overrun); ``duration_s`` (None = until
    cleared).
    """

    kind: FaultKind
    actuator: int | None = None
    value: float = 0.0
    overshoot_mm: float = 0.0
    end: Literal["min", "max"] = "max"
    duration_s: float | None = None


def _value_scale(kind: FaultKind) -> int:
    return FORCE_COUNTS_PER_N if kind == FaultKind.FORCE_SPIKE else VELOCITY_COUNTS_PER_MM_S


def encode_injection(injection: Injection) -> list[int]:
    """The :data:`FAULT_COUNT` words of a fault block, written at ``InjectRegister.FAULT_KIND``.

    Raises :class:`DriverError` for an actuator outside 0..3, values that do not fit, or a
    duration that is not a positive whole number of ms below 2**32 ms.
    """
    actuator = 0 if injection.actuator is None else injection.actuator
    if not 0 <= actuator <= 3:
        raise DriverError(f"fault actuator: {injection.actuator} is not 1, 2, 3 or None")
    if injection.duration_s is None:
        duration_ms = 0
    else:
        duration_ms = to_counts(injection.duration_s, 1000, "fault duration_s")
        if duration_ms <= 0:
            raise DriverError(f"fault duration_s: {injection.duration_s} must be ≥ 0.001 s")
    value = to_counts(injection.value, _value_scale(injection.kind), "fault value")
    overshoot = to_counts(injection.overshoot_mm, POSITION_COUNTS_PER_MM, "fault overshoot_mm")
    return [
        int(injection.kind),
        actuator,
        *int32_to_words(value, "fault value"),
        *int32_to_words(overshoot, "fault overshoot_mm"),
        1 if injection.end == "max" else 0,
        *uint32_to_words(duration_ms, "fault duration_s"),
    ]


def decode_injection(words: Sequence[int]) -> Injection:
    """Parse a fault block (the device side of :func:`encode_injection`); DriverError for an
    unknown kind, actuator or end."""
    check_words(words, FAULT_COUNT, "fault")
    try:
        kind = FaultKind(words[0])
    except ValueError as exc:
        raise DriverError(f"fault kind: {words[0]} is not a known fault") from exc
    if words[1] > 3:
        raise DriverError(f"fault actuator: {words[1]} is not 0..3")
    if words[6] > 1:
        raise DriverError(f"fault end: {words[6]} is not 0 (min) or 1 (max)")
    duration_ms = words_to_uint32(words[7], words[8])
    return Injection(
        kind=kind,
        actuator=words[1] or None,
        value=words_to_int32(words[2], words[3]) / _value_scale(kind),
        overshoot_mm=words_to_int32(words[4], words[5]) / POSITION_COUNTS_PER_MM,
        end="max" if words[6] else "min",
        duration_s=duration_ms / 1000 if duration_ms else None,
    )


def encode_force(force_n: float, field: str = "external_force_n") -> list[int]:
    """Two words of a force in 0.01 N (int32, high word first); DriverError if out of range."""
    return list(int32_to_words(to_counts(force_n, FORCE_COUNTS_PER_N, field), field))


def decode_force(words: Sequence[int]) -> float:
    """A force in N from its two int32 words (0.01 N)."""
    check_words(words, 2, "force")
    return words_to_int32(words[0], words[1]) / FORCE_COUNTS_PER_N


def encode_point(point_mm: Vec3) -> list[int]:
    """The six words of a pedal position (x, y, z in {O-XYZ}, 0.001 mm) for the PLACE block."""
    return _vec3_words(point_mm, POSITION_COUNTS_PER_MM, "place_mm")


def decode_point(words: Sequence[int]) -> Vec3:
    """A pedal position in mm from its six words (the device side of :func:`encode_point`)."""
    check_words(words, PLACE_COUNT, "place")
    return _words_vec3(words, POSITION_COUNTS_PER_MM)


MBAP_HEADER_BYTES: Final = 7
"""Modbus TCP header: transaction id, protocol id (0), length, unit id."""


def encode_write_register_adu(transaction_id: int, unit_id: int, address: int, value: int) -> bytes:
    """A complete Modbus TCP frame writing one holding register (function 06).

    For the synchronous emergency path, which sends it over a socket of its own. Inputs: the
    transaction id (0..65535), unit id (0..255), register address and value (0..65535).
    Output: the 12 bytes (MBAP header, then the PDU). Raises DriverError for a field out of range.
    """
    for name, field, high in (
        ("transaction_id", transaction_id, WORD_MAX),
        ("unit_id", unit_id, 0xFF),
        ("address", address, WORD_MAX),
        ("value", value, WORD_MAX),
    ):
        if not 0 <= field <= high:
            raise DriverError(f"{name}: {field} is outside 0..{high}")
    return bytes(
        (
            transaction_id >> 8, transaction_id & 0xFF,
            0, 0,  # protocol id: Modbus
            0, 6,  # length: unit id + 5 PDU bytes
            unit_id,
            0x06,
            address >> 8, address & 0xFF,
            value >> 8, value & 0xFF,
        )
    )  # fmt: skip


def check_write_register_reply(request: bytes, reply: bytes) -> None:
    """Check the answer to :func:`encode_write_register_adu`'s frame: a normal answer echoes the
    request. Raises DriverError for a Modbus exception answer or any other answer."""
    if reply == request:
        return
    if len(reply) == 9 and reply[:4] == request[:4] and reply[7] == 0x86:
        raise DriverError(f"write register: the device answered Modbus exception {reply[8]}")
    raise DriverError(f"write register: unexpected answer {reply.hex()}")
