"""CiA 402 / CiA 301 encodings: the power state machine and the process data, byte for byte."""

from __future__ import annotations

import pytest

from controller.robot.cia402 import (
    CONTROLWORD_FOR,
    STATE_BITS,
    Command,
    PdoError,
    PowerState,
    controlword_command,
    controlword_toward_enabled,
    decode_analogue,
    decode_emcy,
    decode_rpdo,
    decode_tpdo_position,
    decode_tpdo_velocity,
    emcy_text,
    encode_analogue,
    encode_emcy,
    encode_rpdo,
    encode_tpdo_position,
    encode_tpdo_velocity,
    next_power_state,
    power_state,
)

S = PowerState
C = Command


@pytest.mark.parametrize(
    ("statusword", "state"),
    [
        (0x0000, S.NOT_READY_TO_SWITCH_ON),
        (0x0250, S.SWITCH_ON_DISABLED),  # + remote, voltage enabled
        (0x0231, S.READY_TO_SWITCH_ON),
        (0x0233, S.SWITCHED_ON),
        (0x1637, S.OPERATION_ENABLED),  # + target reached, CSV bit 12
        (0x0217, S.QUICK_STOP_ACTIVE),
        (0x021F, S.FAULT_REACTION_ACTIVE),
        (0x0218, S.FAULT),
    ],
)
def test_statusword_decodes_to_the_power_state(statusword: int, state: PowerState) -> None:
    assert power_state(statusword) is state
    assert power_state(STATE_BITS[state]) is state


def test_undefined_statusword_patterns_are_no_state() -> None:
    assert power_state(0x0001) is None  # ready to switch on without quick stop / SOD bits


@pytest.mark.parametrize(
    ("word", "previous", "command"),
    [
        (0x06, 0x00, C.SHUTDOWN),
        (0x07, 0x06, C.SWITCH_ON),
        (0x0F, 0x07, C.ENABLE_OPERATION),
        (0x1F, 0x0F, C.ENABLE_OPERATION),  # bit 4 (homing start) does not change the command
        (0x00, 0x0F, C.DISABLE_VOLTAGE),
        (0x02, 0x0F, C.QUICK_STOP),
        (0x80, 0x00, C.FAULT_RESET),
        (0x80, 0x80, None),  # the reset is an edge
    ],
)
def test_controlword_commands(word: int, previous: int, command: Command | None) -> None:
    assert controlword_command(word, previous) is command


def test_the_path_to_operation_enabled_and_back() -> None:
    state = S.SWITCH_ON_DISABLED
    visited = [state]
    previous = 0
    for _ in range(3):
        word = controlword_toward_enabled(state)
        state = next_power_state(state, controlword_command(word, previous))
        previous = word
        visited.append(state)
    assert visited == [S.SWITCH_ON_DISABLED, S.READY_TO_SWITCH_ON, S.SWITCHED_ON,
                       S.OPERATION_ENABLED]  # fmt: skip
    assert controlword_toward_enabled(state) == 0x0F  # stays enabled
    assert next_power_state(state, C.DISABLE_OPERATION) is S.SWITCHED_ON  # transition 5
    assert next_power_state(S.SWITCHED_ON, C.SHUTDOWN) is S.READY_TO_SWITCH_ON  # 6
    assert next_power_state(S.READY_TO_SWITCH_ON, C.DISABLE_VOLTAGE) is S.SWITCH_ON_DISABLED
    assert next_power_state(state, C.SHUTDOWN) is S.READY_TO_SWITCH_ON  # 8
    assert next_power_state(state, C.DISABLE_VOLTAGE) is S.SWITCH_ON_DISABLED  # 9
    assert next_power_state(state, C.QUICK_STOP) is S.QUICK_STOP_ACTIVE  # 11
    assert next_power_state(S.QUICK_STOP_ACTIVE, C.ENABLE_OPERATION) is S.QUICK_STOP_ACTIVE
    assert next_power_state(S.QUICK_STOP_ACTIVE, C.DISABLE_VOLTAGE) is S.SWITCH_ON_DISABLED
    assert next_power_state(S.SWITCHED_ON, C.QUICK_STOP) is S.SWITCH_ON_DISABLED  # 10
    # Enable operation straight from switch-on disabled is not a transition.
    assert next_power_state(S.SWITCH_ON_DISABLED, C.ENABLE_OPERATION) is S.SWITCH_ON_DISABLED


def test_a_fault_leaves_only_by_fault_reset() -> None:
    for command in Command:
        expected = S.SWITCH_ON_DISABLED if command is C.FAULT_RESET else S.FAULT
        assert next_power_state(S.FAULT, command) is expected
        assert next_power_state(S.FAULT_REACTION_ACTIVE, command) is S.FAULT_REACTION_ACTIVE
    assert controlword_toward_enabled(S.FAULT) == CONTROLWORD_FOR[C.FAULT_RESET]
    assert controlword_toward_enabled(S.QUICK_STOP_ACTIVE) == 0x00


def test_process_data_bytes() -> None:
    assert encode_rpdo(0x000F, -160_000) == bytes.fromhex("0f00008ffdff")
    assert decode_rpdo(bytes.fromhex("0f00008ffdff")) == (0x0F, -160_000)
    assert encode_tpdo_position(0x1637, 81_550) == bytes.fromhex("37168e3e0100")
    assert decode_tpdo_position(bytes.fromhex("37168e3e0100")) == (0x1637, 81_550)
    assert encode_tpdo_velocity(-1) == bytes.fromhex("ffffffff")
    assert encode_tpdo_velocity(10_000, -742) == bytes.fromhex("102700001afd")
    assert decode_tpdo_velocity(bytes.fromhex("102700001afd")) == (10_000, -742)
    assert decode_tpdo_velocity(bytes.fromhex("10270000")) == (10_000, None)
    assert encode_analogue(1234) == bytes.fromhex("d204")
    assert encode_analogue(100_000) == bytes.fromhex("ff7f")  # saturates, never wraps
    assert decode_analogue(bytes.fromhex("0080")) == -32768


def test_bad_process_data_is_refused() -> None:
    with pytest.raises(PdoError, match="int32"):
        encode_rpdo(0x0F, 2**31)
    with pytest.raises(PdoError, match="controlword"):
        encode_rpdo(0x10000, 0)
    with pytest.raises(PdoError, match="5 bytes"):
        decode_tpdo_position(b"\0" * 5)
    with pytest.raises(PdoError, match="4 or 6"):
        decode_tpdo_velocity(b"\0" * 5)


def test_emergency_messages() -> None:
    payload = encode_emcy(0x2310, 0x03, b"\x01")
    assert payload == bytes.fromhex("1023030100000000")
    emergency = decode_emcy(payload)
    assert (emergency.code, emergency.register, emergency.is_reset) == (0x2310, 0x03, False)
    assert emergency.text == "continuous over-current (device output side)"
    assert decode_emcy(encode_emcy(0, 0)).is_reset
    assert emcy_text(0x2399) == "current (code 0x2399)"
    assert emcy_text(0x8250) == "RPDO timeout"
    with pytest.raises(PdoError):
        decode_emcy(b"\0" * 7)
