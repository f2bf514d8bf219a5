"""``helrr export fhir|parquet``: records that leave the product from the command line.

- ``export fhir --subject CODE --out FILE [--identity]``: the subject's FHIR R4 ``Bundle``
  (``backend.fhir``), pseudonymous unless ``--identity``; audited as the system's export.
- ``export parquet --session ID --out FILE``: one session's telemetry as Apache Parquet
  (``backend.parquet_export``), its chunks verified first; audited likewise.

The database comes from the settings (``DATABASE_URL`` …) and must be at the migration head.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from sqlalchemy.orm import Session

    from backend.settings import Settings


def add_commands(subparsers: Any) -> None:
    export = subparsers.add_parser(
        "export", help="records in exchange formats (FHIR R4, Apache Parquet)"
    )
    kinds = export.add_subparsers(dest="export_kind", metavar="FORMAT", required=True)
    fhir = kinds.add_parser("fhir", help="a subject's sessions as a FHIR R4 Bundle (JSON)")
    fhir.add_argument("--subject", required=True, metavar="CODE", help="the subject's code")
    fhir.add_argument("--out", required=True, metavar="FILE", help="the JSON file to write")
    fhir.add_argument(
        "--identity", action="store_true",
        help="include the subject's name and date of birth (default: pseudonymous)",
    )  # fmt: skip
    fhir.set_defaults(handler=_export_fhir)
    parquet = kinds.add_parser("parquet", help="a session's telemetry as Apache Parquet")
    parquet.add_argument("--session", required=True, type=int, metavar="ID",
                         help="the session's id")  # fmt: skip
    parquet.add_argument("--out", required=True, metavar="FILE", help="the .parquet file to write")
    parquet.set_defaults(handler=_export_parquet)


def _fail(message: str) -> int:
    print(f"helrr: error: {message}", file=sys.stderr)
    return 1


@contextmanager
def _database() -> Iterator[tuple[Session, Settings]]:
    """A session on the settings' database, refused while it is behind the migrations
    (``DatabaseError``, reported by the caller in one line)."""
    from backend.db import check_migrations_current, make_engine, make_session_factory  # noqa: PLC0415
    from backend.settings import Settings  # noqa: PLC0415

    settings = Settings()
    engine = make_engine(settings.database_url)
    try:
        check_migrations_current(engine)
        with make_session_factory(engine)() as db:
            yield db, settings
    finally:
        engine.dispose()


def _checked_out(path: str) -> Path:
    out = Path(path)
    if out.is_dir():
        raise ValueError(f"--out: {out} is a folder; name the file to write")
    return out


def _export_fhir(args: argparse.Namespace) -> int:
    import datetime as dt  # noqa: PLC0415

    import sqlalchemy as sa  # noqa: PLC0415

    from backend.audit import SYSTEM_ACTOR, record_audit  # noqa: PLC0415
    from backend.db import DatabaseError  # noqa: PLC0415
    from backend.fhir_records import subject_fhir  # noqa: PLC0415
    from backend.models import Subject  # noqa: PLC0415

    out = _checked_out(args.out)
    try:
        with _database() as (db, settings):
            subject = db.scalar(sa.select(Subject).where(Subject.code == args.subject))
            if subject is None:
                raise ValueError(f"--subject: no subject with code {args.subject!r}")
            bundle = subject_fhir(db, subject, system=settings.fhir_system,
                                  with_identity=args.identity, free_text=True,
                                  now=dt.datetime.now(dt.UTC))  # fmt: skip
            text = json.dumps(bundle, ensure_ascii=False, indent=1)
            try:
                _write_atomically(out, iter([text.encode("utf-8")]))
            except OSError as exc:
                return _fail(f"--out: cannot write {out}: {exc.strerror or exc}")
            record_audit(db, actor=SYSTEM_ACTOR, action="export.fhir", object_type="subject",
                         object_id=subject.id,
                         detail={"identity": args.identity, "via": "cli"})  # fmt: skip
            db.commit()
    except DatabaseError as exc:
        return _fail(str(exc))
    print(f"wrote {out}: {len(bundle['entry'])} resources of subject {args.subject}")
    return 0


def _write_atomically(out: Path, pieces: Iterator[bytes]) -> int:
    """Write ``pieces`` to ``out`` through a ``.part`` file renamed at the end; bytes written."""
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = out.with_name(out.name + ".part")
    size = 0
    try:
        with partial.open("wb") as f:
            for piece in pieces:
                f.write(piece)
                size += len(piece)
            f.flush()
            os.fsync(f.fileno())
        partial.replace(out)
    except BaseException:
        partial.unlink(missing_ok=True)
        raise
    return size


def _export_parquet(args: argparse.Namespace) -> int:
    from backend.audit import SYSTEM_ACTOR, record_audit  # noqa: PLC0415
    from backend.db import DatabaseError  # noqa: PLC0415
    from backend.models import Robot, Subject, TrainingSession  # noqa: PLC0415
    from backend.parquet_export import iter_parquet, session_metadata  # noqa: PLC0415
    from backend.telemetry_store import TelemetryCorruptError, check_intact  # noqa: PLC0415

    out = _checked_out(args.out)
    try:
        with _database() as (db, _settings):
            row = db.get(TrainingSession, args.session)
            if row is None:
                raise ValueError(f"--session: no session with id {args.session}")
            try:
                check_intact(db=db, session_id=row.id)
            except TelemetryCorruptError as exc:
                return _fail(str(exc))
            subject = db.get(Subject, row.subject_id)
            assert subject is not None  # a RESTRICT foreign key
            robot = db.get(Robot, row.robot_id) if row.robot_id is not None else None
            metadata = session_metadata(row=row, subject=subject, robot=robot)
            try:
                size = _write_atomically(
                    out, iter_parquet(db=db, session_id=row.id, metadata=metadata)
                )
            except OSError as exc:
                return _fail(f"--out: cannot write {out}: {exc.strerror or exc}")
            detail = {"via": "cli", "n_samples": row.n_samples}
            record_audit(db, actor=SYSTEM_ACTOR, action="export.parquet", object_type="session",
                         object_id=row.id, detail=detail)  # fmt: skip
            db.commit()
    except DatabaseError as exc:
        return _fail(str(exc))
    print(f"wrote {out}: {row.n_samples} samples of session {args.session}, {size} bytes")
    return 0
