"""Session exports, streamed: telemetry as CSV, the session record as JSON, a zip per subject.

CSV (``session-<id>.csv``)
    UTF-8, comma-separated, ``\\n`` line ends, nothing quoted (every value is a number). One
    header row holding the column names of ``controller.telemetry.TELEMETRY_COLUMNS`` in that
    order, then one row per stored sample in tick order. There are no comment lines, so any CSV
    reader takes the file as it is. Each name ends in its unit (``_mm`` millimetres, ``_mm_s``
    mm/s, ``_n`` newtons, ``_s`` seconds; ``tick``, ``state``, ``phase``, ``flags``,
    ``path_phase`` and ``cycles`` are dimensionless); the JSON export's ``telemetry.columns``
    lists every column's name, dtype, unit, description and ``decimals``. Integers are written
    in decimal; floats rounded to their column's resolution (``backend.csv_format``:
    ``COLUMN_DECIMALS``, e.g. lengths to 0.001 mm), trailing zeros dropped, a non-finite sample
    as ``nan``, ``inf`` or ``-inf``. A gap in the stored ticks is a jump in ``tick``, never a
    filled row.

JSON (``session-<id>.json``), format ``helrr-session-export-v1``
    ``session`` (plan, status, times), ``subject`` (pseudonymous fields only), the
    ``parameter_changes`` and ``safety_events`` in tick order, the ``questionnaire`` (feeling,
    score, Borg CR10 exertion ``borg_cr10`` and pain ``pain_nrs``, each null when not asked), the
    controller's ``summary`` (features), and ``telemetry``: completeness, gaps, the session
    checksum as computed at export and as stored at the summary, and the column table.

Zip (``subject-<code>.zip``)
    ``subject-<code>/subject.json`` and, per session, ``session-<id>.json`` and
    ``session-<id>.csv`` (deflated), written through a streaming zip writer (sizes in data
    descriptors), so neither the archive nor a session's CSV is ever held whole.

No export carries identifying details (the ``subject_identities`` row) for any role;
free-text fields (subject notes, questionnaire comments) only go to admins and the subject's
care team (``free_text``), since free text may name a person. Every chunk's checksum is
verified before the first byte is sent and again while streaming; corrupt data raises
``TelemetryCorruptError``.
"""

from __future__ import annotations

import datetime as dt
import json
import logging
import re
import zipfile
from collections.abc import Iterable, Iterator, Sequence
from typing import Any, Final

import sqlalchemy as sa
from sqlalchemy.orm import Session

from backend.csv_format import COLUMN_DECIMALS, csv_header, format_rows
from backend.models import (
    ParameterChange,
    Questionnaire,
    Robot,
    SafetyEvent,
    Subject,
    TrainingSession,
)
from backend.prefetch import prefetched
from backend.telemetry.blocks import iter_blocks
from backend.telemetry.reads import check_column_names
from backend.telemetry_store import (
    CODEC_V1,
    expected_from_summary,
    verify_session,
)
from controller.telemetry import COLUMN_NAMES, TELEMETRY_COLUMNS

logger = logging.getLogger(__name__)

JSON_FORMAT: Final = "helrr-session-export-v1"
CSV_BLOCK_ROWS: Final = 8192
"""Samples formatted at once (≈ 1.4 MB of text): large enough for numpy to pay off."""
_SAFE_NAME: Final = re.compile(r"[^A-Za-z0-9._-]")
ZIP_LEVEL: Final = 1
"""Deflate level of zip members: on this CSV, level 1 runs ~5x faster than the default 6 for
an archive ~7 % larger (bench/bench_export.py)."""


def iter_csv(
    *, db: Session, session_id: int, names: Sequence[str] = COLUMN_NAMES
) -> Iterator[bytes]:
    """The session's telemetry as CSV (UTF-8 bytes), in pieces of about ``CSV_BLOCK_ROWS``
    rows, each column at its resolution (``backend.csv_format``).

    Reads one stored chunk at a time and formats ``CSV_BLOCK_ROWS`` samples at once, so memory
    stays bounded whatever the session length. Raises ``TelemetryCorruptError`` when a chunk
    fails its checksum.
    """
    yield csv_header(names).encode()
    checked = check_column_names(names)
    # Reading and inflating the next block overlaps formatting this one (backend.prefetch).
    blocks = prefetched(
        lambda: iter_blocks(db=db, session_id=session_id, names=checked, block_rows=CSV_BLOCK_ROWS)
    )
    for block in blocks:
        yield format_rows(block, names)


