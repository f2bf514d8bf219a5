"""Property test of the whole HTTP API against its own OpenAPI document (schemathesis).

Every operation gets 50 generated requests, authenticated as an admin with a personal API
token; no response may be a 5xx and every response must match the documented schema (status
code, content type, body). Before each request the admin is made active and an admin again,
and given a fresh token, because the generated requests themselves may revoke the token,
demote or deactivate the account (after creating another admin) or sign it out.
"""

from __future__ import annotations

from collections.abc import Iterator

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

from backend.db import make_engine
from backend.models import ApiToken, User
from backend.security import hash_token, new_token, token_display_prefix
from tests.backend.conftest import delete_all_rows
from tests.factories import make_user

pytestmark = pytest.mark.slow

CHECKS = [
    not_a_server_error,
    response_schema_conformance,
    status_code_conformance,
    content_type_conformance,
]


@pytest.fixture(params=["sqlite"])
def db_url(request: pytest.FixtureRequest, _cleaning_engines: dict[str, Engine]) -> str:
    """SQLite only: 50 cases per operation on both databases would take minutes."""
    url: str = request.getfixturevalue("_sqlite_database")
    engine = _cleaning_engines.get(url)
    if engine is None:
        engine = _cleaning_engines[url] = make_engine(url)
    delete_all_rows(engine)
    return url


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
def admin_credentials(app: FastAPI) -> AdminCredentials:
    return AdminCredentials(app)


@pytest.fixture
def api_schema(app: FastAPI) -> Iterator[schemathesis.BaseSchema]:
    yield schemathesis.openapi.from_asgi("/api/v1/openapi.json", app)


schema = schemathesis.pytest.from_fixture("api_schema")


@schema.parametrize()
@settings(
    max_examples=50,
    deadline=None,
    suppress_health_check=[
        HealthCheck.function_scoped_fixture,
        HealthCheck.too_slow,
        HealthCheck.filter_too_much,
        HealthCheck.data_too_large,
    ],
)
def test_api_conforms_to_its_schema(
    case: schemathesis.Case, admin_credentials: AdminCredentials
) -> None:
    case.call_and_validate(headers=admin_credentials.fresh_headers(), checks=CHECKS)
