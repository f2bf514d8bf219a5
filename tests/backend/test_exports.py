"""Exports: the CSV rows and columns, the JSON record, the subject's zip bundle, corrupt data
refused before the first byte, pseudonymity for every role, and the audit trail."""

from __future__ import annotations

import asyncio
import csv
import io
import json
import math
import tracemalloc
import zipfile
import zlib
from typing import Any

import numpy as np
import pytest
import sqlalchemy as sa
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session

from backend import exports
from backend.csv_format import COLUMN_DECIMALS, format_rows, format_value
from backend.models import (
    AuditEvent,
    ParameterChange,
    Questionnaire,
    Robot,
    SafetyEvent,
    Subject,
    TelemetryChunk,
    TrainingSession,
)
from backend.telemetry_store import (
    RawChunk,
    TelemetryCorruptError,
    arrays_to_columns,
    ingest_chunk,
    seal_session,
    session_checksum,
)
from controller.telemetry import COLUMN_NAMES
from tests.backend.conftest import UserClient
from tests.backend.telemetry_data import sample_arrays
from tests.factories import make_session, make_subject

IDENTITY = {"full_name": "Margarethe Quintero-Vasquez", "contact": "+49 30 5550 1234"}


def _record(
    db: Session, subject: Subject, robot: Robot | None, n_chunks: int, **session: Any
) -> tuple[TrainingSession, dict[str, np.ndarray]]:
    """A completed session with ``n_chunks`` chunks of 50 samples, sealed; returns the row and
    the column arrays it holds (one NaN included)."""
    row = make_session(db, subject=subject, robot=robot, status="running", **session)
    parts = []
    for seq in range(n_chunks):
        arrays = sample_arrays(50 * seq, 50, seed=row.id)
        if seq == 1:
            arrays["mcf_raw_n"][7] = np.nan
        ingest_chunk(db=db, session=row, chunk=RawChunk(seq, 50 * seq, 50,
                                                        arrays_to_columns(arrays)))  # fmt: skip
        parts.append(arrays)
    row.status = "completed"
    row.summary = {"cycles": 3, "mav_n": 21.5, "telemetry_sent": {"n_samples": 50 * n_chunks}}
    seal_session(db=db, session=row, expected=exports.expected_from_summary(row.summary))
    db.commit()
    merged = {name: np.concatenate([part[name] for part in parts]) for name in COLUMN_NAMES}
    return row, merged


def _parse_csv(text: str) -> list[list[str]]:
    return list(csv.reader(io.StringIO(text)))


def _value(text: str) -> float:
    return float(text)


def test_csv_has_the_header_and_one_row_per_sample(
    researcher_client: UserClient, db: Session
) -> None:
    row, arrays = _record(db, make_subject(db), None, 40)  # more than one fetch batch
    response = researcher_client.get(f"/api/v1/sessions/{row.id}/export.csv")
    assert response.status_code == 200, response.text
    assert response.headers["content-type"] == "text/csv; charset=utf-8"
    assert f'filename="session-{row.id}.csv"' in response.headers["content-disposition"]
    rows = _parse_csv(response.text)
    assert rows[0] == list(COLUMN_NAMES)
    assert len(rows) == 1 + 2000
    assert [int(r[0]) for r in rows[1:]] == list(range(2000))
    for i in (0, 57, 1999):
        for j, name in enumerate(COLUMN_NAMES):
            expected = arrays[name][i]
            if math.isnan(float(expected)):
                assert rows[1 + i][j] == "nan"
            else:
                decimals = COLUMN_DECIMALS.get(name)
                assert rows[1 + i][j] == format_value(expected, decimals), (i, name)
                step = 1.0 if decimals is None else 10.0**-decimals
                assert abs(_value(rows[1 + i][j]) - float(expected)) <= step / 2, (i, name)
    assert rows[1 + 57][COLUMN_NAMES.index("mcf_raw_n")] == "nan"
    assert response.text.endswith("\n")


