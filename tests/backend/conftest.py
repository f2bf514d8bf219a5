"""Backend test fixtures, on a real database: SQLite always, PostgreSQL when
``HELRR_TEST_POSTGRES_URL`` names one (``scripts/test`` makes it mandatory in CI).

- ``db_url`` is parametrized ``[sqlite]`` / ``[postgres]``; everything built on it (``settings``,
  ``app``, the clients, ``db``) runs once per database. Each database is migrated once per test
  session; rows are deleted before every test.
- Several engineers share one PostgreSQL ``test`` database, so each test session works in a
  schema of its own (``helrr_<pid>_<random>``, reached through ``search_path``) and drops it.
- ``clock`` runs with real time plus an offset that ``clock.advance(seconds)`` moves forward;
  the app uses it for sessions, lockouts and token expiry.
- ``client`` is not signed in; ``admin_client``, ``therapist_client``, ``researcher_client``
  signed in through the real login route and send the CSRF header (``.user`` is their User,
  ``.password`` their password); ``robot_client`` carries the ``robot``'s token.
- ``empty_db_url`` is a fresh, unmigrated database (per test) for migration tests.

Read what a request wrote with ``db.expire_all()`` first: ``db`` keeps objects it has loaded.
"""

from __future__ import annotations

import datetime as dt
import os
import secrets
from collections.abc import Callable, Iterator

import pytest
import sqlalchemy as sa
from fastapi import FastAPI
from fastapi.testclient import TestClient
from pydantic import SecretStr
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session

from backend.app import create_app
from backend.db import make_engine, make_session_factory, upgrade_database
from backend.models import Base, Robot, Role, User
from backend.security import CSRF_COOKIE, CSRF_HEADER, new_token
from backend.settings import Settings
from tests.factories import DEFAULT_PASSWORD, make_robot, make_user

POSTGRES_ENV = "HELRR_TEST_POSTGRES_URL"


def postgres_base_url() -> str | None:
    """The PostgreSQL URL given to the test run, normalised to psycopg 3, or None."""
    url = os.environ.get(POSTGRES_ENV, "").strip()
    if not url:
        return None
    for prefix in ("postgres://", "postgresql://"):
        if url.startswith(prefix):
            return "postgresql+psycopg://" + url[len(prefix) :]
    return url


def url_with_search_path(url: str, schema: str) -> str:
    """``url`` with every connection's ``search_path`` set to ``schema``."""
    sa_url = sa.make_url(url).update_query_dict({"options": f"-csearch_path={schema}"})
    return sa_url.render_as_string(hide_password=False)


class PostgresSchemas:
    """Creates private schemas in the shared test database, and drops them all at the end."""

    def __init__(self, base_url: str) -> None:
        self.base_url = base_url
        self._admin = make_engine(base_url, poolclass=sa.pool.NullPool)
        self._schemas: list[str] = []

    def create(self) -> str:
        """A new empty schema; returns the URL whose connections use it."""
        schema = f"helrr_{os.getpid()}_{secrets.token_hex(4)}"
        with self._admin.begin() as connection:
            connection.execute(sa.text(f'CREATE SCHEMA "{schema}"'))
        self._schemas.append(schema)
        return url_with_search_path(self.base_url, schema)

    def drop_all(self) -> None:
        with self._admin.begin() as connection:
            for schema in self._schemas:
                connection.execute(sa.text(f'DROP SCHEMA IF EXISTS "{schema}" CASCADE'))
        self._schemas.clear()
        self._admin.dispose()


@pytest.fixture(scope="session")
def postgres_schemas() -> Iterator[PostgresSchemas]:
    base = postgres_base_url()
    if base is None:
        pytest.skip(f"{POSTGRES_ENV} is not set")
    schemas = PostgresSchemas(base)
    try:
        yield schemas
    finally:
        schemas.drop_all()


@pytest.fixture(scope="session")
def _sqlite_database(tmp_path_factory: pytest.TempPathFactory) -> str:
    url = f"sqlite:///{tmp_path_factory.mktemp('sqlite') / 'helrr.db'}"
    upgrade_database(url)
    return url


@pytest.fixture(scope="session")
def _postgres_database(postgres_schemas: PostgresSchemas) -> str:
    url = postgres_schemas.create()
    upgrade_database(url)
    return url


@pytest.fixture(scope="session")
def _cleaning_engines() -> Iterator[dict[str, Engine]]:
    engines: dict[str, Engine] = {}
    yield engines
    for engine in engines.values():
        engine.dispose()


