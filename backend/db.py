"""Database engine, sessions and migrations.

SQLite (the embedded default) runs with WAL, ``synchronous=FULL`` and foreign keys on, set on
every new connection, since these are clinical records. PostgreSQL goes through psycopg 3
(``postgresql+psycopg://``). The migration scripts live in ``backend/migrations`` so that an
installed package carries them (``migrations/`` at the repository root points there).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Final

import sqlalchemy as sa
from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from alembic.util import CommandError
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session, sessionmaker

from backend.secret_box import SecretKeys
from backend.settings import Settings

logger = logging.getLogger(__name__)

MIGRATIONS_DIR: Final[Path] = Path(__file__).resolve().parent / "migrations"
SQLITE_BUSY_TIMEOUT_MS: Final[int] = 5000


class DatabaseError(Exception):
    """The database cannot be used as it is."""


class MigrationsNotCurrent(DatabaseError):  # noqa: N818 - reads as the condition
    """The database's schema revision is not the one this code expects."""


def _sqlite_on_connect(dbapi_connection: Any, _record: Any) -> None:
    cursor = dbapi_connection.cursor()
    try:
        # WAL survives in the file; the other two are per connection and must be set each time.
        cursor.execute("PRAGMA journal_mode=WAL")
        cursor.execute("PRAGMA synchronous=FULL")
        cursor.execute("PRAGMA foreign_keys=ON")
        cursor.execute(f"PRAGMA busy_timeout={SQLITE_BUSY_TIMEOUT_MS}")
    finally:
        cursor.close()


def make_engine(url: str, **kwargs: Any) -> Engine:
    """An engine for a SQLAlchemy URL, with the SQLite pragmas installed when it is SQLite.

    Args:
        url: ``sqlite:///path`` or ``postgresql+psycopg://user@host/db`` (as in Settings).
        kwargs: passed to :func:`sqlalchemy.create_engine`.
    """
    sa_url = sa.make_url(url)
    if sa_url.get_backend_name() == "sqlite":
        database = sa_url.database
        if database and database != ":memory:" and not database.startswith("file:"):
            Path(database).parent.mkdir(parents=True, exist_ok=True)
        connect_args = dict(kwargs.pop("connect_args", {}))
        # Sessions are used from FastAPI's thread pool, one thread at a time per connection.
        connect_args.setdefault("check_same_thread", False)
        engine = sa.create_engine(sa_url, connect_args=connect_args, **kwargs)
        sa.event.listen(engine, "connect", _sqlite_on_connect)
        return engine
    kwargs.setdefault("pool_pre_ping", True)
    return sa.create_engine(sa_url, **kwargs)


def engine_from_settings(settings: Settings) -> Engine:
    """The engine for ``settings.database_url``."""
    return make_engine(settings.database_url)


def make_session_factory(engine: Engine) -> sessionmaker[Session]:
    """Sessions bound to ``engine``; objects stay readable after commit (no reload per access)."""
    return sessionmaker(bind=engine, expire_on_commit=False)


def alembic_config(url: str, *, secret_keys: SecretKeys | None = None) -> Config:
    """An Alembic configuration for the packaged migration scripts and the given database.

    ``secret_keys`` (``backend.totp.secret_keys``) are the keys the migrations that seal or open
    TOTP secrets use; without them such a migration reads the settings from the environment.
    """
    config = Config()
    config.attributes["totp_secret_keys"] = secret_keys
    config.set_main_option("script_location", str(MIGRATIONS_DIR))
    # ConfigParser interpolation: a literal "%" (e.g. URL-encoded options) must be doubled.
    config.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return config


def head_revision() -> str:
    """The revision the code expects (the single head of the migration scripts)."""
    script = ScriptDirectory(str(MIGRATIONS_DIR))
    heads = script.get_heads()
    if len(heads) != 1:
        raise DatabaseError(f"the migration scripts have {len(heads)} heads; merge them")
    return heads[0]


def current_revision(engine: Engine) -> str | None:
    """The database's revision, or None when it has never been migrated."""
    with engine.connect() as connection:
        context = MigrationContext.configure(connection)
        return context.get_current_revision()


def check_migrations_current(engine: Engine) -> None:
    """Refuse a database whose schema is not at the code's head revision.

    Raises:
        MigrationsNotCurrent: with a message naming both revisions and the command to run.
    """
    expected = head_revision()
    try:
        current = current_revision(engine)
    except sa.exc.OperationalError as exc:
        raise DatabaseError(f"cannot open the database: {exc.orig}") from exc
    if current == expected:
        return
    if current is not None and not _is_known_revision(current):
        raise MigrationsNotCurrent(
            f"database is at revision {current}, which this code does not know "
            f"(it expects {expected}): the database was migrated by a newer version"
        )
    raise MigrationsNotCurrent(
        f"database is at revision {current or 'none (empty)'}, code expects {expected}: "
        "run `helrr db upgrade`"
    )


def _is_known_revision(revision: str) -> bool:
    try:
        return ScriptDirectory(str(MIGRATIONS_DIR)).get_revision(revision) is not None
    except CommandError:
        return False


def upgrade_database(
    url: str, revision: str = "head", *, secret_keys: SecretKeys | None = None
) -> None:
    """Apply the migration scripts to the database at ``url`` up to ``revision``
    (``secret_keys``: see :func:`alembic_config`)."""
    logger.info("upgrading the database to %s", revision)
    command.upgrade(alembic_config(url, secret_keys=secret_keys), revision)


def downgrade_database(url: str, revision: str, *, secret_keys: SecretKeys | None = None) -> None:
    """Revert the database at ``url`` to ``revision`` ("base" empties it)."""
    command.downgrade(alembic_config(url, secret_keys=secret_keys), revision)