def test_csv_of_a_session_without_telemetry_is_the_header(
    therapist_client: UserClient, db: Session
) -> None:
    row = make_session(db, status="aborted")
    response = therapist_client.get(f"/api/v1/sessions/{row.id}/export.csv")
    assert response.status_code == 200
    assert response.text == ",".join(COLUMN_NAMES) + "\n"


def _add_history(db: Session, row: TrainingSession, answered_by: int) -> None:
    db.add_all([
        ParameterChange(session_id=row.id, tick=900, time_s=1.8, before={"f_i_n": 10.0},
                        after={"f_i_n": 12.0}, source="web", changed_by_id=answered_by),
        SafetyEvent(session_id=row.id, tick=1200, time_s=2.4, kind="spasm", value=131.0,
                    threshold=120.0, message="spasm: paused 3 s"),
        Questionnaire(session_id=row.id, feeling="relaxation", score=2,
                      comment="Mrs Quintero felt fine", answered_by_id=answered_by),
    ])  # fmt: skip
    db.commit()


def test_json_carries_the_record_and_no_identity(
    therapist_client: UserClient, researcher_client: UserClient, db: Session
) -> None:
    subject = make_subject(db, identity=IDENTITY, notes="lives with daughter Ana Quintero")
    row, _ = _record(db, subject, None, 3)
    _add_history(db, row, therapist_client.user.id)
    response = therapist_client.get(f"/api/v1/sessions/{row.id}/export.json")
    assert response.status_code == 200, response.text
    assert f'filename="session-{row.id}.json"' in response.headers["content-disposition"]
    record = response.json()
    assert record["format"] == "helrr-session-export-v1"
    assert record["session"]["id"] == row.id
    assert record["session"]["status"] == "completed"
    assert record["subject"]["code"] == subject.code
    assert record["parameter_changes"][0]["after"] == {"f_i_n": 12.0}
    assert record["safety_events"][0]["kind"] == "spasm"
    assert record["questionnaire"]["score"] == 2
    assert record["summary"]["mav_n"] == 21.5
    telemetry = record["telemetry"]
    assert (telemetry["n_chunks"], telemetry["n_samples"], telemetry["complete"]) == (3, 150, True)
    db.expire_all()
    stored = db.get(TrainingSession, row.id)
    assert stored is not None
    checksums = db.scalars(
        sa.select(TelemetryChunk.checksum)
        .where(TelemetryChunk.session_id == row.id)
        .order_by(TelemetryChunk.seq)
    ).all()
    assert telemetry["checksum"] == telemetry["stored_checksum"] == stored.checksum
    assert telemetry["checksum"] == session_checksum(checksums)
    assert [column["name"] for column in telemetry["columns"]] == list(COLUMN_NAMES)
    assert telemetry["columns"][5]["unit"] == "mm"
    for secret in (IDENTITY["full_name"], IDENTITY["contact"], "date_of_birth"):
        assert secret not in response.text
    assert record["subject"]["notes"] == "lives with daughter Ana Quintero"
    assert record["questionnaire"]["comment"] == "Mrs Quintero felt fine"
    research = researcher_client.get(f"/api/v1/sessions/{row.id}/export.json")
    assert research.status_code == 200
    assert "Quintero" not in research.text
    assert "notes" not in research.json()["subject"]
    assert "comment" not in research.json()["questionnaire"]


