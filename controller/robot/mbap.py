"""Modbus TCP framing (MBAP) for the pipelined driver: pure functions, no I/O.

The driver keeps several requests in flight on one connection and tells their answers apart by
the MBAP transaction id, so it needs the frames themselves rather than a client library that
sends one request at a time. Every function here builds or parses bytes and fails loudly with
:class:`~controller.robot.registers.DriverError` naming the field.

A frame is the 7-byte MBAP header (transaction id, protocol id 0, length of what follows the
length field, unit id) followed by the PDU (function code, data). Only the three functions the
register map uses are built: 04 (read input registers), 06 (write one register) and 16 (write
registers); an answer with the function code's high bit set is a Modbus exception.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final

from controller.robot.registers import (
    MBAP_HEADER_BYTES,
    WORD_MAX,
    DriverError,
    encode_write_register_adu,
)

READ_INPUT_REGISTERS: Final = 0x04
WRITE_REGISTER: Final = 0x06
WRITE_REGISTERS: Final = 0x10
EXCEPTION_BIT: Final = 0x80

MAX_READ_COUNT: Final = 125
MAX_WRITE_COUNT: Final = 123
MAX_PDU_BYTES: Final = 253

EXCEPTION_TEXTS: Final = {
    1: "illegal function",
    2: "illegal data address",
    3: "illegal data value",
    4: "device failure",
    6: "device busy",
}


@dataclass(frozen=True, slots=True)
class Expected:
    """What a request's answer must be: its function code and, for a write, the address and
    the register count (16) or value (06) it echoes; for a read (04) the register count."""

    function: int
    address: int
    count: int


@dataclass(frozen=True, slots=True)
class Reply:
    """A parsed answer frame. ``registers`` holds the words of a read; ``exception_code`` is
    set (and ``registers`` empty) for a Modbus exception answer."""

    transaction_id: int
    unit_id: int
    function: int
    exception_code: int | None
    registers: tuple[int, ...]
    address: int
    count: int


def _check_field(name: str, value: int, high: int) -> None:
    if not 0 <= value <= high:
        raise DriverError(f"{name}: {value} is outside 0..{high}")


def _header(transaction_id: int, unit_id: int, pdu_bytes: int) -> bytes:
    _check_field("transaction_id", transaction_id, WORD_MAX)
    _check_field("unit_id", unit_id, 0xFF)
    length = pdu_bytes + 1
    return bytes(
        (transaction_id >> 8, transaction_id & 0xFF, 0, 0, length >> 8, length & 0xFF, unit_id)
    )


def encode_read_input_registers(
    transaction_id: int, unit_id: int, address: int, count: int
) -> tuple[bytes, Expected]:
    """A function-04 request frame and what its answer must be.

    Inputs: transaction id (0..65535), unit id (0..255), first address and register count
    (1..125). Raises DriverError for a field out of range.
    """
    _check_field("address", address, WORD_MAX)
    if not 1 <= count <= MAX_READ_COUNT:
        raise DriverError(f"count: {count} is outside 1..{MAX_READ_COUNT}")
    pdu = bytes((READ_INPUT_REGISTERS, address >> 8, address & 0xFF, count >> 8, count & 0xFF))
    return _header(transaction_id, unit_id, len(pdu)) + pdu, Expected(
        READ_INPUT_REGISTERS, address, count
    )


def encode_write_registers(
    transaction_id: int, unit_id: int, address: int, words: Sequence[int]
) -> tuple[bytes, Expected]:
    """A function-16 request frame writing ``words`` from ``address``, and its expected answer.

    Raises DriverError for a field out of range, a word that is not 16-bit, or 0 or more than
    123 words.
    """
    _check_field("address", address, WORD_MAX)
    count = len(words)
    if not 1 <= count <= MAX_WRITE_COUNT:
        raise DriverError(f"count: {count} is outside 1..{MAX_WRITE_COUNT}")
    data = bytearray((WRITE_REGISTERS, address >> 8, address & 0xFF, 0, count, 2 * count))
    for i, word in enumerate(words):
        _check_field(f"words[{i}]", word, WORD_MAX)
        data += bytes((word >> 8, word & 0xFF))
    return _header(transaction_id, unit_id, len(data)) + bytes(data), Expected(
        WRITE_REGISTERS, address, count
    )


def encode_write_register(
    transaction_id: int, unit_id: int, address: int, value: int
) -> tuple[bytes, Expected]:
    """A function-06 request frame and its expected answer (the echo of the request)."""
    frame = encode_write_register_adu(transaction_id, unit_id, address, value)
    return frame, Expected(WRITE_REGISTER, address, value)


def split_frames(buffer: bytes | bytearray) -> tuple[list[bytes], int]:
    """Cut the complete frames off the front of a received byte stream.

    Output: the frames and the number of bytes they used (the rest is an incomplete frame to
    keep). Raises DriverError for a header that cannot start a Modbus TCP frame (a protocol id
    other than 0, a length outside 2..254): the stream is out of step and the connection must
    be dropped.
    """
    frames: list[bytes] = []
    used = 0
    while len(buffer) - used >= MBAP_HEADER_BYTES:
        protocol = (buffer[used + 2] << 8) | buffer[used + 3]
        length = (buffer[used + 4] << 8) | buffer[used + 5]
        if protocol != 0 or not 2 <= length <= MAX_PDU_BYTES + 1:
            raise DriverError(f"malformed Modbus TCP header {bytes(buffer[used : used + 7]).hex()}")
        end = used + 6 + length
        if end > len(buffer):
            break
        frames.append(bytes(buffer[used:end]))
        used = end
    return frames, used


def decode_reply(frame: bytes) -> Reply:
    """Parse one answer frame (as cut by :func:`split_frames`).

    Raises DriverError for a frame too short for its function or a byte count that does not
    match its length.
    """
    if len(frame) < MBAP_HEADER_BYTES + 2:
        raise DriverError(f"answer too short: {frame.hex()}")
    transaction_id = (frame[0] << 8) | frame[1]
    unit_id = frame[6]
    function = frame[7]
    body = frame[8:]
    if function & EXCEPTION_BIT:
        return Reply(transaction_id, unit_id, function & ~EXCEPTION_BIT, body[0], (), 0, 0)
    if function == READ_INPUT_REGISTERS:
        byte_count = body[0]
        if byte_count % 2 or len(body) != 1 + byte_count:
            raise DriverError(f"read answer: byte count {byte_count} for {len(body) - 1} bytes")
        words = tuple((body[i] << 8) | body[i + 1] for i in range(1, 1 + byte_count, 2))
        return Reply(transaction_id, unit_id, function, None, words, 0, len(words))
    if function in (WRITE_REGISTER, WRITE_REGISTERS):
        if len(body) != 4:
            raise DriverError(f"write answer: {len(body)} data bytes, 4 expected")
        address = (body[0] << 8) | body[1]
        count = (body[2] << 8) | body[3]
        return Reply(transaction_id, unit_id, function, None, (), address, count)
    raise DriverError(f"answer with unexpected function code {function:#04x}")


def check_reply(reply: Reply, expected: Expected, unit_id: int) -> None:
    """Check an answer against its request; DriverError for a Modbus exception answer or an
    answer that does not belong to the request (another unit, function, address or count)."""
    if reply.unit_id != unit_id:
        raise DriverError(f"answer from unit {reply.unit_id}, unit {unit_id} was asked")
    if reply.function != expected.function:
        raise DriverError(
            f"answer with function {reply.function}, function {expected.function} was sent"
        )
    if reply.exception_code is not None:
        code = reply.exception_code
        raise DriverError(f"Modbus exception {code} ({EXCEPTION_TEXTS.get(code, 'unknown')})")
    if expected.function == READ_INPUT_REGISTERS:
        if reply.count != expected.count:
            raise DriverError(f"read answer: {reply.count} registers, {expected.count} asked")
    elif (reply.address, reply.count) != (expected.address, expected.count):
        raise DriverError(
            f"write answer echoes {reply.address:#06x}/{reply.count}, "
            f"{expected.address:#06x}/{expected.count} was written"
        )
