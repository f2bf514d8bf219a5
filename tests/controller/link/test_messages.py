"""The robot-link messages: round trips, and refusals that name the problem."""

from __future__ import annotations

import json

import numpy as np
import pytest

from controller.fpvc import DEFAULT_PARAMS
from controller.link.messages import (
    MAX_MESSAGE_BYTES,
    Ack,
    LinkProtocolError,
    SetParams,
    Start,
    Telemetry,
    encode,
    parse_backend_message,
    parse_controller_message,
)
from controller.session import SessionSpec, TrajectorySpec
from controller.telemetry import COLUMN_NAMES, TELEMETRY_COLUMNS, TelemetryChunk


def make_chunk(n: int = 5, first_tick: int = 100) -> TelemetryChunk:
    arrays = {c.name: np.arange(n) + i for i, c in enumerate(TELEMETRY_COLUMNS)}
    arrays["tick"] = np.arange(first_tick, first_tick + n)
    return TelemetryChunk.from_arrays("42", 3, first_tick, arrays)


def test_telemetry_round_trip_preserves_every_column_byte_for_byte() -> None:
    chunk = make_chunk()
    message = parse_controller_message(encode(Telemetry.from_chunk(chunk)))
    assert isinstance(message, Telemetry)
    back = message.to_chunk()
    assert (back.session_id, back.seq, back.first_tick, back.n_samples) == ("42", 3, 100, 5)
    assert {name: back.columns[name] for name in COLUMN_NAMES} == dict(chunk.columns)


def test_telemetry_with_a_short_column_is_refused_naming_it() -> None:
    frame = json.loads(encode(Telemetry.from_chunk(make_chunk())))
    frame["columns"]["mcf_raw_n"] = frame["columns"]["mcf_raw_n"][:-12]
    message = parse_controller_message(json.dumps(frame))
    assert isinstance(message, Telemetry)
    with pytest.raises(LinkProtocolError, match="mcf_raw_n"):
        message.to_chunk()


def test_telemetry_with_bad_base64_is_refused_naming_the_column() -> None:
    frame = json.loads(encode(Telemetry.from_chunk(make_chunk())))
    frame["columns"]["error_mm"] = "***"
    message = parse_controller_message(json.dumps(frame))
    assert isinstance(message, Telemetry)
    with pytest.raises(LinkProtocolError, match="error_mm"):
        message.to_chunk()


def test_start_carries_a_full_session_spec() -> None:
    spec = SessionSpec(
        session_id="7", mode="motomed", trajectory=TrajectorySpec(kind="circle"), duration_s=60.0
    )
    message = parse_backend_message(encode(Start(request_id="r1", spec=spec)))
    assert isinstance(message, Start)
    assert message.spec == spec


@pytest.mark.parametrize(
    ("frame", "fragment"),
    [
        ("not json", "Invalid JSON"),
        ('{"type": "launch"}', "type"),
        ('{"type": "ack", "session_id": "1", "stream": "telemetry", "seq": -1}', "seq"),
        ('{"type": "ack", "session_id": "1", "stream": "telemetry", "seq": 1, "x": 1}', "x"),
        (
            '{"type": "set_params", "request_id": "r", "session_id": "1", '
            '"params": {"k_l_mm_per_n_s": -1}}',
            "k_l_mm_per_n_s",
        ),
    ],
)
def test_malformed_backend_frames_are_refused_with_a_reason(frame: str, fragment: str) -> None:
    with pytest.raises(LinkProtocolError, match=fragment):
        parse_backend_message(frame)


def test_an_oversized_frame_is_refused_before_parsing() -> None:
    with pytest.raises(LinkProtocolError, match="exceeds the limit"):
        parse_controller_message(" " * (MAX_MESSAGE_BYTES + 1))


def test_controller_messages_are_not_accepted_as_backend_messages() -> None:
    frame = encode(Telemetry.from_chunk(make_chunk()))
    with pytest.raises(LinkProtocolError):
        parse_backend_message(frame)


def test_ack_and_set_params_round_trip() -> None:
    for message in (
        Ack(session_id="9", stream="event", seq=12),
        SetParams(request_id="r2", session_id="9", params=DEFAULT_PARAMS, source="viser"),
    ):
        assert parse_backend_message(encode(message)) == message
