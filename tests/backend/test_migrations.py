from __future__ import annotations

import datetime as dt

import pytest
import sqlalchemy as sa
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from fastapi.testclient import TestClient

from backend.app import create_app
from backend.db import (
    MigrationsNotCurrent,
    check_migrations_current,
    current_revision,
    downgrade_database,
    head_revision,
    make_engine,
    upgrade_database,
)
from backend.models import Base
from backend.secret_box import SecretKeys
from backend.totp import KEY_PURPOSE, open_secret
from helrr.cli import main
from tests.backend.conftest import make_test_settings


def _differences(url: str) -> list[object]:
    engine = make_engine(url)
    try:
        with engine.connect() as connection:
            context = MigrationContext.configure(connection, opts={"compare_type": True})
            return list(compare_metadata(context, Base.metadata))
    finally:
        engine.dispose()


def test_models_and_migrations_agree(db_url: str) -> None:
    assert _differences(db_url) == []


def test_upgrade_creates_every_table_and_downgrade_removes_them(empty_db_url: str) -> None:
    upgrade_database(empty_db_url)
    engine = make_engine(empty_db_url)
    try:
        tables = set(sa.inspect(engine).get_table_names())
        assert set(Base.metadata.tables) <= tables
        assert current_revision(engine) == head_revision()
        downgrade_database(empty_db_url, "base")
        assert set(sa.inspect(engine).get_table_names()) & set(Base.metadata.tables) == set()
        upgrade_database(empty_db_url)
        assert current_revision(engine) == head_revision()
    finally:
        engine.dispose()


def test_an_empty_database_is_refused_with_the_command_to_run(empty_db_url: str) -> None:
    engine = make_engine(empty_db_url)
    try:
        with pytest.raises(MigrationsNotCurrent) as caught:
            check_migrations_current(engine)
        message = str(caught.value)
        assert "database is at revision none" in message
        assert f"code expects {head_revision()}" in message
        assert "run `helrr db upgrade`" in message
        upgrade_database(empty_db_url)
        check_migrations_current(engine)
    finally:
        engine.dispose()


def test_a_database_at_an_unknown_revision_is_refused(empty_db_url: str) -> None:
    upgrade_database(empty_db_url)
    engine = make_engine(empty_db_url)
    try:
        with engine.begin() as connection:
            connection.execute(sa.text("UPDATE alembic_version SET version_num = 'f00dfeed'"))
        with pytest.raises(MigrationsNotCurrent, match="f00dfeed, which this code does not know"):
            check_migrations_current(engine)
    finally:
        engine.dispose()


def test_the_app_refuses_to_start_on_an_unmigrated_database(
    empty_db_url: str, tmp_path: object
) -> None:
    app = create_app(make_test_settings(f"{tmp_path}/data", empty_db_url))
    with pytest.raises(MigrationsNotCurrent, match="run `helrr db upgrade`"), TestClient(app):
        pass
    app.state.engine.dispose()


def test_cli_db_upgrade_current_and_serve_refusal(
    empty_db_url: str,
    tmp_path: object,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.setenv("DATABASE_URL", empty_db_url)
    monkeypatch.setenv("HELRR_DATA_DIR", f"{tmp_path}/data")

    assert main(["db", "current"]) == 1
    assert "behind: run `helrr db upgrade`" in capsys.readouterr().out

    # `serve` on a database behind the code stops before binding a port, with one line.
    assert main(["serve", "--port", "1"]) == 1
    err = capsys.readouterr().err
    assert "code expects" in err and "run `helrr db upgrade`" in err
    assert "Traceback" not in err

    assert main(["db", "upgrade"]) == 0
    assert f"database is at revision {head_revision()}" in capsys.readouterr().out
    assert main(["db", "current"]) == 0
    assert "up to date" in capsys.readouterr().out


def test_revision_0005_seals_existing_totp_secrets_and_its_downgrade_opens_them(
    empty_db_url: str,
) -> None:
    keys = SecretKeys.derive("the server's secret key, long enough", purpose=KEY_PURPOSE)
    plain = "JBSWY3DPEHPK3PXPJBSWY3DPEHPK3PXP"
    upgrade_database(empty_db_url, "0004")
    engine = make_engine(empty_db_url)
    users = sa.table("users", sa.column("id"), sa.column("totp_secret"))

    def secrets_by_id() -> dict[int, str | None]:
        with engine.connect() as connection:
            return dict(connection.execute(sa.select(users.c.id, users.c.totp_secret)).all())

    try:
        with engine.begin() as connection:
            for user_id, secret in ((1, plain), (2, None)):
                connection.execute(
                    sa.text(
                        "INSERT INTO users (id, username, display_name, password_hash, role, "
                        "active, failed_logins, created_at, totp_secret, totp_enabled) VALUES "
                        "(:id, :name, '', 'x', 'admin', true, 0, :now, :secret, true)"
                    ),
                    {"id": user_id, "name": f"admin{user_id}", "now": dt.datetime.now(dt.UTC),
                     "secret": secret},
                )  # fmt: skip
        upgrade_database(empty_db_url, "0005", secret_keys=keys)
        stored = secrets_by_id()
        assert stored[2] is None
        assert stored[1] is not None and stored[1].startswith("v1:") and plain not in stored[1]
        assert open_secret(stored[1], user_id=1, keys=keys) == (plain, False)
        # The later revisions build on it: at the head the schema is the models' exactly.
        upgrade_database(empty_db_url, "head", secret_keys=keys)
        assert _differences(empty_db_url) == []
        downgrade_database(empty_db_url, "0005", secret_keys=keys)
        assert secrets_by_id() == stored

        with pytest.raises(RuntimeError, match="cannot open the TOTP secret of user 1"):
            downgrade_database(
                empty_db_url, "0004",
                secret_keys=SecretKeys.derive("another key entirely", purpose=KEY_PURPOSE),
            )  # fmt: skip
        assert secrets_by_id()[1] == stored[1]  # nothing half-converted
        downgrade_database(empty_db_url, "0004", secret_keys=keys)
        assert secrets_by_id() == {1: plain, 2: None}
    finally:
        engine.dispose()
