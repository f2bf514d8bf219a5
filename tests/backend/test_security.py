from __future__ import annotations

import datetime as dt
from collections.abc import Iterator

import pytest
from argon2 import PasswordHasher
from fastapi import FastAPI
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session
from starlette.requests import HTTPConnection

from backend.errors import Forbidden
from backend.models import WebSession
from backend.security import (
    CSRF_COOKIE,
    CSRF_HEADER,
    check_csrf,
    check_origin,
    create_web_session,
    generate_password,
    hash_password,
    hash_token,
    lookup_web_session,
    new_token,
    password_problem,
    token_display_prefix,
    token_kind,
    verify_password,
)
from backend.settings import Settings
from tests.backend.conftest import FakeClock
from tests.factories import make_user

FAST = PasswordHasher(time_cost=1, memory_cost=8, parallelism=1)


def _connection(
    headers: dict[str, str], *, scheme: str = "ws", path: str = "/api/v1/live"
) -> HTTPConnection:
    raw = [(k.lower().encode(), v.encode()) for k, v in headers.items()]
    scope = {
        "type": "websocket" if scheme.startswith("ws") else "http",
        "scheme": scheme,
        "path": path,
        "headers": raw,
        "query_string": b"",
        "server": ("backend.example", 443),
    }
    return HTTPConnection(scope)


def test_password_hashes_are_argon2id_and_verify() -> None:
    password = "a long passphrase 1"
    hashed = hash_password(FAST, password)
    assert hashed.startswith("$argon2id$")
    assert password not in hashed
    assert verify_password(FAST, hashed, password)
    assert not verify_password(FAST, hashed, password + "x")
    # A hash made with other costs still verifies: the cost is stored in the hash.
    assert verify_password(PasswordHasher(), hashed, password)


def test_a_malformed_hash_is_a_mismatch_not_an_error() -> None:
    assert not verify_password(FAST, "not-a-hash", "whatever")


def test_generated_passwords_are_strong_and_distinct() -> None:
    passwords = {generate_password() for _ in range(50)}
    assert len(passwords) == 50
    assert all(password_problem(p) is None and len(p) >= 24 for p in passwords)


@pytest.mark.parametrize(
    ("password", "problem"),
    [("short", "at least 12"), ("x" * 257, "at most 256"), ("Therapist.One", "differ")],
)
def test_password_policy_names_the_rule(password: str, problem: str) -> None:
    found = password_problem(password, username="therapist.one")
    assert found is not None and problem in found


def test_tokens_carry_their_kind_and_only_their_hash_is_kept() -> None:
    personal, robot = new_token("personal"), new_token("robot")
    assert token_kind(personal) == "personal" and token_kind(robot) == "robot"
    assert token_kind("Bearer nonsense") is None
    assert len(personal) >= 40 and personal != new_token("personal")
    digest = hash_token(personal)
    assert len(digest) == 64 and personal not in digest
    assert token_display_prefix(personal) == personal[:8]


def test_session_idle_timeout(db: Session, settings: Settings, clock: FakeClock) -> None:
    user = make_user(db)
    new = create_web_session(db, user_id=user.id, settings=settings, now=clock)
    db.commit()
    clock.advance(settings.session_idle_timeout_s - 5)
    assert lookup_web_session(db, cookie_value=new.cookie_value, settings=settings, now=clock)
    # That use moved last_seen forward: another almost-idle period is fine again.
    clock.advance(settings.session_idle_timeout_s - 5)
    assert lookup_web_session(db, cookie_value=new.cookie_value, settings=settings, now=clock)
    clock.advance(settings.session_idle_timeout_s + 1)
    assert (
        lookup_web_session(db, cookie_value=new.cookie_value, settings=settings, now=clock) is None
    )
    # The expired row is gone for good.
    assert db.get(WebSession, hash_token(new.cookie_value)) is None


def test_session_absolute_timeout_despite_activity(
    db: Session, settings: Settings, clock: FakeClock
) -> None:
    user = make_user(db)
    new = create_web_session(db, user_id=user.id, settings=settings, now=clock)
    db.commit()
    step = settings.session_idle_timeout_s / 2
    elapsed = 0.0
    while elapsed + step < settings.session_absolute_timeout_s:
        clock.advance(step)
        elapsed += step
        assert lookup_web_session(db, cookie_value=new.cookie_value, settings=settings, now=clock)
    clock.advance(step)
    assert (
        lookup_web_session(db, cookie_value=new.cookie_value, settings=settings, now=clock) is None
    )


def test_unknown_cookie_finds_nothing(db: Session, settings: Settings, clock: FakeClock) -> None:
    assert lookup_web_session(db, cookie_value="forged", settings=settings, now=clock) is None


def _session_row(csrf: str) -> WebSession:
    now = dt.datetime.now(dt.UTC)
    return WebSession(id="x", user_id=1, csrf_token=csrf, last_seen_at=now, expires_at=now)


