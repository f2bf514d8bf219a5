"""Alembic environment: the URL comes from the backend's Settings (unless the caller set
``sqlalchemy.url``, as ``backend.db.alembic_config`` does), the metadata from the ORM base.

SQLite cannot ALTER most things, so autogenerate renders batch operations (``render_as_batch``).
"""

from __future__ import annotations

import logging

from alembic import context
from sqlalchemy import pool

from backend.db import make_engine
from backend.models import Base
from backend.settings import Settings

logger = logging.getLogger("alembic.env")

config = context.config
target_metadata = Base.metadata


def _url() -> str:
    url = config.get_main_option("sqlalchemy.url")
    if url:
        return url
    return Settings().database_url


def run_migrations_offline() -> None:
    """Emit the SQL to stdout instead of running it (``alembic upgrade --sql``)."""
    context.configure(
        url=_url(),
        target_metadata=target_metadata,
        literal_binds=True,
        render_as_batch=True,
        compare_type=True,
    )
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_online() -> None:
    engine = make_engine(_url(), poolclass=pool.NullPool)
    try:
        with engine.connect() as connection:
            context.configure(
                connection=connection,
                target_metadata=target_metadata,
                render_as_batch=True,
                compare_type=True,
            )
            with context.begin_transaction():
                context.run_migrations()
    finally:
        engine.dispose()


if context.is_offline_mode():
    run_migrations_offline()
else:
    run_migrations_online()