def test_zip_bundles_every_session_of_the_subject(
    researcher_client: UserClient, db: Session
) -> None:
    subject = make_subject(db, code="HB/07 pilot", identity=IDENTITY)
    first, first_arrays = _record(db, subject, None, 2)
    second, _ = _record(db, subject, None, 1, mode="cpm", direction=None)
    _record(db, make_subject(db), None, 1)  # someone else's
    response = researcher_client.get(f"/api/v1/subjects/{subject.id}/export.zip")
    assert response.status_code == 200, response.text
    assert response.headers["content-type"] == "application/zip"
    assert 'filename="subject-HB_07_pilot.zip"' in response.headers["content-disposition"]
    archive = zipfile.ZipFile(io.BytesIO(response.content))
    assert archive.testzip() is None
    folder = "subject-HB_07_pilot"
    assert sorted(archive.namelist()) == sorted([
        f"{folder}/subject.json", f"{folder}/fhir-bundle.json",
        f"{folder}/session-{first.id}.json", f"{folder}/session-{first.id}.csv",
        f"{folder}/session-{second.id}.json", f"{folder}/session-{second.id}.csv",
    ])  # fmt: skip
    subject_json = json.loads(archive.read(f"{folder}/subject.json"))
    assert subject_json["subject"]["code"] == "HB/07 pilot"
    rows = _parse_csv(archive.read(f"{folder}/session-{first.id}.csv").decode())
    assert rows[0] == list(COLUMN_NAMES)
    assert len(rows) == 101
    assert rows[100][COLUMN_NAMES.index("len2_mm")] == _exact_text(
        float(first_arrays["len2_mm"][99]), COLUMN_DECIMALS["len2_mm"]
    )
    cpm = json.loads(archive.read(f"{folder}/session-{second.id}.json"))
    assert cpm["session"]["mode"] == "cpm"
    everything = b"".join(archive.read(name) for name in archive.namelist())
    assert IDENTITY["full_name"].encode() not in everything
    assert researcher_client.get("/api/v1/subjects/999999/export.zip").status_code == 404


def _flip(db: Session, session_id: int, seq: int) -> None:
    stored = db.scalar(
        sa.select(TelemetryChunk).where(
            TelemetryChunk.session_id == session_id, TelemetryChunk.seq == seq
        )
    )
    assert stored is not None
    raw = bytearray(zlib.decompress(stored.data))
    raw[100] ^= 0x04
    stored.data = zlib.compress(bytes(raw))
    db.commit()


def test_a_flipped_byte_fails_every_export_loudly(
    therapist_client: UserClient, db: Session
) -> None:
    subject = make_subject(db)
    row, _ = _record(db, subject, None, 3)
    _flip(db, row.id, 2)
    for url in (
        f"/api/v1/sessions/{row.id}/export.csv",
        f"/api/v1/sessions/{row.id}/export.json",
        f"/api/v1/subjects/{subject.id}/export.zip",
    ):
        response = therapist_client.get(url)
        assert response.status_code == 500, url
        detail = response.json()["detail"]
        assert f"telemetry of session {row.id}, chunk seq 2, is corrupt" in detail
        assert "checksum mismatch" in detail
    db.expire_all()
    failed = db.scalars(
        sa.select(AuditEvent.action).where(AuditEvent.outcome == "error").order_by(AuditEvent.id)
    ).all()
    assert failed == ["export.csv", "export.json", "export.zip"]


def test_exports_are_audited(therapist_client: UserClient, db: Session) -> None:
    subject = make_subject(db)
    row, _ = _record(db, subject, None, 1)
    therapist_client.get(f"/api/v1/sessions/{row.id}/export.csv")
    therapist_client.get(f"/api/v1/sessions/{row.id}/export.json")
    therapist_client.get(f"/api/v1/subjects/{subject.id}/export.zip")
    db.expire_all()
    events = db.execute(
        sa.select(AuditEvent.action, AuditEvent.object_type, AuditEvent.object_id,
                  AuditEvent.actor, AuditEvent.outcome)
        .where(AuditEvent.action.like("export.%"))
        .order_by(AuditEvent.id)
    ).all()  # fmt: skip
    name = therapist_client.user.username
    assert [tuple(event) for event in events] == [
        ("export.csv", "session", str(row.id), name, "ok"),
        ("export.json", "session", str(row.id), name, "ok"),
        ("export.zip", "subject", str(subject.id), name, "ok"),
    ]


def test_exports_need_a_signed_in_user(
    client: TestClient, robot_client: TestClient, db: Session
) -> None:
    row = make_session(db, status="completed")
    assert client.get(f"/api/v1/sessions/{row.id}/export.csv").status_code == 401
    assert robot_client.get(f"/api/v1/sessions/{row.id}/export.json").status_code == 403
    assert client.get(f"/api/v1/sessions/{row.id + 1}/export.csv").status_code == 401