def test_csrf_needs_header_equal_to_cookie_and_session() -> None:
    row = _session_row("tok")
    good = _connection({CSRF_HEADER: "tok", "cookie": f"{CSRF_COOKIE}=tok"}, scheme="https")
    check_csrf(good, row)
    for headers in (
        {"cookie": f"{CSRF_COOKIE}=tok"},
        {CSRF_HEADER: "tok"},
        {CSRF_HEADER: "other", "cookie": f"{CSRF_COOKIE}=other"},
        {CSRF_HEADER: "tok", "cookie": f"{CSRF_COOKIE}=other"},
    ):
        with pytest.raises(Forbidden, match="CSRF"):
            check_csrf(_connection(headers, scheme="https"), row)


@pytest.mark.parametrize(
    ("origin", "allowed"),
    [
        (None, True),  # not a browser: no ambient cookies to abuse
        ("https://backend.example", True),  # same origin as the Host header
        ("http://backend.example", True),  # same host behind a TLS-terminating proxy
        ("https://clinic.example", True),  # configured
        ("https://clinic.example/", True),
        ("https://evil.example", False),
        ("https://backend.example.evil.example", False),
        ("null", False),
        ("", False),
    ],
)
def test_check_origin(tmp_path: object, origin: str | None, allowed: bool) -> None:
    settings = Settings(
        data_dir=f"{tmp_path}/data",
        allowed_origins=["https://clinic.example"],
        secret_key="s" * 40,  # type: ignore[arg-type]
    )
    headers = {"host": "backend.example"}
    if origin is not None:
        headers["origin"] = origin
    assert check_origin(_connection(headers, scheme="wss"), settings) is allowed


def test_bodies_over_the_limit_are_refused_with_413(client: TestClient, settings: Settings) -> None:
    big = b'{"username": "' + b"x" * settings.max_body_bytes + b'", "password": "y"}'
    response = client.post(
        "/api/v1/auth/login", content=big, headers={"content-type": "application/json"}
    )
    assert response.status_code == 413
    assert response.json() == {
        "detail": f"request body larger than {settings.max_body_bytes} bytes"
    }

    def chunks() -> Iterator[bytes]:  # no Content-Length: the limit is counted while reading
        yield b'{"username": "'
        for _ in range(settings.max_body_bytes // 65536 + 1):
            yield b"x" * 65536
        yield b'", "password": "y"}'

    response = client.post(
        "/api/v1/auth/login", content=chunks(), headers={"content-type": "application/json"}
    )
    assert response.status_code == 413
    # A body just under the limit reaches the route (which then refuses the credentials).
    small = b'{"username": "nobody", "password": "' + b"y" * 200 + b'"}'
    response = client.post(
        "/api/v1/auth/login", content=small, headers={"content-type": "application/json"}
    )
    assert response.status_code == 401


def test_a_bad_content_length_is_a_400(client: TestClient) -> None:
    response = client.post("/api/v1/auth/login", content=b"{}", headers={"content-length": "lots"})
    assert response.status_code == 400 and "Content-Length" in response.json()["detail"]


def test_malformed_json_names_the_body(client: TestClient) -> None:
    response = client.post(
        "/api/v1/auth/login", content=b"{not json", headers={"content-type": "application/json"}
    )
    assert response.status_code in {400, 422}
    assert response.json()["detail"].startswith("body")


def test_an_unexpected_error_is_a_generic_500_with_an_id_in_the_log(
    app: FastAPI, caplog: pytest.LogCaptureFixture
) -> None:
    def broken() -> None:
        raise RuntimeError("secret internals: /srv/helrr/db.py line 42")

    app.add_api_route("/api/v1/test-broken", broken, methods=["GET"])
    with TestClient(app, raise_server_exceptions=False) as client:
        response = client.get("/api/v1/test-broken")
    assert response.status_code == 500
    body = response.json()
    assert set(body) == {"detail", "error_id"} and body["detail"] == "internal error"
    assert "secret internals" not in response.text and "Traceback" not in response.text
    [record] = [r for r in caplog.records if body["error_id"] in r.getMessage()]
    assert record.exc_info is not None and "secret internals" in str(record.exc_info[1])


def test_security_headers_and_no_caching_of_api_responses(client: TestClient) -> None:
    response = client.get("/api/v1/health")
    assert response.headers["x-content-type-options"] == "nosniff"
    assert response.headers["x-frame-options"] == "SAMEORIGIN"
    assert response.headers["referrer-policy"] == "no-referrer"
    assert response.headers["cache-control"] == "no-store"


def test_a_page_size_that_is_not_a_number_names_limit(therapist_client: TestClient) -> None:
    response = therapist_client.get("/api/v1/subjects", params={"limit": "ten"})
    assert response.status_code == 422
    assert response.json()["detail"].startswith("limit: ")
