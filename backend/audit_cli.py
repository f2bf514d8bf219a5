"""``helrr audit verify``: check the audit log's hash chain (``backend.audit_chain``).

Prints one line: ``audit log intact: N events, hash chain verified`` (exit 0), or ``audit log
broken at event ID: why`` (exit 1), naming the first row that does not chain. The database is
the one the settings name (``DATABASE_URL`` / ``HELRR_DATA_DIR``), as for ``helrr serve``.
"""

from __future__ import annotations

import argparse
import logging
import sys
from typing import Any


def add_commands(subparsers: Any) -> None:
    """Register ``helrr audit …`` on the ``helrr`` parser's subparsers."""
    audit = subparsers.add_parser("audit", help="the audit log")
    commands = audit.add_subparsers(dest="audit_command", metavar="AUDIT_COMMAND", required=True)
    verify = commands.add_parser(
        "verify", help="check the audit log's hash chain; exit 1 naming the first broken row"
    )
    verify.set_defaults(handler=_verify)


def _verify(args: argparse.Namespace) -> int:
    from backend.audit import verify_audit_chain  # noqa: PLC0415 - keeps `helrr --help` fast
    from backend.db import (  # noqa: PLC0415
        DatabaseError,
        check_migrations_current,
        make_engine,
        make_session_factory,
    )
    from backend.settings import Settings  # noqa: PLC0415

    if not args.verbose:
        logging.getLogger("alembic").setLevel(logging.WARNING)
    engine = make_engine(Settings().database_url)
    try:
        check_migrations_current(engine)
        with make_session_factory(engine)() as db:
            result = verify_audit_chain(db)
    except DatabaseError as exc:
        print(f"helrr audit verify: error: {exc}", file=sys.stderr)
        return 2
    finally:
        engine.dispose()
    print(result.message, file=sys.stdout if result.ok else sys.stderr)
    return 0 if result.ok else 1
