"""``helrr export fhir``: records that leave the product from the command line.

- ``export fhir --subject CODE --out FILE [--identity]``: the subject's FHIR R4 ``Bundle``
  (``backend.fhir``), pseudonymous unless ``--identity``; audited as the system's export.

The database comes from the settings (``DATABASE_URL`` …) and must be at the migration head.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any


def add_commands(subparsers: Any) -> None:
    export = subparsers.add_parser("export", help="records in exchange formats (FHIR R4)")
    kinds = export.add_subparsers(dest="export_kind", metavar="FORMAT", required=True)
    fhir = kinds.add_parser("fhir", help="a subject's sessions as a FHIR R4 Bundle (JSON)")
    fhir.add_argument("--subject", required=True, metavar="CODE", help="the subject's code")
    fhir.add_argument("--out", required=True, metavar="FILE", help="the JSON file to write")
    fhir.add_argument(
        "--identity", action="store_true",
        help="include the subject's name and date of birth (default: pseudonymous)",
    )  # fmt: skip
    fhir.set_defaults(handler=_export_fhir)


def _fail(message: str) -> int:
    print(f"helrr: error: {message}", file=sys.stderr)
    return 1


def _export_fhir(args: argparse.Namespace) -> int:
    import datetime as dt  # noqa: PLC0415

    import sqlalchemy as sa  # noqa: PLC0415

    from backend.audit import SYSTEM_ACTOR, record_audit  # noqa: PLC0415
    from backend.db import (  # noqa: PLC0415
        DatabaseError,
        check_migrations_current,
        make_engine,
        make_session_factory,
    )
    from backend.fhir_records import subject_fhir  # noqa: PLC0415
    from backend.models import Subject  # noqa: PLC0415
    from backend.settings import Settings  # noqa: PLC0415

    out = Path(args.out)
    if out.is_dir():
        raise ValueError(f"--out: {out} is a folder; name the file to write")
    settings = Settings()
    engine = make_engine(settings.database_url)
    try:
        check_migrations_current(engine)
        with make_session_factory(engine)() as db:
            subject = db.scalar(sa.select(Subject).where(Subject.code == args.subject))
            if subject is None:
                raise ValueError(f"--subject: no subject with code {args.subject!r}")
            bundle = subject_fhir(db, subject, system=settings.fhir_system,
                                  with_identity=args.identity, free_text=True,
                                  now=dt.datetime.now(dt.UTC))  # fmt: skip
            text = json.dumps(bundle, ensure_ascii=False, indent=1)
            try:
                out.parent.mkdir(parents=True, exist_ok=True)
                partial = out.with_name(out.name + ".part")
                partial.write_text(text, encoding="utf-8")
                partial.replace(out)
            except OSError as exc:
                return _fail(f"--out: cannot write {out}: {exc.strerror or exc}")
            record_audit(db, actor=SYSTEM_ACTOR, action="export.fhir", object_type="subject",
                         object_id=subject.id,
                         detail={"identity": args.identity, "via": "cli"})  # fmt: skip
            db.commit()
    except DatabaseError as exc:
        return _fail(str(exc))
    finally:
        engine.dispose()
    print(f"wrote {out}: {len(bundle['entry'])} resources of subject {args.subject}")
    return 0