def delete_all_rows(engine: Engine) -> None:
    """Empty every table, the append-only audit tables too: their triggers are bypassed the
    way only a database owner can (a superuser's ``session_replication_role`` on PostgreSQL;
    dropping and recreating the triggers on SQLite)."""
    with engine.begin() as connection:
        sqlite_triggers: list[tuple[str, str]] = []
        if engine.dialect.name == "postgresql":
            connection.execute(sa.text("SET LOCAL session_replication_role = replica"))
        else:
            sqlite_triggers = [
                (name, sql)
                for name, sql in connection.execute(
                    sa.text("SELECT name, sql FROM sqlite_master WHERE type = 'trigger'")
                )
            ]
            for name, _sql in sqlite_triggers:
                connection.execute(sa.text(f'DROP TRIGGER "{name}"'))
        for table in reversed(Base.metadata.sorted_tables):
            connection.execute(table.delete())
        for _name, sql in sqlite_triggers:
            connection.execute(sa.text(sql))


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def db_url(request: pytest.FixtureRequest, _cleaning_engines: dict[str, Engine]) -> str:
    """A migrated database with no rows: SQLite, then PostgreSQL (skipped when not configured)."""
    url: str = request.getfixturevalue(f"_{request.param}_database")
    engine = _cleaning_engines.get(url)
    if engine is None:
        engine = _cleaning_engines[url] = make_engine(url)
    delete_all_rows(engine)
    return url


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def empty_db_url(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> str:
    """A fresh database that has never been migrated (a new file, or a new schema)."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path_factory.mktemp('empty') / 'helrr.db'}"
    schemas: PostgresSchemas = request.getfixturevalue("postgres_schemas")
    return schemas.create()


class FakeClock:
    """Real time plus an offset that tests move forward (aware UTC datetimes)."""

    def __init__(self) -> None:
        self.offset = dt.timedelta()

    def __call__(self) -> dt.datetime:
        return dt.datetime.now(dt.UTC) + self.offset

    def advance(self, seconds: float) -> None:
        self.offset += dt.timedelta(seconds=seconds)


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


def make_test_settings(
    data_dir: os.PathLike[str] | str, database_url: str, **overrides: object
) -> Settings:
    """Settings for tests: a throwaway data dir and secret, cheap password hashing."""
    values: dict[str, object] = {
        "data_dir": data_dir,
        "database_url": database_url,
        "secret_key": SecretStr(secrets.token_urlsafe(32)),
        "environment": "development",
        "argon2_time_cost": 1,
        "argon2_memory_kib": 8,
        "argon2_parallelism": 1,
    }
    values.update(overrides)
    return Settings(**values)  # type: ignore[arg-type]


@pytest.fixture
def settings(tmp_path: os.PathLike[str], db_url: str) -> Settings:
    return make_test_settings(os.path.join(tmp_path, "data"), db_url)


@pytest.fixture
def app(settings: Settings, clock: FakeClock) -> Iterator[FastAPI]:
    application = create_app(settings, clock=clock)
    yield application
    application.state.engine.dispose()


@pytest.fixture
def db(app: FastAPI, db_url: str) -> Iterator[Session]:
    """A session on the app's database, for factories and for checking what requests stored.

    It has an engine of its own (no pool): a client leaving its ``with`` block disposes the
    app's engine, and a connection this session still held would then leak, unclosed.
    """
    engine = make_engine(db_url, poolclass=sa.pool.NullPool)
    try:
        with make_session_factory(engine)() as session:
            yield session
    finally:
        engine.dispose()


@pytest.fixture
def client(app: FastAPI) -> Iterator[TestClient]:
    """A client with no credentials."""
    with TestClient(app) as test_client:
        yield test_client


class UserClient(TestClient):
    """A TestClient signed in as ``user`` (cookie session + CSRF header)."""

    user: User
    password: str


def login_client(app: FastAPI, user: User, password: str = DEFAULT_PASSWORD) -> UserClient:
    """A new client signed in through ``POST /api/v1/auth/login`` as ``user``."""
    test_client = UserClient(app)
    response = test_client.post(
        "/api/v1/auth/login", json={"username": user.username, "password": password}
    )
    assert response.status_code == 200, response.text
    test_client.headers[CSRF_HEADER] = test_client.cookies[CSRF_COOKIE]
    test_client.user = user
    test_client.password = password
    return test_client


@pytest.fixture
def user_client_factory(app: FastAPI, db: Session) -> Iterator[Callable[..., UserClient]]:
    """``factory(role="therapist", **make_user_overrides)``: a new user, signed in."""
    made: list[UserClient] = []

    def factory(role: Role = "therapist", **overrides: object) -> UserClient:
        user = make_user(db, role=role, **overrides)  # type: ignore[arg-type]
        test_client = login_client(app, user)
        test_client.__enter__()
        made.append(test_client)
        return test_client

    yield factory
    for test_client in made:
        test_client.__exit__(None, None, None)


@pytest.fixture
def admin_client(user_client_factory: Callable[..., UserClient]) -> UserClient:
    return user_client_factory("admin")


@pytest.fixture
def therapist_client(user_client_factory: Callable[..., UserClient]) -> UserClient:
    return user_client_factory("therapist")


@pytest.fixture
def researcher_client(user_client_factory: Callable[..., UserClient]) -> UserClient:
    return user_client_factory("researcher")


@pytest.fixture
def robot_token() -> str:
    return new_token("robot")


@pytest.fixture
def robot(db: Session, robot_token: str) -> Robot:
    """A registered robot whose token is ``robot_token``."""
    return make_robot(db, token=robot_token)


@pytest.fixture
def robot_client(app: FastAPI, robot: Robot, robot_token: str) -> Iterator[TestClient]:
    """A client authenticating as ``robot`` with its token."""
    with TestClient(app, headers={"Authorization": f"Bearer {robot_token}"}) as test_client:
        yield test_client
