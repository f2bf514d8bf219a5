"""Wire formats of the view messages: round trips, compactness and clear refusals."""

from __future__ import annotations

import dataclasses
import json
import math
import struct

import pytest

from controller.device import load_default_device
from controller.fpvc import DEFAULT_PARAMS, PAPER_LITERAL_PARAMS, FPVCParams
from controller.trajectory import DEFAULT_CIRCLE, DEFAULT_LINE, Circle
from controller.view.snapshot import (
    EStop,
    Pause,
    Resume,
    SetDirection,
    SetMode,
    SetParams,
    SimManualForce,
    SimPatientStrength,
    SnapshotDecoder,
    SnapshotEncoder,
    Stop,
    ViewProtocolError,
    ViewRequest,
    ViewSetup,
    ViewSnapshot,
    decode_request,
    decode_setup,
    decode_snapshot,
    encode_request,
    encode_setup,
    encode_snapshot,
    message_kind,
)


def make_snapshot(**changes: object) -> ViewSnapshot:
    base = ViewSnapshot(
        tick=123_456,
        t_s=246.912,
        state="running",
        phase="active",
        mode="motomed",
        direction="ccw",
        lengths_mm=(431.25, 431.4, 502.125),
        pedal_mm=(0.0, -670.0, 570.0),
        mcf_raw_n=23.5,
        mcf_filtered_n=21.75,
        error_mm=-1.5,
        speed_mm_s=83.8,
        v_t_mm_s=-80.25,
        path_phase=0.25,
        cycles=7,
        flags=0x11,
        trajectory=DEFAULT_CIRCLE,
        params=DEFAULT_PARAMS,
    )
    return dataclasses.replace(base, **changes)  # type: ignore[arg-type]


def test_snapshot_round_trip_circle() -> None:
    snapshot = make_snapshot()
    data = encode_snapshot(snapshot)
    assert message_kind(data) == "snapshot"
    assert decode_snapshot(data) == snapshot


def test_snapshot_round_trip_line_and_other_fields() -> None:
    snapshot = make_snapshot(
        mode="cpm",
        direction="cw",
        state="paused",
        phase="",
        trajectory=DEFAULT_LINE,
        params=PAPER_LITERAL_PARAMS,
        tick=-1,
        cycles=-3,
        flags=2**32 - 1,
    )
    decoded = decode_snapshot(encode_snapshot(snapshot))
    assert decoded == snapshot
    assert decoded.trajectory.kind == "line"
    for got, want in zip(decoded.trajectory.sample(2), DEFAULT_LINE.sample(2), strict=True):
        assert got == pytest.approx(want)


def test_snapshot_fits_a_small_datagram() -> None:
    assert len(encode_snapshot(make_snapshot())) < 1024


def test_non_finite_numbers_are_carried_not_refused() -> None:
    snapshot = make_snapshot(mcf_raw_n=math.nan, error_mm=math.inf, pedal_mm=(math.nan, 0.0, 1.0))
    decoded = decode_snapshot(encode_snapshot(snapshot))
    assert math.isnan(decoded.mcf_raw_n)
    assert decoded.error_mm == math.inf
    assert math.isnan(decoded.pedal_mm[0])


def test_encoder_reuses_the_tail_until_it_changes() -> None:
    encoder = SnapshotEncoder()
    decoder = SnapshotDecoder()
    first = encoder.encode(make_snapshot(tick=1))
    second = encoder.encode(make_snapshot(tick=2, error_mm=3.0))
    header = struct.calcsize("<2sBBqd3d3d6diI")
    assert first[header:] == second[header:]
    assert decoder.decode(second).tick == 2
    changed = encoder.encode(make_snapshot(tick=3, params=FPVCParams(f_i_n=12.5)))
    assert changed[header:] != second[header:]
    decoded = decoder.decode(changed)
    assert decoded.params.f_i_n == 12.5
    assert decoded.tick == 3
    # An equal but distinct trajectory object reuses the cached tail and decodes the same.
    same = encoder.encode(
        make_snapshot(
            tick=4,
            params=FPVCParams(f_i_n=12.5),
            trajectory=Circle(center=DEFAULT_CIRCLE.center, radius_mm=DEFAULT_CIRCLE.radius_mm),
        )
    )
    assert same[header:] == changed[header:]


