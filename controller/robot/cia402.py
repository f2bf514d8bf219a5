"""CiA 402 (drives and motion control) and CiA 301 (CANopen) encodings: pure functions, no I/O.

The controller side (``controller.robot.canopen``) and the drive simulator
(``controller.robot.drive_sim``) share these, so both sides agree on the bytes by
construction and the tests check them byte for byte.

The power state machine (CiA 402-2 §8.1.3), states decoded from the statusword (0x6041) and
commands encoded in the controlword (0x6040)::

    NOT_READY_TO_SWITCH_ON ──(auto)──► SWITCH_ON_DISABLED ◄──(fault reset 0x80, edge)── FAULT
                                        │ ▲ (disable voltage 0x00 / quick stop 0x02)       ▲
                      shutdown 0x06 (2) ▼ │ (7)                                            │
                                   READY_TO_SWITCH_ON                        FAULT_REACTION_ACTIVE
                    switch on 0x07 (3) │ ▲ shutdown 0x06 (6)                              ▲
                                        ▼ │                                  (13, from any state)
                                      SWITCHED_ON
              enable operation 0x0F (4) │ ▲ disable operation 0x07 (5)
                                        ▼ │
                                  OPERATION_ENABLED ──quick stop 0x02 (11)──► QUICK_STOP_ACTIVE
                                                                  (ramp to rest, then (12) to
                                                                   SWITCH_ON_DISABLED)

Process data (the PDO mapping the controller writes at start-up, ``PDO_LAYOUT``):

- RPDO1 (controller → drive): controlword 0x6040 (u16) + target velocity 0x60FF (i32), 6 bytes;
- TPDO1 (drive → controller): statusword 0x6041 (u16) + position actual 0x6064 (i32), 6 bytes;
- TPDO2 (drive → controller): velocity actual 0x606C (i32), 4 bytes, plus the drive's analogue
  input 0x2400:01 (i16) when the force sensor is wired to that drive, 6 bytes;
- the force node's TPDO1: analogue input process value 0x7130:01 (i16, CiA 404 style), 2 bytes.

All PDOs use transmission type 1 (synchronous, every SYNC).
"""

from __future__ import annotations

import struct
from enum import IntEnum, IntFlag
from typing import Final

__all__ = [
    "CONTROLWORD_FOR",
    "EMCY_TEXTS",
    "Command",
    "Emergency",
    "OperationMode",
    "PowerState",
    "Statusword",
    "controlword_command",
    "controlword_toward_enabled",
    "decode_emcy",
    "decode_rpdo",
    "decode_tpdo_position",
    "decode_tpdo_velocity",
    "emcy_text",
    "encode_emcy",
    "encode_rpdo",
    "encode_tpdo_position",
    "encode_tpdo_velocity",
    "next_power_state",
    "power_state",
]


class OperationMode(IntEnum):
    """Modes of operation (0x6060, echoed in 0x6061)."""

    PROFILE_VELOCITY = 3
    HOMING = 6
    CYCLIC_SYNC_VELOCITY = 9


class Statusword(IntFlag):
    """Bits of the statusword 0x6041."""

    READY_TO_SWITCH_ON = 1 << 0
    SWITCHED_ON = 1 << 1
    OPERATION_ENABLED = 1 << 2
    FAULT = 1 << 3
    VOLTAGE_ENABLED = 1 << 4
    """The power stage has its supply: off when the hard-wired stop (STO) removed it."""
    QUICK_STOP = 1 << 5
    """Active low: 0 while a quick stop is active."""
    SWITCH_ON_DISABLED = 1 << 6
    WARNING = 1 << 7
    REMOTE = 1 << 9
    TARGET_REACHED = 1 << 10
    INTERNAL_LIMIT = 1 << 11
    """A software position limit (0x607D) or a limit switch is active."""
    HOMING_ATTAINED = 1 << 12
    """Mode 6: homing completed (in CSV mode: the drive follows the target)."""
    HOMING_ERROR = 1 << 13


class PowerState(IntEnum):
    """The CiA 402 power states."""

    NOT_READY_TO_SWITCH_ON = 0
    SWITCH_ON_DISABLED = 1
    READY_TO_SWITCH_ON = 2
    SWITCHED_ON = 3
    OPERATION_ENABLED = 4
    QUICK_STOP_ACTIVE = 5
    FAULT_REACTION_ACTIVE = 6
    FAULT = 7