def _iso(value: dt.datetime | None) -> str | None:
    return None if value is None else value.isoformat()


def _subject_json(subject: Subject, *, free_text: bool) -> dict[str, Any]:
    record: dict[str, Any] = {
        "code": subject.code,
        "sex": subject.sex,
        "birth_year": subject.birth_year,
        "height_mm": subject.height_mm,
        "weight_kg": subject.weight_kg,
        "thigh_length_mm": subject.thigh_length_mm,
        "calf_length_mm": subject.calf_length_mm,
        "rom_hip_flexion_deg": subject.rom_hip_flexion_deg,
        "rom_hip_extension_deg": subject.rom_hip_extension_deg,
        "rom_knee_flexion_deg": subject.rom_knee_flexion_deg,
        "rom_knee_extension_deg": subject.rom_knee_extension_deg,
        "affected_side": subject.affected_side,
        "diagnosis": subject.diagnosis,
        "erased": subject.erased_at is not None,
    }
    if free_text:
        record["notes"] = subject.notes
    return record


def subject_record(subject: Subject, *, free_text: bool) -> dict[str, Any]:
    """The pseudonymous subject fields an export carries (no identity; free text only with
    ``free_text``)."""
    return {
        "format": JSON_FORMAT,
        "subject": _subject_json(subject, free_text=free_text),
    }


def session_record(
    *, db: Session, row: TrainingSession, free_text: bool, now: dt.datetime
) -> dict[str, Any]:
    """The JSON export of one session (see the module docstring), JSON-ready.

    Verifies the telemetry's completeness from chunk metadata (the payloads are checked by the
    caller before streaming). ``free_text`` decides whether free-text fields are included.
    """
    subject = db.get(Subject, row.subject_id)
    assert subject is not None  # a foreign key with ON DELETE RESTRICT
    robot_name = (
        None
        if row.robot_id is None
        else db.scalar(sa.select(Robot.name).where(Robot.id == row.robot_id))
    )
    changes = db.scalars(
        sa.select(ParameterChange)
        .where(ParameterChange.session_id == row.id)
        .order_by(ParameterChange.tick, ParameterChange.id)
    )
    events = db.scalars(
        sa.select(SafetyEvent)
        .where(SafetyEvent.session_id == row.id)
        .order_by(SafetyEvent.tick, SafetyEvent.id)
    )
    answer = db.scalar(sa.select(Questionnaire).where(Questionnaire.session_id == row.id))
    expected = None if row.summary is None else expected_from_summary(row.summary)
    completeness = verify_session(db=db, session_id=row.id, expected=expected)
    questionnaire: dict[str, Any] | None = None
    if answer is not None:
        questionnaire = {
            "feeling": answer.feeling,
            "score": answer.score,
            "borg_cr10": answer.borg_cr10,
            "pain_nrs": answer.pain_nrs,
            "answered_by_id": answer.answered_by_id,
            "answered_at": _iso(answer.answered_at),
        }
        if free_text:
            questionnaire["comment"] = answer.comment
    return {
        "format": JSON_FORMAT,
        "exported_at": now.isoformat(),
        "session": {
            "id": row.id,
            "subject_code": subject.code,
            "robot_name": robot_name,
            "therapist_id": row.therapist_id,
            "mode": row.mode,
            "trajectory": row.trajectory,
            "direction": row.direction,
            "program": row.program,
            "params_at_start": row.params_at_start,
            "params_current": row.params_current,
            "duration_target_s": row.duration_target_s,
            "cycle_target": row.cycle_target,
            "status": row.status,
            "synthetic": row.synthetic,
            "created_at": _iso(row.created_at),
            "started_at": _iso(row.started_at),
            "ended_at": _iso(row.ended_at),
        },
        "subject": _subject_json(subject, free_text=free_text),
        "parameter_changes": [
            {
                "tick": change.tick,
                "time_s": change.time_s,
                "before": change.before,
                "after": change.after,
                "source": change.source,
                "changed_by_id": change.changed_by_id,
                "created_at": _iso(change.created_at),
            }
            for change in changes
        ],
        "safety_events": [
            {
                "tick": event.tick,
                "time_s": event.time_s,
                "kind": event.kind,
                "value": event.value,
                "threshold": event.threshold,
                "message": event.message,
            }
            for event in events
        ],
        "questionnaire": questionnaire,
        "summary": row.summary,
        "telemetry": {
            "csv": csv_filename(row.id),
            "codec": CODEC_V1,
            "n_chunks": completeness.n_chunks,
            "n_samples": completeness.n_samples,
            "first_tick": completeness.first_tick,
            "last_tick": completeness.last_tick,
            "complete": completeness.complete,
            "problems": list(completeness.problems),
            "gaps": [list(gap) for gap in completeness.gaps],
            "checksum": completeness.checksum,
            "stored_checksum": row.checksum,
            "telemetry_complete_at_summary": row.telemetry_complete,
            "checksum_definition": "sha256 of the chunk checksums (sha256 hex of each chunk's "
            "uncompressed column bytes) concatenated in seq order",
            "columns": [
                {
                    "name": column.name,
                    "dtype": column.dtype,
                    "unit": column.unit,
                    "description": column.description,
                    "decimals": COLUMN_DECIMALS.get(column.name),
                }
                for column in TELEMETRY_COLUMNS
            ],
        },
    }