def test_encoder_refuses_numbers_that_do_not_fit() -> None:
    with pytest.raises(ViewProtocolError, match="cannot encode snapshot"):
        encode_snapshot(make_snapshot(flags=-1))


def test_encoder_refuses_a_foreign_trajectory() -> None:
    with pytest.raises(ViewProtocolError, match="Circle or a Line"):
        encode_snapshot(make_snapshot(trajectory="circle"))


def _tail(data: bytes) -> dict[str, object]:
    body: dict[str, object] = json.loads(data[struct.calcsize("<2sBBqd3d3d6diI") :])
    return body


def _with_tail(data: bytes, tail: dict[str, object]) -> bytes:
    return data[: struct.calcsize("<2sBBqd3d3d6diI")] + json.dumps(tail).encode()


def test_decoder_refuses_short_or_foreign_bytes() -> None:
    data = encode_snapshot(make_snapshot())
    with pytest.raises(ViewProtocolError, match="bytes"):
        decode_snapshot(data[:50])
    with pytest.raises(ViewProtocolError, match="magic"):
        decode_snapshot(b"XX" + data[2:])
    with pytest.raises(ViewProtocolError, match="magic"):
        decode_snapshot(data[:2] + bytes([9]) + data[3:])


def test_decoder_names_the_bad_tail_field() -> None:
    data = encode_snapshot(make_snapshot())
    tail = _tail(data)
    tail["mode"] = "walking"
    with pytest.raises(ViewProtocolError, match="mode"):
        decode_snapshot(_with_tail(data, tail))
    tail = _tail(data)
    tail["params"] = {"f_i_n": -4.0}
    with pytest.raises(ViewProtocolError, match=r"params\.f_i_n"):
        decode_snapshot(_with_tail(data, tail))
    tail = _tail(data)
    tail["surprise"] = 1
    with pytest.raises(ViewProtocolError, match="surprise"):
        decode_snapshot(_with_tail(data, tail))
    tail = _tail(data)
    tail["trajectory"] = {
        "kind": "circle",
        "origin_mm": [0, 0, 0],
        "axis": [0, 0, 0],
        "size_mm": 100.0,
    }
    with pytest.raises(ViewProtocolError, match="trajectory"):
        decode_snapshot(_with_tail(data, tail))
    with pytest.raises(ViewProtocolError, match="bad view snapshot"):
        decode_snapshot(data[: struct.calcsize("<2sBBqd3d3d6diI")] + b"{not json")


def test_a_bad_tail_is_never_cached() -> None:
    decoder = SnapshotDecoder()
    data = encode_snapshot(make_snapshot())
    tail = _tail(data)
    tail["direction"] = "up"
    bad = _with_tail(data, tail)
    for _ in range(2):
        with pytest.raises(ViewProtocolError, match="direction"):
            decoder.decode(bad)
    assert decoder.decode(data) == make_snapshot()


ALL_REQUESTS: list[ViewRequest] = [
    SetMode(mode="cpm"),
    SetDirection(direction="cw"),
    SetParams(params=FPVCParams(f_i_n=5.0, k_n_per_s=2.0, feedforward=True)),
    Pause(),
    Resume(),
    Stop(),
    EStop(),
    SimPatientStrength(strength_n=90.0),
    SimManualForce(force_n=-40.0),
]


@pytest.mark.parametrize("request_", ALL_REQUESTS, ids=lambda r: r.kind)
def test_request_round_trip(request_: ViewRequest) -> None:
    data = encode_request(request_)
    decoded = decode_request(data)
    assert decoded == request_
    assert type(decoded) is type(request_)


def test_request_encoding_is_compact_json() -> None:
    assert encode_request(EStop()) == b'{"kind":"estop"}'