_STATE_PATTERNS: Final = (
    # (mask, value, state), CiA 402-2 table 30
    (0x4F, 0x00, PowerState.NOT_READY_TO_SWITCH_ON),
    (0x4F, 0x40, PowerState.SWITCH_ON_DISABLED),
    (0x6F, 0x21, PowerState.READY_TO_SWITCH_ON),
    (0x6F, 0x23, PowerState.SWITCHED_ON),
    (0x6F, 0x27, PowerState.OPERATION_ENABLED),
    (0x6F, 0x07, PowerState.QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, PowerState.FAULT_REACTION_ACTIVE),
    (0x4F, 0x08, PowerState.FAULT),
)

STATE_BITS: Final[dict[PowerState, int]] = {
    PowerState.NOT_READY_TO_SWITCH_ON: 0x00,
    PowerState.SWITCH_ON_DISABLED: 0x40,
    PowerState.READY_TO_SWITCH_ON: 0x21,
    PowerState.SWITCHED_ON: 0x23,
    PowerState.OPERATION_ENABLED: 0x27,
    PowerState.QUICK_STOP_ACTIVE: 0x07,
    PowerState.FAULT_REACTION_ACTIVE: 0x0F,
    PowerState.FAULT: 0x08,
}
"""The statusword bits 0–3, 5 and 6 that a drive reports in each state."""


def power_state(statusword: int) -> PowerState | None:
    """The power state a statusword reports, or None for a pattern CiA 402 does not define."""
    for mask, value, state in _STATE_PATTERNS:
        if statusword & mask == value:
            return state
    return None


class Command(IntEnum):
    """Device control commands (controlword bits 0–3 and 7)."""

    SHUTDOWN = 0
    SWITCH_ON = 1
    ENABLE_OPERATION = 2
    DISABLE_VOLTAGE = 3
    QUICK_STOP = 4
    DISABLE_OPERATION = 5
    FAULT_RESET = 6


CONTROLWORD_FOR: Final[dict[Command, int]] = {
    Command.SHUTDOWN: 0x0006,
    Command.SWITCH_ON: 0x0007,
    Command.ENABLE_OPERATION: 0x000F,
    Command.DISABLE_VOLTAGE: 0x0000,
    Command.QUICK_STOP: 0x0002,
    Command.DISABLE_OPERATION: 0x0007,
    Command.FAULT_RESET: 0x0080,
}
"""The controlword the controller sends for each command (bit 4, homing start, is added
separately in mode 6)."""

CONTROLWORD_HOMING_START: Final = 0x0010
"""Controlword bit 4: in homing mode (6), a rising edge starts homing."""


def controlword_command(controlword: int, previous: int) -> Command | None:
    """The command a controlword gives, given the one before it (fault reset is an edge).

    Returns None for bit patterns that command nothing (CiA 402-2 table 28 leaves them
    undefined). Switch on and disable operation share a pattern (0x07): which one it is follows
    from the state it reaches.
    """
    if controlword & 0x80:
        return Command.FAULT_RESET if not previous & 0x80 else None
    if controlword & 0x02 == 0:
        return Command.DISABLE_VOLTAGE
    if controlword & 0x06 == 0x02:
        return Command.QUICK_STOP
    low = controlword & 0x0F
    if low in (0x06, 0x0E):
        return Command.SHUTDOWN
    if low == 0x07:
        return Command.SWITCH_ON
    if low == 0x0F:
        return Command.ENABLE_OPERATION
    return None


def next_power_state(state: PowerState, command: Command | None) -> PowerState:
    """The state a drive goes to when it receives ``command`` in ``state`` (CiA 402-2
    transitions 2–12 and 15; faults (13, 14) and the end of a quick stop are the drive's own)."""
    if command is None:
        return state
    if state is PowerState.FAULT:
        return PowerState.SWITCH_ON_DISABLED if command is Command.FAULT_RESET else state
    if state in (PowerState.NOT_READY_TO_SWITCH_ON, PowerState.FAULT_REACTION_ACTIVE):
        return state
    if command is Command.DISABLE_VOLTAGE:
        return PowerState.SWITCH_ON_DISABLED
    if state is PowerState.QUICK_STOP_ACTIVE:
        return state
    if command is Command.QUICK_STOP:
        if state is PowerState.OPERATION_ENABLED:
            return PowerState.QUICK_STOP_ACTIVE
        return PowerState.SWITCH_ON_DISABLED
    if command is Command.SHUTDOWN:
        return PowerState.READY_TO_SWITCH_ON  # transitions 2, 6 and 8
    if command in (Command.SWITCH_ON, Command.DISABLE_OPERATION):
        if state in (PowerState.READY_TO_SWITCH_ON, PowerState.OPERATION_ENABLED):
            return PowerState.SWITCHED_ON
        return state
    if command is Command.ENABLE_OPERATION:
        if state is PowerState.SWITCHED_ON:
            return PowerState.OPERATION_ENABLED
        return state
    return state


