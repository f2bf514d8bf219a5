"""The robot's telemetry upload and summary, and the users' telemetry reads and verification."""

from __future__ import annotations

import base64
import math
import zlib
from typing import Any

import numpy as np
import sqlalchemy as sa
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session

from backend.models import AuditEvent, Robot, TelemetryChunk, TrainingSession
from backend.telemetry_store import MAX_CHUNK_SAMPLES, RawChunk, arrays_to_columns
from tests.backend.conftest import UserClient
from tests.backend.telemetry_data import chunk_body, make_chunk, sample_arrays
from tests.factories import make_robot, make_session


def _ingest_url(session_id: int) -> str:
    return f"/api/v1/robot/sessions/{session_id}/telemetry"


def _send(client: TestClient, session_id: int, chunk: RawChunk) -> Any:
    return client.post(_ingest_url(session_id), json=chunk_body(chunk))


def _stored_count(db: Session, session_id: int) -> int:
    db.expire_all()
    count = db.scalar(
        sa.select(sa.func.count())
        .select_from(TelemetryChunk)
        .where(TelemetryChunk.session_id == session_id)
    )
    return int(count or 0)


def test_chunk_is_stored_then_a_resend_is_a_duplicate(
    robot_client: TestClient, robot: Robot, db: Session
) -> None:
    row = make_session(db, robot=robot, status="running")
    first = _send(robot_client, row.id, make_chunk(0, 0))
    assert first.status_code == 201, first.text
    assert first.json()["status"] == "stored"
    assert first.json()["session_n_samples"] == 50
    again = _send(robot_client, row.id, make_chunk(0, 0))
    assert again.status_code == 200
    assert again.json()["status"] == "duplicate"
    assert again.json()["checksum"] == first.json()["checksum"]
    assert _stored_count(db, row.id) == 1


def test_other_payload_under_the_same_seq_is_409(
    robot_client: TestClient, robot: Robot, db: Session
) -> None:
    row = make_session(db, robot=robot, status="running")
    assert _send(robot_client, row.id, make_chunk(0, 0)).status_code == 201
    clash = _send(robot_client, row.id, make_chunk(0, 0, seed=3))
    assert clash.status_code == 409
    assert "already stored with other data" in clash.json()["detail"]
    overlap = _send(robot_client, row.id, make_chunk(1, 25))
    assert overlap.status_code == 409
    assert "overlaps" in overlap.json()["detail"]
    assert _stored_count(db, row.id) == 1


def test_malformed_chunks_are_422_naming_the_field(
    robot_client: TestClient, robot: Robot, db: Session
) -> None:
    row = make_session(db, robot=robot, status="running")
    good = chunk_body(make_chunk(0, 0, 10))

    def with_columns(**changes: str | None) -> dict[str, Any]:
        columns = dict(good["columns"])
        for name, value in changes.items():
            if value is None:
                del columns[name]
            else:
                columns[name] = value
        return {**good, "columns": columns}

    short = base64.b64encode(b"\0" * 79).decode()
    ticks = sample_arrays(0, 10)
    ticks["tick"][4] = 99
    skipped = base64.b64encode(arrays_to_columns(ticks)["tick"]).decode()
    cases: list[tuple[dict[str, Any], str]] = [
        (with_columns(len1_mm=None), "columns.len1_mm"),
        (with_columns(torque_nm=short), "columns.torque_nm"),
        (with_columns(mcf_raw_n=short), "columns.mcf_raw_n"),
        (with_columns(error_mm="not base64!"), "columns.error_mm"),
        (with_columns(tick=skipped), "columns.tick"),
        ({**good, "n_samples": 0}, "n_samples"),
        ({**good, "n_samples": 5000}, "n_samples"),
        ({**good, "seq": -1}, "seq"),
        ({**good, "first_tick": "soon"}, "first_tick"),
        ({**good, "checksum": "abc"}, "checksum"),
        ({k: v for k, v in good.items() if k != "columns"}, "columns"),
    ]
    for body, field in cases:
        response = robot_client.post(_ingest_url(row.id), json=body)
        assert response.status_code == 422, (field, response.text)
        assert response.json()["detail"].startswith(field), (field, response.text)
    assert _stored_count(db, row.id) == 0


def test_a_robot_ingests_only_into_its_own_started_sessions(
    robot_client: TestClient, robot: Robot, db: Session
) -> None:
    other = make_robot(db)
    theirs = make_session(db, robot=other, status="running")
    unassigned = make_session(db, status="running")
    for row in (theirs, unassigned):
        response = _send(robot_client, row.id, make_chunk(0, 0))
        assert response.status_code == 403
        assert "not assigned to robot" in response.json()["detail"]
    assert _send(robot_client, 999_999, make_chunk(0, 0)).status_code == 403
    planned = make_session(db, robot=robot)
    refused = _send(robot_client, planned.id, make_chunk(0, 0))
    assert refused.status_code == 409
    assert "planned" in refused.json()["detail"]