def _peak_csv_bytes(db: Session, session_id: int) -> tuple[int, int]:
    tracemalloc.start()
    try:
        total = sum(len(piece) for piece in exports.iter_csv(db=db, session_id=session_id))
        return tracemalloc.get_traced_memory()[1], total
    finally:
        tracemalloc.stop()


def test_csv_memory_does_not_grow_with_the_session(
    db: Session, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Blocks of 100 rows, so that both sessions span many more blocks than the export reads
    # ahead (backend.prefetch holds a few blocks in flight, whatever the session's length).
    monkeypatch.setattr(exports, "CSV_BLOCK_ROWS", 100)
    subject = make_subject(db)
    short, _ = _record(db, subject, None, 10)
    long, _ = _record(db, subject, None, 100)
    short_peak, short_bytes = _peak_csv_bytes(db, short.id)
    long_peak, long_bytes = _peak_csv_bytes(db, long.id)
    assert long_bytes > 9 * short_bytes
    # Ten times the data, about the same peak: what is held is a few chunks and one piece.
    assert long_peak < 1.5 * short_peak + 64 * 1024, (short_peak, long_peak)


def _exact_text(value: float, decimals: int | None) -> str:
    """The stored value correctly rounded to ``decimals`` (Python's own decimal rounding of
    the exact binary value), trailing zeros dropped: what the CSV must say."""
    if decimals is None:
        return str(int(value))
    if math.isnan(value):
        return "nan"
    if math.isinf(value):
        return "inf" if value > 0 else "-inf"
    text = f"{value:.{decimals}f}".rstrip("0")
    text = text + "0" if text.endswith(".") else text
    return "0.0" if text == "-0.0" else text


def test_csv_writes_every_column_at_its_resolution_exactly(
    researcher_client: UserClient, db: Session
) -> None:
    subject = make_subject(db)
    row = make_session(db, subject=subject, status="running")
    rng = np.random.default_rng(9)
    n = 3 * 50
    arrays = sample_arrays(0, n, seed=9)
    # Encoder readings at 0.01 mm the way the simulator makes them (k · 0.01 in doubles, e.g.
    # 431.40000000000003), forces with sensor noise, halves at the last decimal, the extremes.
    arrays["len2_mm"] = np.round(rng.uniform(365, 575, n) / 0.01) * 0.01
    arrays["len2_mm"][0] = 43140 * 0.01
    arrays["mcf_raw_n"] = rng.normal(0, 80, n)
    arrays["mcf_raw_n"][:8] = [0.0005, 0.0015, -0.0025, 2.675, -0.0, -1e-9, np.inf, -np.inf]
    arrays["error_mm"][:4] = [1e13, -1e13, 123456789.0, np.nan]
    arrays["cycles"][:2] = [0, -3]
    for seq in range(3):
        part = {name: values[50 * seq : 50 * (seq + 1)] for name, values in arrays.items()}
        ingest_chunk(db=db, session=row, chunk=RawChunk(seq, 50 * seq, 50,
                                                        arrays_to_columns(part)))  # fmt: skip
    db.commit()
    response = researcher_client.get(f"/api/v1/sessions/{row.id}/export.csv")
    assert response.status_code == 200, response.text
    rows = _parse_csv(response.text)[1:]
    assert len(rows) == n
    assert "431.40000000000003" not in response.text
    assert rows[0][COLUMN_NAMES.index("len2_mm")] == "431.4"
    for j, name in enumerate(COLUMN_NAMES):
        decimals = COLUMN_DECIMALS.get(name)
        expected = [_exact_text(value, decimals) for value in arrays[name].tolist()]
        assert [r[j] for r in rows] == expected, name


def test_csv_fast_path_matches_the_definition_on_random_blocks() -> None:
    rng = np.random.default_rng(3)
    for scale in (1e-4, 1.0, 300.0, 1e6, 1e9):
        block = sample_arrays(0, 500, seed=int(scale) % 97)
        for name in COLUMN_DECIMALS:
            block[name] = rng.normal(0, scale, 500)
        block["len1_mm"][:3] = [np.nan, 0.0, -0.0]
        text = format_rows(block, COLUMN_NAMES).decode()
        expected = "".join(
            ",".join(
                _exact_text(block[name][i], COLUMN_DECIMALS.get(name)) for name in COLUMN_NAMES
            )
            + "\n"
            for i in range(500)
        )
        assert text == expected, scale


def _asgi_get(client: TestClient, path: str) -> tuple[list[dict[str, Any]], BaseException | None]:
    """Run one GET through the application itself, as the HTTP server would, and return the
    ASGI messages it sent and what it raised (the server turns a raise after the start into a
    connection closed without the final chunk)."""
    cookie = "; ".join(f"{name}={value}" for name, value in client.cookies.items())
    scope = {
        "type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "GET",
        "scheme": "http", "path": path, "raw_path": path.encode(), "query_string": b"",
        "root_path": "", "headers": [(b"host", b"testserver"), (b"cookie", cookie.encode())],
        "client": ("127.0.0.1", 50000), "server": ("testserver", 80),
    }  # fmt: skip
    sent: list[dict[str, Any]] = []
    requested = False

    async def receive() -> dict[str, Any]:
        nonlocal requested
        if requested:  # the client stays connected: nothing more arrives
            await asyncio.Event().wait()
        requested = True
        return {"type": "http.request", "body": b"", "more_body": False}

    async def send(message: dict[str, Any]) -> None:
        sent.append(message)

    async def run() -> BaseException | None:
        try:
            await client.app(scope, receive, send)
        except Exception as exc:  # what the server would see
            return exc
        return None

    return sent, asyncio.run(run())


def test_a_corrupt_chunk_mid_csv_cuts_the_transfer_off_and_is_audited(
    therapist_client: UserClient, db: Session
) -> None:
    subject = make_subject(db)
    n_chunks = exports.CSV_BLOCK_ROWS // 50 + 20  # the corrupt chunk is past the first block
    row, _ = _record(db, subject, None, n_chunks)
    _flip(db, row.id, n_chunks - 5)
    sent, raised = _asgi_get(therapist_client, f"/api/v1/sessions/{row.id}/export.csv")
    assert sent[0]["type"] == "http.response.start" and sent[0]["status"] == 200
    bodies = [message for message in sent if message["type"] == "http.response.body"]
    text = b"".join(message.get("body", b"") for message in bodies).decode()
    # Rows went out, then the stream was cut: the application never said the body was
    # complete, and raised, so the server closes the connection without the final chunk.
    assert len(_parse_csv(text)) > exports.CSV_BLOCK_ROWS
    assert all(message.get("more_body", False) for message in bodies)
    corrupt = _cause(raised, TelemetryCorruptError)
    assert corrupt.seq == n_chunks - 5
    db.expire_all()
    audited = db.execute(
        sa.select(AuditEvent.action, AuditEvent.outcome, AuditEvent.detail)
        .where(AuditEvent.action == "export.csv")
        .order_by(AuditEvent.id)
    ).all()
    assert [(action, outcome) for action, outcome, _detail in audited] == [
        ("export.csv", "ok"), ("export.csv", "error"),
    ]  # fmt: skip
    assert audited[1].detail == {"session_id": row.id, "seq": n_chunks - 5}
    # Through the test client too, no response can be had as if it were complete.
    with pytest.raises(Exception) as info:  # the chain is checked below
        therapist_client.get(f"/api/v1/sessions/{row.id}/export.csv")
    assert _cause(info.value, TelemetryCorruptError).seq == n_chunks - 5


def _cause(exc: BaseException | None, kind: type[TelemetryCorruptError]) -> TelemetryCorruptError:
    """``exc`` or the exception in its chain of causes that is a ``kind``."""
    while exc is not None and not isinstance(exc, kind):
        exc = exc.__cause__ or exc.__context__
    assert exc is not None, f"no {kind.__name__} in the chain"
    return exc