def controlword_toward_enabled(state: PowerState | None) -> int:
    """The controlword that takes a drive one step toward OPERATION_ENABLED.

    From FAULT it is the fault reset (0x80); the reset acts on the rising edge of bit 7, so a
    caller that sent it without effect sends 0x00 once before trying again.
    """
    if state is PowerState.FAULT:
        return CONTROLWORD_FOR[Command.FAULT_RESET]
    if state in (
        None,
        PowerState.NOT_READY_TO_SWITCH_ON,
        PowerState.FAULT_REACTION_ACTIVE,
        PowerState.QUICK_STOP_ACTIVE,
    ):
        return CONTROLWORD_FOR[Command.DISABLE_VOLTAGE]
    if state is PowerState.SWITCH_ON_DISABLED:
        return CONTROLWORD_FOR[Command.SHUTDOWN]
    if state is PowerState.READY_TO_SWITCH_ON:
        return CONTROLWORD_FOR[Command.SWITCH_ON]
    return CONTROLWORD_FOR[Command.ENABLE_OPERATION]


# -- process data ------------------------------------------------------------------------------

_RPDO: Final = struct.Struct("<Hi")
_TPDO_POSITION: Final = struct.Struct("<Hi")
_TPDO_VELOCITY: Final = struct.Struct("<i")
_TPDO_VELOCITY_AI: Final = struct.Struct("<ih")
_I16: Final = struct.Struct("<h")

INT32_MIN: Final = -(2**31)
INT32_MAX: Final = 2**31 - 1
INT16_MIN: Final = -(2**15)
INT16_MAX: Final = 2**15 - 1


class PdoError(ValueError):
    """Process data that does not fit its mapping (a length or a range)."""


def encode_rpdo(controlword: int, target_velocity: int) -> bytes:
    """RPDO1: controlword (u16) and target velocity (i32, drive units), little-endian.

    Raises ``PdoError`` when a value is outside its type's range."""
    if not 0 <= controlword <= 0xFFFF:
        raise PdoError(f"controlword {controlword} is outside 0..0xFFFF")
    if not INT32_MIN <= target_velocity <= INT32_MAX:
        raise PdoError(f"target velocity {target_velocity} counts/s is outside int32")
    return _RPDO.pack(controlword, target_velocity)


def decode_rpdo(data: bytes) -> tuple[int, int]:
    """(controlword, target velocity) of an RPDO1 payload. Raises ``PdoError`` for a length
    other than 6."""
    if len(data) != _RPDO.size:
        raise PdoError(f"RPDO of {len(data)} bytes, {_RPDO.size} expected")
    controlword, velocity = _RPDO.unpack(data)
    return int(controlword), int(velocity)


def encode_tpdo_position(statusword: int, position: int) -> bytes:
    """TPDO1: statusword (u16) and position actual (i32 counts)."""
    if not INT32_MIN <= position <= INT32_MAX:
        raise PdoError(f"position {position} counts is outside int32")
    return _TPDO_POSITION.pack(statusword & 0xFFFF, position)


def decode_tpdo_position(data: bytes) -> tuple[int, int]:
    """(statusword, position actual counts) of a TPDO1 payload; ``PdoError`` for a bad length."""
    if len(data) != _TPDO_POSITION.size:
        raise PdoError(f"TPDO1 of {len(data)} bytes, {_TPDO_POSITION.size} expected")
    statusword, position = _TPDO_POSITION.unpack(data)
    return int(statusword), int(position)


def encode_tpdo_velocity(velocity: int, analogue_input: int | None = None) -> bytes:
    """TPDO2: velocity actual (i32 counts/s), then the analogue input (i16) if mapped."""
    if not INT32_MIN <= velocity <= INT32_MAX:
        raise PdoError(f"velocity {velocity} counts/s is outside int32")
    if analogue_input is None:
        return _TPDO_VELOCITY.pack(velocity)
    return _TPDO_VELOCITY_AI.pack(velocity, clamp_i16(analogue_input))


def decode_tpdo_velocity(data: bytes) -> tuple[int, int | None]:
    """(velocity actual counts/s, analogue input or None) of a TPDO2 payload of 4 or 6 bytes."""
    if len(data) == _TPDO_VELOCITY.size:
        return int(_TPDO_VELOCITY.unpack(data)[0]), None
    if len(data) == _TPDO_VELOCITY_AI.size:
        velocity, analogue = _TPDO_VELOCITY_AI.unpack(data)
        return int(velocity), int(analogue)
    raise PdoError(f"TPDO2 of {len(data)} bytes, 4 or 6 expected")