def test_users_cannot_use_the_robot_route(
    therapist_client: UserClient, client: TestClient, robot: Robot, db: Session
) -> None:
    row = make_session(db, robot=robot, status="running")
    assert _send(therapist_client, row.id, make_chunk(0, 0)).status_code == 403
    assert _send(client, row.id, make_chunk(0, 0)).status_code == 401
    with TestClient(client.app, headers={"Authorization": "Bearer hlr_forged"}) as forged:
        assert _send(forged, row.id, make_chunk(0, 0)).status_code == 401


def _summary_url(session_id: int) -> str:
    return f"/api/v1/robot/sessions/{session_id}/summary"


SUMMARY: dict[str, Any] = {
    "duration_s": 0.4, "cycles": 0, "distance_mm": 12.5, "mean_speed_mm_s": 31.2,
    "rms_error_mm": 1.5, "mav_n": 20.0, "rms_n": 22.0, "var_n2": 484.0,
    "var_mean_removed_n2": 80.0, "zc": 4, "dropped_samples": 0,
}  # fmt: skip


def test_summary_seals_complete_telemetry_and_reports_a_missing_tail(
    robot_client: TestClient, robot: Robot, db: Session
) -> None:
    row = make_session(db, robot=robot, status="running")
    for seq in range(4):
        assert _send(robot_client, row.id, make_chunk(seq, 50 * seq)).status_code == 201
    short = robot_client.post(
        _summary_url(row.id), json={**SUMMARY, "first_tick": 0, "last_tick": 249,
                                    "n_samples": 250}
    )  # fmt: skip
    assert short.status_code == 200, short.text
    report = short.json()
    assert report["complete"] is False
    assert report["telemetry_complete"] is False
    assert any("last tick is 199" in problem for problem in report["problems"])
    assert _send(robot_client, row.id, make_chunk(4, 200)).status_code == 201
    db.expire_all()
    stored = db.get(TrainingSession, row.id)
    assert stored is not None
    assert stored.telemetry_complete is True
    assert stored.summary is not None and stored.summary["mav_n"] == 20.0
    assert stored.checksum is not None
    assert _send(robot_client, row.id, make_chunk(5, 250)).status_code == 409
    audited = db.scalars(
        sa.select(AuditEvent.actor).where(AuditEvent.action == "session.summary")
    ).all()
    assert audited == [f"robot:{robot.name}"]


def test_summary_validation_and_state(robot_client: TestClient, robot: Robot, db: Session) -> None:
    planned = make_session(db, robot=robot)
    assert robot_client.post(_summary_url(planned.id), json=SUMMARY).status_code == 409
    row = make_session(db, robot=robot, status="completed")
    for body, field in [
        ({**SUMMARY, "mav_n": -1.0}, "mav_n"),
        ({**SUMMARY, "first_tick": 10, "last_tick": 5}, "last_tick"),
        ({**SUMMARY, "speed": 3}, "speed"),
    ]:
        response = robot_client.post(_summary_url(row.id), json=body)
        assert response.status_code == 422, response.text
        assert field in response.json()["detail"]
    empty = robot_client.post(_summary_url(row.id), json=SUMMARY)
    assert empty.status_code == 200
    assert empty.json()["problems"] == ["no telemetry stored"]


def _read(client: TestClient, session_id: int, **params: Any) -> Any:
    return client.get(f"/api/v1/sessions/{session_id}/telemetry", params=params)


def test_read_returns_columnar_ranges_and_decimation(
    robot_client: TestClient, researcher_client: UserClient, robot: Robot, db: Session
) -> None:
    row = make_session(db, robot=robot, status="running")
    arrays = sample_arrays(50, 50)
    arrays["mcf_raw_n"][10] = np.nan
    arrays["error_mm"][11] = -np.inf
    chunks = [make_chunk(0, 0), RawChunk(1, 50, 50, arrays_to_columns(arrays)),
              make_chunk(2, 100)]  # fmt: skip
    for chunk in chunks:
        assert _send(robot_client, row.id, chunk).status_code == 201
    everything = _read(researcher_client, row.id)
    assert everything.status_code == 200, everything.text
    body = everything.json()
    assert (body["every"], body["n_samples"]) == (1, 150)
    assert body["columns"]["tick"] == list(range(150))
    assert body["columns"]["mcf_raw_n"][60] is None
    assert body["columns"]["error_mm"][61] is None
    assert body["columns"]["mcf_raw_n"][59] == float(arrays["mcf_raw_n"][9])
    assert len(body["columns"]) == 24
    window = _read(researcher_client, row.id, from_tick=40, to_tick=120, every=20,
                   columns="tick,mcf_filtered_n")  # fmt: skip
    assert window.status_code == 200
    picked = window.json()
    assert picked["columns"]["tick"] == [40, 60, 80, 100, 120]
    assert list(picked["columns"]) == ["tick", "mcf_filtered_n"]
    repeated = _read(researcher_client, row.id, columns=["tick", "cycles"], to_tick=2)
    assert list(repeated.json()["columns"]) == ["tick", "cycles"]
    assert repeated.json()["columns"]["tick"] == [0, 1, 2]