@pytest.mark.parametrize(
    ("data", "field"),
    [
        (b'{"kind":"reset"}', "kind"),
        (b'{"kind":"pause","now":true}', "now"),
        (b'{"kind":"sim_manual_force","force_n":301}', "force_n"),
        (b'{"kind":"sim_manual_force","force_n":NaN}', "force_n"),
        (b'{"kind":"sim_patient_strength","strength_n":-1}', "strength_n"),
        (b'{"kind":"set_mode","mode":"walk"}', "mode"),
        (b'{"kind":"set_params","params":{"k_l_mm_per_n_s":0}}', r"params\.k_l_mm_per_n_s"),
        (b'{"kind":"set_params","params":{"bogus":1}}', r"params\.bogus"),
        (b"[]", "value|kind|input"),
        (b"\xff\xfe", "json|JSON|value"),
    ],
)
def test_request_refusals_name_the_field(data: bytes, field: str) -> None:
    with pytest.raises(ViewProtocolError, match=field):
        decode_request(data)


def test_requests_are_immutable() -> None:
    request = SimManualForce(force_n=10.0)
    with pytest.raises(ValueError, match="frozen"):
        request.force_n = 20.0  # type: ignore[misc]


def test_setup_round_trip() -> None:
    device = load_default_device()
    setup = ViewSetup.from_device(device, hip_mm=(0.0, -1350.0, 500.0), patient_strength_n=120.0)
    assert setup.simulated
    data = encode_setup(setup)
    assert message_kind(data) == "setup"
    assert decode_setup(data) == setup
    no_hip = dataclasses.replace(setup, hip_mm=None, patient_strength_n=None)
    assert decode_setup(encode_setup(no_hip)) == no_hip


def _setup_body(data: bytes) -> dict[str, object]:
    body: dict[str, object] = json.loads(data[4:])
    return body


def test_setup_refusals_name_the_field() -> None:
    data = encode_setup(ViewSetup.from_device(load_default_device()))
    prefix = data[:4]

    def with_body(body: dict[str, object]) -> bytes:
        return prefix + json.dumps(body).encode()

    body = _setup_body(data)
    geometry = dict(body["geometry"])  # type: ignore[call-overload]
    geometry["l1_mm"] = -5.0
    with pytest.raises(ViewProtocolError, match="l1_mm"):
        decode_setup(with_body({**body, "geometry": geometry}))
    geometry = dict(body["geometry"])  # type: ignore[call-overload]
    geometry["l9_mm"] = 5.0
    with pytest.raises(ViewProtocolError, match="l9_mm"):
        decode_setup(with_body({**body, "geometry": geometry}))
    limits = dict(body["limits"])  # type: ignore[call-overload]
    del limits["max_mcf_n"]
    with pytest.raises(ViewProtocolError, match="limits"):
        decode_setup(with_body({**body, "limits": limits}))
    with pytest.raises(ViewProtocolError, match="simulated"):
        decode_setup(with_body({k: v for k, v in body.items() if k != "simulated"}))
    with pytest.raises(ViewProtocolError, match="hip_mm"):
        decode_setup(with_body({**body, "hip_mm": [0, 1]}))
    with pytest.raises(ViewProtocolError, match="patient_strength_n"):
        decode_setup(with_body({**body, "patient_strength_n": 1000}))
    with pytest.raises(ViewProtocolError, match="robot_name"):
        decode_setup(with_body({**body, "robot_name": 3}))
    with pytest.raises(ViewProtocolError, match="prefix"):
        decode_setup(b"HV\x01\x01" + data[4:])
    with pytest.raises(ViewProtocolError, match="JSON"):
        decode_setup(prefix + b"{")


def test_message_kind_refuses_unknown_bytes() -> None:
    with pytest.raises(ViewProtocolError, match="unknown"):
        message_kind(b"HV\x01\x07")
    with pytest.raises(ViewProtocolError, match="unknown"):
        message_kind(b"")