def clamp_i16(value: int) -> int:
    """``value`` clipped to the int16 range (an analogue input saturates, it does not wrap)."""
    return INT16_MAX if value > INT16_MAX else (INT16_MIN if value < INT16_MIN else value)


def encode_analogue(value: int) -> bytes:
    """The force node's TPDO: analogue input process value 0x7130:01 (i16, saturating)."""
    return _I16.pack(clamp_i16(value))


def decode_analogue(data: bytes) -> int:
    """The analogue input value of the force node's 2-byte TPDO; ``PdoError`` otherwise."""
    if len(data) != _I16.size:
        raise PdoError(f"analogue input TPDO of {len(data)} bytes, 2 expected")
    return int(_I16.unpack(data)[0])


# -- emergencies -------------------------------------------------------------------------------

_EMCY: Final = struct.Struct("<HB5s")

EMCY_TEXTS: Final[dict[int, str]] = {
    0x0000: "error reset or no error",
    0x1000: "generic error",
    0x2310: "continuous over-current (device output side)",
    0x2320: "short circuit or earth leakage (device output side)",
    0x3210: "DC link over-voltage",
    0x3220: "DC link under-voltage",
    0x4210: "excess temperature (device)",
    0x4310: "excess temperature (drive)",
    0x5441: "safe torque off (STO) input open",
    0x6010: "software reset (watchdog)",
    0x7121: "motor blocked",
    0x7305: "incremental encoder 1 broken",
    0x8110: "CAN overrun (objects lost)",
    0x8120: "CAN in error passive mode",
    0x8130: "life guard or heartbeat error",
    0x8140: "recovered from bus off",
    0x8210: "PDO not processed due to length error",
    0x8250: "RPDO timeout",
    0x8611: "following error",
    0x8612: "reference limit (software position limit)",
    0xFF00: "device-specific error",
}
"""Plain texts of the emergency error codes (CiA 301 table 21, CiA 402-2 annex) that the drives
and the simulator send; other codes fall back to their class (``emcy_text``)."""

_EMCY_CLASSES: Final = (
    (0xFF00, 0x1000, "generic error"),
    (0xF000, 0x2000, "current"),
    (0xF000, 0x3000, "voltage"),
    (0xF000, 0x4000, "temperature"),
    (0xFF00, 0x5000, "device hardware"),
    (0xF000, 0x6000, "device software"),
    (0xFF00, 0x7000, "additional modules"),
    (0xF000, 0x8000, "monitoring"),
    (0xFF00, 0x9000, "external error"),
    (0xFF00, 0xF000, "additional functions"),
    (0xFF00, 0xFF00, "device-specific error"),
)


def emcy_text(code: int) -> str:
    """A plain text for an emergency error code: its own text or that of its class."""
    text = EMCY_TEXTS.get(code)
    if text is not None:
        return text
    for mask, value, name in _EMCY_CLASSES:
        if code & mask == value:
            return f"{name} (code 0x{code:04X})"
    return f"unknown error (code 0x{code:04X})"


class Emergency:
    """One emergency message: error code, error register (0x1001) and 5 vendor bytes."""

    __slots__ = ("code", "register", "vendor")

    def __init__(self, code: int, register: int, vendor: bytes = b"") -> None:
        self.code = code
        self.register = register
        self.vendor = vendor

    @property
    def is_reset(self) -> bool:
        """An "error reset / no error" message: the drive's errors are gone."""
        return self.code & 0xFF00 == 0

    @property
    def text(self) -> str:
        return emcy_text(self.code)

    def __repr__(self) -> str:
        return f"Emergency(0x{self.code:04X}, register 0x{self.register:02X}: {self.text})"


def encode_emcy(code: int, register: int, vendor: bytes = b"") -> bytes:
    """An EMCY payload: code (u16), error register (u8), vendor data (5 bytes, zero-padded)."""
    if not 0 <= code <= 0xFFFF or not 0 <= register <= 0xFF or len(vendor) > 5:
        raise PdoError(f"bad emergency code 0x{code:X}, register 0x{register:X} or vendor data")
    return _EMCY.pack(code, register, vendor.ljust(5, b"\0"))


def decode_emcy(data: bytes) -> Emergency:
    """The emergency of an 8-byte EMCY payload; ``PdoError`` for another length."""
    if len(data) != _EMCY.size:
        raise PdoError(f"EMCY of {len(data)} bytes, 8 expected")
    code, register, vendor = _EMCY.unpack(bytes(data))
    return Emergency(int(code), int(register), bytes(vendor))