def dumps(record: dict[str, Any]) -> bytes:
    """A record as UTF-8 JSON; a non-finite number in it is a bug, not data, and raises."""
    return json.dumps(record, ensure_ascii=False, allow_nan=False, indent=2).encode("utf-8")


def csv_filename(session_id: int) -> str:
    return f"session-{session_id}.csv"


def json_filename(session_id: int) -> str:
    return f"session-{session_id}.json"


def safe_name(text: str) -> str:
    """``text`` with everything but letters, digits, ``.``, ``_`` and ``-`` replaced by ``_``."""
    return _SAFE_NAME.sub("_", text) or "_"


class _Sink:
    """A write-only file object collecting what ``zipfile`` writes, for the caller to take.

    Having no ``tell``/``seek`` makes ``zipfile`` write a streamable archive (data descriptors
    after each member) instead of seeking back to patch headers.
    """

    def __init__(self) -> None:
        self._parts: list[bytes] = []

    def write(self, data: bytes, /) -> int:
        self._parts.append(bytes(data))
        return len(data)

    def flush(self) -> None:
        """Nothing to flush: the caller takes the bytes."""

    def close(self) -> None:
        """Nothing to release."""

    def take(self) -> bytes:
        data = b"".join(self._parts)
        self._parts.clear()
        return data


def _zip_info(name: str, when: dt.datetime) -> zipfile.ZipInfo:
    info = zipfile.ZipInfo(name, date_time=when.timetuple()[:6])
    info.compress_type = zipfile.ZIP_DEFLATED
    # Python 3.13 names this ``compress_level``; 3.11 and 3.12 only have the private attribute.
    info._compresslevel = ZIP_LEVEL  # type: ignore[attr-defined]
    info.external_attr = 0o644 << 16
    return info


def iter_subject_zip(
    *,
    db: Session,
    subject: Subject,
    sessions: Iterable[TrainingSession],
    free_text: bool,
    now: dt.datetime,
    extra_members: Sequence[tuple[str, bytes]] = (),
) -> Iterator[bytes]:
    """A zip bundle of a subject's sessions, as a stream of bytes (see the module docstring).

    ``extra_members`` (name, content) go into the subject's folder after ``subject.json``
    (the FHIR bundle, ``fhir-bundle.json``).

    Each session's CSV is compressed as it is generated, chunk by chunk. Raises
    ``TelemetryCorruptError`` when a chunk fails its checksum (the caller verifies first).
    """
    folder = f"subject-{safe_name(subject.code)}"
    sink = _Sink()
    # Timestamps of zip members are local-free wall time; the export time in UTC is honest.
    stamp = now.astimezone(dt.UTC)
    with zipfile.ZipFile(
        sink, mode="w", compression=zipfile.ZIP_DEFLATED, compresslevel=ZIP_LEVEL
    ) as archive:
        archive.writestr(
            _zip_info(f"{folder}/subject.json", stamp),
            dumps(subject_record(subject, free_text=free_text)),
        )
        for name, content in extra_members:
            archive.writestr(_zip_info(f"{folder}/{name}", stamp), content)
        yield sink.take()
        for row in sessions:
            record = session_record(db=db, row=row, free_text=free_text, now=now)
            archive.writestr(_zip_info(f"{folder}/{json_filename(row.id)}", stamp), dumps(record))
            yield sink.take()
            info = _zip_info(f"{folder}/{csv_filename(row.id)}", stamp)
            with archive.open(info, mode="w", force_zip64=True) as member:
                for text in iter_csv(db=db, session_id=row.id):
                    member.write(text)
                    data = sink.take()
                    if data:
                        yield data
            yield sink.take()
    yield sink.take()
