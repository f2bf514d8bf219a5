"""Modbus TCP framing for the pipelined driver, byte for byte, and the transaction-id matching
of ``ModbusLink`` against a scripted server that answers out of order, late or with errors."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator, Callable

import pytest

from controller.robot import mbap
from controller.robot.base import CommTimeout
from controller.robot.modbus_link import ModbusLink
from controller.robot.registers import DriverError

# --- pure framing ------------------------------------------------------------------------------


def test_read_input_registers_frame() -> None:
    frame, expected = mbap.encode_read_input_registers(0x1234, 1, 0, 30)
    assert frame.hex() == "12340000000601040000001e"
    assert expected == mbap.Expected(mbap.READ_INPUT_REGISTERS, 0, 30)


def test_write_registers_frame_is_the_register_map_example() -> None:
    words = [0xFFFF, 0x0001, 0x1170, 0xFFFC, 0x2D7C, 0x0000, 0x0001]
    frame, expected = mbap.encode_write_registers(7, 1, 0x0101, words)
    # docs/register-map.md: PDU 10 0101 0007 0E FFFF 0001 1170 FFFC 2D7C 0000 0001
    assert frame.hex() == "0007000000150110010100070e" + ("ffff00011170fffc2d7c00000001")
    assert expected == mbap.Expected(mbap.WRITE_REGISTERS, 0x0101, 7)


def test_write_register_frame() -> None:
    frame, expected = mbap.encode_write_register(2, 9, 0x0100, 0x0009)
    assert frame.hex() == "000200000006090601000009"
    assert expected == mbap.Expected(mbap.WRITE_REGISTER, 0x0100, 0x0009)


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: mbap.encode_read_input_registers(70000, 1, 0, 30), "transaction_id"),
        (lambda: mbap.encode_read_input_registers(1, 256, 0, 30), "unit_id"),
        (lambda: mbap.encode_read_input_registers(1, 1, 0, 126), "count"),
        (lambda: mbap.encode_write_registers(1, 1, 0, []), "count"),
        (lambda: mbap.encode_write_registers(1, 1, 0, [0x10000]), r"words\[0\]"),
    ],
)
def test_fields_out_of_range_are_named(call: Callable[[], object], message: str) -> None:
    with pytest.raises(DriverError, match=message):
        call()


def test_split_frames_keeps_an_incomplete_tail() -> None:
    one = bytes.fromhex("000100000006010600010002")
    two = bytes.fromhex("0002000000050104020007")
    frames, used = mbap.split_frames(one + two + two[:5])
    assert frames == [one, two]
    assert used == len(one) + len(two)
    assert mbap.split_frames(two[:6]) == ([], 0)


def test_split_frames_refuses_a_stream_out_of_step() -> None:
    with pytest.raises(DriverError, match="malformed"):
        mbap.split_frames(bytes.fromhex("00010001000601060001"))  # protocol id 1


def test_decode_and_check_a_read_answer() -> None:
    reply = mbap.decode_reply(bytes.fromhex("0005000000070104040001ffff"))
    assert reply == mbap.Reply(5, 1, 4, None, (1, 0xFFFF), 0, 2)
    mbap.check_reply(reply, mbap.Expected(4, 0, 2), unit_id=1)
    with pytest.raises(DriverError, match="2 registers, 30 asked"):
        mbap.check_reply(reply, mbap.Expected(4, 0, 30), unit_id=1)
    with pytest.raises(DriverError, match="unit 1, unit 2 was asked"):
        mbap.check_reply(reply, mbap.Expected(4, 0, 2), unit_id=2)


def test_an_exception_answer_is_a_driver_error_naming_the_code() -> None:
    reply = mbap.decode_reply(bytes.fromhex("000300000003019003"))
    assert reply.exception_code == 3 and reply.function == mbap.WRITE_REGISTERS
    with pytest.raises(DriverError, match=r"exception 3 \(illegal data value\)"):
        mbap.check_reply(reply, mbap.Expected(mbap.WRITE_REGISTERS, 0x0101, 7), unit_id=1)


def test_a_write_answer_must_echo_the_write() -> None:
    reply = mbap.decode_reply(bytes.fromhex("000400000006011001010006"))
    with pytest.raises(DriverError, match="echoes 0x0101/6, 0x0101/7 was written"):
        mbap.check_reply(reply, mbap.Expected(mbap.WRITE_REGISTERS, 0x0101, 7), unit_id=1)


# --- ModbusLink against a scripted server ------------------------------------------------------


class ScriptedServer:
    """Collects request frames; the test decides when (and whether) each is answered."""

    def __init__(self) -> None:
        self.requests: asyncio.Queue[bytes] = asyncio.Queue()
        self.writer: asyncio.StreamWriter | None = None
        self.finished = asyncio.Event()

    async def handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.writer = writer
        try:
            while True:
                header = await reader.readexactly(6)
                body = await reader.readexactly(int.from_bytes(header[4:6], "big"))
                await self.requests.put(header + body)
        except (asyncio.IncompleteReadError, ConnectionError):
            pass
        finally:
            writer.close()
            self.finished.set()

    def read_answer(self, request: bytes, words: list[int]) -> None:
        data = bytes((4, 2 * len(words))) + b"".join(w.to_bytes(2, "big") for w in words)
        self._send(request, data)

    def exception_answer(self, request: bytes, code: int) -> None:
        self._send(request, bytes((request[7] | 0x80, code)))

    def _send(self, request: bytes, pdu: bytes) -> None:
        assert self.writer is not None
        length = (len(pdu) + 1).to_bytes(2, "big")
        self.writer.write(request[:4] + length + request[6:7] + pdu)


@pytest.fixture
async def served() -> AsyncIterator[tuple[ScriptedServer, ModbusLink]]:
    server = ScriptedServer()
    listener = await asyncio.start_server(server.handle, "127.0.0.1", 0)
    port = listener.sockets[0].getsockname()[1]
    link = ModbusLink("scripted", 1, 0.2, asyncio.get_running_loop().time)
    await link.open("127.0.0.1", port)
    try:
        yield server, link
    finally:
        link.close()
        await asyncio.wait_for(server.finished.wait(), 5.0)
        listener.close()
        await listener.wait_closed()


def read(link: ModbusLink, count: int, *, watched: bool = True) -> mbap.Expected:
    return link.send(
        "read", lambda tid: mbap.encode_read_input_registers(tid, 1, 0, count), watched=watched
    ).expected


async def test_answers_out_of_order_are_matched_by_transaction_id(
    served: tuple[ScriptedServer, ModbusLink],
) -> None:
    server, link = served
    first = link.send("first", lambda tid: mbap.encode_read_input_registers(tid, 1, 0, 1))
    second = link.send("second", lambda tid: mbap.encode_read_input_registers(tid, 1, 0, 1))
    request_1 = await server.requests.get()
    request_2 = await server.requests.get()
    server.read_answer(request_2, [222])
    server.read_answer(request_1, [111])
    assert (await link.wait(second)).registers == (222,)
    assert (await link.wait(first)).registers == (111,)
    assert link.in_flight == 0


async def test_a_late_answer_is_dropped_not_taken_for_the_next_request(
    served: tuple[ScriptedServer, ModbusLink],
) -> None:
    server, link = served
    slow = link.send("slow", lambda tid: mbap.encode_read_input_registers(tid, 1, 0, 1))
    request_slow = await server.requests.get()
    with pytest.raises(CommTimeout, match="slow: no answer from scripted within 200 ms"):
        await link.wait(slow)
    fresh = link.send("fresh", lambda tid: mbap.encode_read_input_registers(tid, 1, 0, 1))
    request_fresh = await server.requests.get()
    server.read_answer(request_slow, [1])  # after its request was given up
    server.read_answer(request_fresh, [2])
    assert (await link.wait(fresh)).registers == (2,)
    assert link.late_answers == 1


async def test_failures_of_unwatched_requests_are_collected(
    served: tuple[ScriptedServer, ModbusLink],
) -> None:
    server, link = served
    words = [1, 0, 0, 0, 0, 0, 0]
    refused = link.send(
        "command", lambda tid: mbap.encode_write_registers(tid, 1, 0x101, words), watched=False
    )
    unanswered = link.send(
        "command", lambda tid: mbap.encode_write_registers(tid, 1, 0x101, words), watched=False
    )
    server.exception_answer(await server.requests.get(), 3)
    await server.requests.get()  # never answered
    await refused.done.wait()
    assert [str(f) for f in link.take_failures()] == [
        "command: scripted answered Modbus exception 3 (illegal data value)"
    ]
    assert not unanswered.done.is_set()
    await asyncio.sleep(0.25)
    failures = link.take_failures()
    assert len(failures) == 1 and isinstance(failures[0], CommTimeout)
    assert link.take_failures() == []


async def test_a_lost_connection_fails_every_pending_request(
    served: tuple[ScriptedServer, ModbusLink],
) -> None:
    server, link = served
    pending = link.send("read", lambda tid: mbap.encode_read_input_registers(tid, 1, 0, 1))
    await server.requests.get()
    assert server.writer is not None
    server.writer.close()
    with pytest.raises(CommTimeout, match="connection closed"):
        await link.wait(pending)
    assert not link.connected
    with pytest.raises(CommTimeout, match="not connected"):
        read(link, 1)