def test_read_is_bounded_and_names_bad_parameters(
    robot_client: TestClient, therapist_client: UserClient, robot: Robot, db: Session,
    monkeypatch: Any,
) -> None:  # fmt: skip
    from backend.api.routes import telemetry

    monkeypatch.setattr(telemetry, "MAX_WINDOW_SAMPLES", 60)
    row = make_session(db, robot=robot, status="running")
    for seq in range(4):
        _send(robot_client, row.id, make_chunk(seq, 50 * seq))
    auto = _read(therapist_client, row.id)
    assert auto.status_code == 200
    assert auto.json()["every"] == 4
    assert auto.json()["n_samples"] == 50
    too_many = _read(therapist_client, row.id, every=2)
    assert too_many.status_code == 422
    assert too_many.json()["detail"].startswith("every:")
    assert "use every >= 4" in too_many.json()["detail"]
    for params, field in [
        ({"columns": "tick,speed"}, "columns"),
        ({"columns": "tick,tick"}, "columns"),
        ({"from_tick": 10, "to_tick": 5}, "to_tick"),
        ({"every": 0}, "every"),
        ({"from_tick": -1}, "from_tick"),
    ]:
        response = _read(therapist_client, row.id, **params)
        assert response.status_code == 422, response.text
        assert response.json()["detail"].startswith(field), response.text
    assert _read(therapist_client, 999_999).status_code == 404


def test_verify_reports_gaps_and_a_flipped_byte(
    robot_client: TestClient, therapist_client: UserClient, robot: Robot, db: Session
) -> None:
    row = make_session(db, robot=robot, status="running")
    for seq in (0, 1, 3):
        _send(robot_client, row.id, make_chunk(seq, 50 * seq))
    url = f"/api/v1/sessions/{row.id}/telemetry/verify"
    report = therapist_client.get(url).json()
    assert report["complete"] is False
    assert report["gaps"] == [{"first_tick": 100, "last_tick": 149}]
    assert (report["n_gaps"], report["missing_ticks"], report["missing_seqs"]) == (1, 50, 1)
    assert report["deep"] is True
    assert report["stored_checksum"] is None and report["checksum_matches"] is None
    _send(robot_client, row.id, make_chunk(2, 100))
    robot_client.post(_summary_url(row.id), json=SUMMARY)
    sealed = therapist_client.get(url).json()
    assert sealed["complete"] is True
    assert sealed["checksum_matches"] is True
    stored = db.scalar(
        sa.select(TelemetryChunk).where(TelemetryChunk.session_id == row.id,
                                        TelemetryChunk.seq == 2)
    )  # fmt: skip
    assert stored is not None
    raw = bytearray(zlib.decompress(stored.data))
    raw[-1] ^= 0x01
    stored.data = zlib.compress(bytes(raw))
    db.commit()
    corrupt = therapist_client.get(url).json()
    assert corrupt["complete"] is False
    assert corrupt["corrupt_chunks"] == [2]
    assert therapist_client.get(url, params={"deep": "false"}).json()["complete"] is True
    broken_read = _read(therapist_client, row.id)
    assert broken_read.status_code == 500
    assert f"session {row.id}, chunk seq 2" in broken_read.json()["detail"]
    assert "checksum mismatch" in broken_read.json()["detail"]


def test_nan_is_stored_bit_for_bit(robot_client: TestClient, robot: Robot, db: Session) -> None:
    row = make_session(db, robot=robot, status="running")
    arrays = sample_arrays(0, 5)
    arrays["pedal_x_mm"][:] = np.nan
    chunk = RawChunk(0, 0, 5, arrays_to_columns(arrays))
    assert _send(robot_client, row.id, chunk).status_code == 201
    stored = db.scalar(sa.select(TelemetryChunk).where(TelemetryChunk.session_id == row.id))
    assert stored is not None
    assert zlib.decompress(stored.data) == b"".join(chunk.columns.values())
    assert all(math.isnan(x) for x in np.frombuffer(chunk.columns["pedal_x_mm"], "<f8"))


def test_the_largest_chunk_fits_the_default_body_limit(
    robot_client: TestClient, robot: Robot, db: Session
) -> None:
    row = make_session(db, robot=robot, status="running")
    largest = make_chunk(0, 0, MAX_CHUNK_SAMPLES)
    response = _send(robot_client, row.id, largest)
    assert response.status_code == 201, response.text[:300]
    assert response.json()["session_n_samples"] == MAX_CHUNK_SAMPLES
