"""Property test of the whole HTTP API against its own OpenAPI document (schemathesis), in
process on PostgreSQL, for what only it refuses (out-of-range integers, NUL characters).

The full run — every check, 50 cases per operation, the stateful phase — goes against a live
``helrr serve`` on SQLite in ``test_openapi_live.py``; this one keeps 10 cases per operation,
authenticated as an admin with a personal API token. No response may be a 5xx and
every response must match the documented schema (status code, content type, body). Before each
request the admin is made an active admin again, with a working token, because the generated
requests themselves may revoke the token, demote, deactivate or delete the account (once they
created another admin) or sign it out.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
import schemathesis
from fastapi import FastAPI
from hypothesis import HealthCheck, settings
from schemathesis.checks import (
    content_type_conformance,
    not_a_server_error,
    response_schema_conformance,
    status_code_conformance,
)
from sqlalchemy import select
from sqlalchemy.engine import Engine

from backend.app import create_app
from backend.db import make_engine
from backend.models import ApiToken, User
from backend.security import hash_token, new_token, token_display_prefix
from tests.backend.conftest import FakeClock, delete_all_rows, make_test_settings
from tests.factories import make_user

pytestmark = pytest.mark.slow

CHECKS = [
    not_a_server_error,
    response_schema_conformance,
    status_code_conformance,
    content_type_conformance,
]


def _fuzz_app(
    url: str, engines: dict[str, Engine], data_dir: Path, clock: FakeClock
) -> Iterator[FastAPI]:
    engine = engines.get(url)
    if engine is None:
        engine = engines[url] = make_engine(url)
    delete_all_rows(engine)
    app = create_app(make_test_settings(data_dir, url), clock=clock)
    try:
        yield app
    finally:
        app.state.engine.dispose()


@pytest.fixture
def postgres_app(
    _postgres_database: str,
    _cleaning_engines: dict[str, Engine],
    tmp_path: Path,
    clock: FakeClock,
) -> Iterator[FastAPI]:
    yield from _fuzz_app(_postgres_database, _cleaning_engines, tmp_path / "data", clock)


class AdminCredentials:
    """An admin account and token that each generated request gets back in working order."""

    def __init__(self, app: FastAPI) -> None:
        self._factory = app.state.session_factory
        self._made = 0
        self._token = ""
        self.user_id = self._make_admin()

    def _make_admin(self) -> int:
        self._made += 1
        with self._factory() as db:
            return make_user(db, username=f"fuzz-admin-{self._made}", role="admin").id

    def fresh_headers(self) -> dict[str, str]:
        """Headers with a working admin token; writes only when a request broke something."""
        with self._factory() as db:
            user = db.get(User, self.user_id)
            if user is None:  # deleted by a generated request, once another admin existed
                self.user_id = self._make_admin()
                user = db.get(User, self.user_id)
                assert user is not None
            if (user.role, user.active, user.locked_until) != ("admin", True, None):
                user.role, user.active, user.locked_until = "admin", True, None
                db.commit()
            row = db.scalar(select(ApiToken).where(ApiToken.token_hash == hash_token(self._token)))
            if row is None or row.revoked_at is not None or row.user_id != user.id:
                self._token = new_token("personal")
                db.add(
                    ApiToken(
                        user_id=user.id,
                        name="fuzz",
                        token_hash=hash_token(self._token),
                        prefix=token_display_prefix(self._token),
                    )
                )
                db.commit()
        return {"Authorization": f"Bearer {self._token}"}


@pytest.fixture
def postgres_admin(postgres_app: FastAPI) -> AdminCredentials:
    return AdminCredentials(postgres_app)


@pytest.fixture
def postgres_schema(postgres_app: FastAPI) -> schemathesis.BaseSchema:
    return schemathesis.openapi.from_asgi("/api/v1/openapi.json", postgres_app)


HEALTH_CHECKS = [
    HealthCheck.function_scoped_fixture,
    HealthCheck.too_slow,
    HealthCheck.filter_too_much,
    HealthCheck.data_too_large,
]


@pytest.mark.postgres
@schemathesis.pytest.from_fixture("postgres_schema").parametrize()
@settings(max_examples=10, deadline=None, suppress_health_check=HEALTH_CHECKS)
def test_api_conforms_to_its_schema_on_postgres(
    case: schemathesis.Case, postgres_admin: AdminCredentials
) -> None:
    """Fewer cases: this catches what only PostgreSQL refuses (e.g. out-of-range integers)."""
    case.call_and_validate(headers=postgres_admin.fresh_headers(), checks=CHECKS)
