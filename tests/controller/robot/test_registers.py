"""Byte-exact tests of the register map: every expected word below is written out by hand."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from controller.robot import registers as r
from controller.robot.base import RobotError, RobotFlags
from controller.robot.registers import (
    ControlBits,
    DeviceState,
    DeviceStatus,
    DriverError,
    FaultKind,
    Injection,
)

# A hand-written input-register block and the state it stands for.
STATE_WORDS = [
    0x0100,  # map version 1.0
    0x0007,  # firmware build 7
    0x0001, 0x0002,  # device time 0x00010002 = 65538 µs
    0x0101,  # ENABLED | WATCHDOG_TRIPPED
    0x1234,  # heartbeat echo
    0xFFFF,  # force counter
    0x0032,  # watchdog 50 ms
    0x0001, 0x0000,  # force time 0x00010000 = 65536 µs
    0xFFFF, 0xFB2E,  # force -1234 counts = -12.34 N
    0x0006, 0x9528,  # length 1: 431400 counts = 431.4 mm
    0x0005, 0x91C8,  # length 2: 365000 counts = 365.0 mm
    0x0008, 0xC619,  # length 3: 575001 counts = 575.001 mm
    0x0000, 0x0001,  # velocity 1: +0.001 mm/s
    0xFFFF, 0xFFFF,  # velocity 2: -0.001 mm/s
    0x0000, 0x0000,  # velocity 3: 0
    0x0001, 0x86A0,  # applied 1: 100000 counts = 100 mm/s
    0xFFFE, 0x7960,  # applied 2: -100000 counts = -100 mm/s
    0x0000, 0x0000,  # applied 3: 0
]  # fmt: skip

STATE = DeviceState(
    map_version=0x0100,
    firmware_version=7,
    device_time_us=65538,
    status=DeviceStatus.ENABLED | DeviceStatus.WATCHDOG_TRIPPED,
    heartbeat_echo=0x1234,
    force_counter=0xFFFF,
    watchdog_ms=50,
    force_time_us=65536,
    force_n=-12.34,
    lengths_mm=(431.4, 365.0, 575.001),
    velocities_mm_s=(0.001, -0.001, 0.0),
    applied_mm_s=(100.0, -100.0, 0.0),
)


def test_driver_error_is_a_robot_error() -> None:
    assert issubclass(DriverError, RobotError)


def test_map_layout_is_contiguous_and_in_range() -> None:
    assert len(STATE_WORDS) == r.STATE_COUNT
    assert r.InputRegister.APPLIED_3 + 2 == r.STATE_ADDRESS + r.STATE_COUNT
    assert r.HoldingRegister.VELOCITY_COMMAND_3 + 2 == r.COMMAND_ADDRESS + r.COMMAND_COUNT
    assert r.InjectRegister.FAULT_DURATION_MS + 2 == r.InjectRegister.FAULT_KIND + r.FAULT_COUNT
    assert r.InjectRegister.PLACE + r.PLACE_COUNT - 1 == 0x0211


# --- velocity command ---------------------------------------------------------------------


def test_encode_velocity_command_positive_negative_zero() -> None:
    words = r.encode_velocity_command((1.0, -1.0, 0.0), heartbeat=1)
    assert words == [0x0001, 0x0000, 0x03E8, 0xFFFF, 0xFC18, 0x0000, 0x0000]


def test_encode_velocity_command_multi_word_values() -> None:
    words = r.encode_velocity_command((70.0, -250.5, 0.001), heartbeat=0xFFFF)
    assert words == [0xFFFF, 0x0001, 0x1170, 0xFFFC, 0x2D7C, 0x0000, 0x0001]


def test_encode_velocity_command_int32_limits() -> None:
    words = r.encode_velocity_command((2147483.647, -2147483.648, 0.0), heartbeat=2)
    assert words == [0x0002, 0x7FFF, 0xFFFF, 0x8000, 0x0000, 0x0000, 0x0000]


def test_encode_rounds_to_nearest_ties_away_from_zero() -> None:
    # 0.0625 mm/s is exactly 62.5 counts: round-half-even would give 62, the firmware rule 63.
    words = r.encode_velocity_command((0.0625, -0.0625, 0.0006), heartbeat=3)
    assert words == [0x0003, 0x0000, 0x003F, 0xFFFF, 0xFFC1, 0x0000, 0x0001]
    words = r.encode_velocity_command((0.0004, -0.0004, -0.0006), heartbeat=3)
    assert words == [0x0003, 0x0000, 0x0000, 0x0000, 0x0000, 0xFFFF, 0xFFFF]


@pytest.mark.parametrize("value", [2147483.6475, -2147483.6495, 1e12, -1e12])
def test_encode_out_of_range_raises_naming_the_field(value: float) -> None:
    with pytest.raises(DriverError, match=r"velocity_command_mm_s\[2\].*outside the register"):
        r.encode_velocity_command((0.0, value, 0.0), heartbeat=1)


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_encode_non_finite_raises(value: float) -> None:
    with pytest.raises(DriverError, match=r"velocity_command_mm_s\[3\].*not a finite"):
        r.encode_velocity_command((0.0, 0.0, value), heartbeat=1)


@pytest.mark.parametrize("heartbeat", [0, -1, 0x10000])
def test_encode_rejects_invalid_heartbeat(heartbeat: int) -> None:
    with pytest.raises(DriverError, match="heartbeat"):
        r.encode_velocity_command((0.0, 0.0, 0.0), heartbeat=heartbeat)


def test_next_heartbeat_wraps_past_zero() -> None:
    assert r.next_heartbeat(1) == 2
    assert r.next_heartbeat(0xFFFE) == 0xFFFF
    assert r.next_heartbeat(0xFFFF) == 1


def test_decode_velocity_command_is_the_inverse() -> None:
    command = r.decode_velocity_command([0xFFFF, 0x0001, 0x1170, 0xFFFC, 0x2D7C, 0x0000, 0x0001])
    assert command.heartbeat == 0xFFFF
    assert command.velocities_mm_s == (70.0, -250.5, 0.001)


def test_decode_velocity_command_rejects_bad_blocks() -> None:
    with pytest.raises(DriverError, match="expected 7 registers, got 6"):
        r.decode_velocity_command([1, 0, 0, 0, 0, 0])
    with pytest.raises(DriverError, match="heartbeat"):
        r.decode_velocity_command([0, 0, 0, 0, 0, 0, 0])
    with pytest.raises(DriverError, match="register 3 holds 65536"):
        r.decode_velocity_command([1, 0, 0, 0x10000, 0, 0, 0])


@given(
    st.tuples(*[st.integers(r.INT32_MIN, r.INT32_MAX)] * 3),
    st.integers(1, 0xFFFF),
)
def test_velocity_command_round_trip_on_counts(counts: tuple[int, int, int], hb: int) -> None:
    velocities = (counts[0] / 1000, counts[1] / 1000, counts[2] / 1000)
    words = r.encode_velocity_command(velocities, hb)
    assert all(0 <= w <= 0xFFFF for w in words)
    decoded = r.decode_velocity_command(words)
    assert decoded.heartbeat == hb
    assert tuple(round(v * 1000) for v in decoded.velocities_mm_s) == counts


# --- state block --------------------------------------------------------------------------


def test_decode_state_hand_written_block() -> None:
    assert r.decode_state(STATE_WORDS) == STATE


def test_encode_state_hand_written_block() -> None:
    assert r.encode_state(STATE) == STATE_WORDS


def test_decode_state_unsigned_extremes() -> None:
    words = list(STATE_WORDS)
    words[2:4] = [0xFFFF, 0xFFFF]
    words[8:10] = [0x8000, 0x0000]
    state = r.decode_state(words)
    assert state.device_time_us == 0xFFFFFFFF
    assert state.force_time_us == 0x80000000


def test_decode_state_rejects_wrong_size_and_bad_words() -> None:
    with pytest.raises(DriverError, match="expected 30 registers, got 29"):
        r.decode_state(STATE_WORDS[:-1])
    bad = list(STATE_WORDS)
    bad[12] = -1
    with pytest.raises(DriverError, match="register 12 holds -1"):
        r.decode_state(bad)


def test_decode_state_rejects_other_major_version() -> None:
    words = list(STATE_WORDS)
    words[0] = 0x0201
    with pytest.raises(DriverError, match=r"map_version: device speaks register map 2\.1"):
        r.decode_state(words)
    words[0] = 0x01FF  # a newer minor version stays compatible
    assert r.decode_state(words).map_version == 0x01FF


def test_decode_state_rejects_undefined_status_bits() -> None:
    words = list(STATE_WORDS)
    words[4] = 0x8001
    with pytest.raises(DriverError, match="status: 0x8001"):
        r.decode_state(words)


def test_encode_state_rejects_values_that_do_not_fit() -> None:
    from dataclasses import replace

    with pytest.raises(DriverError, match="device_time_us"):
        r.encode_state(replace(STATE, device_time_us=1 << 32))
    with pytest.raises(DriverError, match="heartbeat_echo"):
        r.encode_state(replace(STATE, heartbeat_echo=0x10000))
    with pytest.raises(DriverError, match="force_n"):
        r.encode_state(replace(STATE, force_n=math.nan))
    with pytest.raises(DriverError, match=r"lengths_mm\[1\]"):
        r.encode_state(replace(STATE, lengths_mm=(3e6, 0.0, 0.0)))


# --- control, watchdog, injection ---------------------------------------------------------


def test_encode_control_words() -> None:
    assert r.encode_control(ControlBits.ENABLE) == 0x0001
    assert r.encode_control(ControlBits.DISABLE) == 0x0002
    assert r.encode_control(ControlBits.ESTOP) == 0x0004
    assert r.encode_control(ControlBits.FAULT_RESET | ControlBits.ENABLE) == 0x0009


def test_control_rejects_empty_and_undefined_bits() -> None:
    with pytest.raises(DriverError, match="control"):
        r.encode_control(ControlBits(0))
    with pytest.raises(DriverError, match="control: 0x0010"):
        r.decode_control(0x0010)
    assert r.decode_control(0x000C) == ControlBits.ESTOP | ControlBits.FAULT_RESET


def test_watchdog_range() -> None:
    assert r.encode_watchdog_ms(5) == 5
    assert r.encode_watchdog_ms(1000) == 1000
    for bad in (4, 1001, 0):
        with pytest.raises(DriverError, match="watchdog_ms"):
            r.encode_watchdog_ms(bad)


def test_injection_words() -> None:
    overrun = Injection(
        FaultKind.STROKE_OVERRUN, actuator=2, value=50.0, overshoot_mm=5.0, end="max",
        duration_s=1.5,
    )  # fmt: skip
    words = [0x0008, 0x0002, 0x0000, 0xC350, 0x0000, 0x1388, 0x0001, 0x0000, 0x05DC]
    assert r.encode_injection(overrun) == words
    assert r.decode_injection(words) == overrun
    spike = Injection(FaultKind.FORCE_SPIKE, value=280.0)
    assert r.encode_injection(spike) == [0x0003, 0, 0x0000, 0x6D60, 0, 0, 0x0001, 0, 0]
    assert r.decode_injection([0x0003, 0, 0x0000, 0x6D60, 0, 0, 0x0001, 0, 0]) == spike
    runaway = Injection(FaultKind.ACTUATOR_RUNAWAY, actuator=1, value=-50.0, end="min")
    assert r.encode_injection(runaway) == [0x0007, 1, 0xFFFF, 0x3CB0, 0, 0, 0, 0, 0]


def test_injection_rejects_bad_fields() -> None:
    with pytest.raises(DriverError, match="fault actuator"):
        r.encode_injection(Injection(FaultKind.ACTUATOR_STALL, actuator=4))
    with pytest.raises(DriverError, match="fault duration_s"):
        r.encode_injection(Injection(FaultKind.COMM_TIMEOUT, duration_s=0.0001))
    with pytest.raises(DriverError, match="fault kind: 12"):
        r.decode_injection([12, 0, 0, 0, 0, 0, 0, 0, 0])
    with pytest.raises(DriverError, match="fault actuator: 4"):
        r.decode_injection([6, 4, 0, 0, 0, 0, 0, 0, 0])
    with pytest.raises(DriverError, match="fault end: 2"):
        r.decode_injection([8, 1, 0, 0, 0, 0, 2, 0, 0])


def test_invalid_readings_decode_as_nan_and_encode_as_zero() -> None:
    words = list(STATE_WORDS)
    words[4] = 0x0001 | 0x0800 | 0x2000  # ENABLED | FORCE_INVALID | POSITION2_INVALID
    state = r.decode_state(words)
    assert math.isnan(state.force_n)
    assert state.lengths_mm[0] == 431.4 and math.isnan(state.lengths_mm[1])
    assert state.lengths_mm[2] == 575.001
    encoded = r.encode_state(state)
    assert encoded[10:12] == [0, 0]  # force register
    assert encoded[14:16] == [0, 0]  # length 2 register
    assert encoded[12:14] == [0x0006, 0x9528]
    assert r.status_to_flags(state.status) == RobotFlags.ENABLED


def test_force_and_point_words() -> None:
    assert r.encode_force(-12.34) == [0xFFFF, 0xFB2E]
    assert r.encode_force(300.0) == [0x0000, 0x7530]
    assert r.decode_force([0x0000, 0x7530]) == 300.0
    assert r.encode_point((0.0, -670.0, 470.0)) == [
        0x0000, 0x0000,  # 0
        0xFFF5, 0xC6D0,  # -670000
        0x0007, 0x2BF0,  # 470000
    ]  # fmt: skip
    assert r.decode_point([0x0000, 0x0000, 0xFFF5, 0xC6D0, 0x0007, 0x2BF0]) == (
        0.0,
        -670.0,
        470.0,
    )


@given(st.integers(r.INT32_MIN, r.INT32_MAX))
def test_int32_words_round_trip(value: int) -> None:
    high, low = r.int32_to_words(value, "x")
    assert 0 <= high <= 0xFFFF and 0 <= low <= 0xFFFF
    assert r.words_to_int32(high, low) == value


def test_int32_words_reject_overflow() -> None:
    with pytest.raises(DriverError, match="x: 2147483648 does not fit in int32"):
        r.int32_to_words(1 << 31, "x")
    with pytest.raises(DriverError, match="does not fit in uint32"):
        r.uint32_to_words(-1, "t")


def test_status_to_flags() -> None:
    S, F = DeviceStatus, RobotFlags
    assert r.status_to_flags(S(0)) == F.NONE
    assert r.status_to_flags(S.ENABLED | S.SIMULATED) == F.ENABLED | F.SIMULATED
    assert r.status_to_flags(S.ESTOP_INPUT) == F.ESTOP_INPUT
    assert r.status_to_flags(S.ESTOP_LATCHED | S.BRAKE_ENGAGED) == F.ESTOP_INPUT | F.BRAKE_ENGAGED
    for drive in (S.DRIVE1_FAULT, S.DRIVE2_FAULT, S.DRIVE3_FAULT):
        assert r.status_to_flags(drive) == F.DRIVE_FAULT
    assert r.status_to_flags(S.FORCE_SATURATED | S.STROKE_LIMIT) == (
        F.FORCE_SATURATED | F.STROKE_LIMIT
    )
    assert r.status_to_flags(S.WATCHDOG_TRIPPED) == F.COMM_FAULT


def test_write_register_frame_bytes() -> None:
    frame = r.encode_write_register_adu(0x0102, 1, 0x0100, 0x0004)
    assert frame == bytes.fromhex("0102 0000 0006 01 06 0100 0004")
    assert r.encode_write_register_adu(0xFFFF, 0xFF, 0xFFFF, 0) == bytes.fromhex(
        "FFFF 0000 0006 FF 06 FFFF 0000"
    )
    with pytest.raises(DriverError, match="unit_id: 256"):
        r.encode_write_register_adu(1, 256, 0x0100, 4)
    with pytest.raises(DriverError, match="value: 65536"):
        r.encode_write_register_adu(1, 1, 0x0100, 0x10000)


def test_write_register_reply_check() -> None:
    frame = bytes.fromhex("0102 0000 0006 01 06 0100 0004")
    r.check_write_register_reply(frame, frame)
    with pytest.raises(DriverError, match="Modbus exception 2"):
        r.check_write_register_reply(frame, bytes.fromhex("0102 0000 0003 01 86 02"))
    with pytest.raises(DriverError, match="unexpected answer"):
        r.check_write_register_reply(frame, bytes.fromhex("0103 0000 0006 01 06 0100 0004"))
