from __future__ import annotations

import logging
from collections.abc import Callable

import pytest
import sqlalchemy as sa
from fastapi import FastAPI
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session

from backend.models import AuditEvent, User
from backend.security import CSRF_COOKIE, CSRF_HEADER, SESSION_COOKIE
from backend.settings import Settings
from tests.backend.conftest import FakeClock, UserClient, login_client
from tests.factories import DEFAULT_PASSWORD, make_user

LOGIN = "/api/v1/auth/login"
ME = "/api/v1/auth/me"
TOKENS = "/api/v1/auth/tokens"


def _set_cookie_headers(response: object) -> dict[str, str]:
    headers = response.headers.get_list("set-cookie")  # type: ignore[attr-defined]
    return {header.split("=", 1)[0]: header.lower() for header in headers}


def test_login_sets_a_strict_httponly_session_and_a_readable_csrf_cookie(
    client: TestClient, db: Session
) -> None:
    user = make_user(db, username="ann", role="therapist")
    response = client.post(LOGIN, json={"username": "ANN ", "password": DEFAULT_PASSWORD})
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["id"] == user.id and body["role"] == "therapist"
    assert "password_hash" not in body and "password" not in body
    cookies = _set_cookie_headers(response)
    assert "httponly" in cookies[SESSION_COOKIE]
    assert "samesite=strict" in cookies[SESSION_COOKIE]
    assert "httponly" not in cookies[CSRF_COOKIE]
    assert "samesite=strict" in cookies[CSRF_COOKIE]
    assert "secure" not in cookies[SESSION_COOKIE]  # development over plain HTTP
    assert client.get(ME).json()["username"] == "ann"


def test_cookies_are_secure_when_configured(
    tmp_path: object, db_url: str, clock: FakeClock
) -> None:
    from backend.app import create_app
    from tests.backend.conftest import make_test_settings

    app = create_app(make_test_settings(f"{tmp_path}/d", db_url, cookie_secure=True), clock=clock)
    try:
        with app.state.session_factory() as db:
            make_user(db, username="sec")
        with TestClient(app, base_url="https://testserver") as client:
            response = client.post(LOGIN, json={"username": "sec", "password": DEFAULT_PASSWORD})
            assert response.status_code == 200
            cookies = _set_cookie_headers(response)
            assert "secure" in cookies[SESSION_COOKIE] and "secure" in cookies[CSRF_COOKIE]
    finally:
        app.state.engine.dispose()


def test_wrong_password_and_unknown_user_get_the_same_answer(
    client: TestClient, db: Session
) -> None:
    make_user(db, username="bob")
    wrong = client.post(LOGIN, json={"username": "bob", "password": "not the password"})
    unknown = client.post(LOGIN, json={"username": "nobody", "password": "not the password"})
    assert wrong.status_code == unknown.status_code == 401
    assert wrong.json() == unknown.json() == {"detail": "wrong username or password"}
    assert SESSION_COOKIE not in client.cookies
    outcomes = db.scalars(sa.select(AuditEvent.outcome).where(AuditEvent.action == "auth.login"))
    assert list(outcomes) == ["denied", "denied"]


def test_login_refuses_extra_fields_naming_them(client: TestClient) -> None:
    response = client.post(LOGIN, json={"username": "a", "password": "b", "remember": True})
    assert response.status_code == 422
    assert response.json()["detail"] == "remember: Extra inputs are not permitted"


def test_a_deactivated_account_cannot_sign_in(client: TestClient, db: Session) -> None:
    make_user(db, username="erin", active=False)
    response = client.post(LOGIN, json={"username": "erin", "password": DEFAULT_PASSWORD})
    assert response.status_code == 403
    assert "deactivated" in response.json()["detail"]


def test_cookie_post_without_csrf_header_is_refused(therapist_client: UserClient) -> None:
    headers = {CSRF_HEADER: ""}
    response = therapist_client.post(TOKENS, json={"name": "script"}, headers=headers)
    assert response.status_code == 403
    assert "CSRF" in response.json()["detail"]
    wrong = {CSRF_HEADER: "forged"}
    assert therapist_client.post(TOKENS, json={"name": "s"}, headers=wrong).status_code == 403
    # Reading needs no CSRF header.
    assert therapist_client.get(ME, headers=headers).status_code == 200
    assert therapist_client.post(TOKENS, json={"name": "script"}).status_code == 201


def test_bearer_requests_need_no_csrf(therapist_client: UserClient, app: FastAPI) -> None:
    token = therapist_client.post(TOKENS, json={"name": "script"}).json()["token"]
    with TestClient(app, headers={"Authorization": f"Bearer {token}"}) as script:
        response = script.put(
            "/api/v1/auth/me/password",
            json={"current_password": DEFAULT_PASSWORD, "new_password": "a new long passphrase"},
        )
        assert response.status_code == 204


def test_logout_ends_the_session(therapist_client: UserClient) -> None:
    cookie = therapist_client.cookies[SESSION_COOKIE]
    assert therapist_client.post("/api/v1/auth/logout").status_code == 204
    assert therapist_client.get(ME).status_code == 401
    # The old cookie value is dead server-side, not just forgotten by this client.
    therapist_client.cookies.set(SESSION_COOKIE, cookie)
    assert therapist_client.get(ME).status_code == 401


def test_idle_and_absolute_timeouts_through_the_api(
    user_client_factory: Callable[..., UserClient], settings: Settings, clock: FakeClock
) -> None:
    idle = user_client_factory()
    clock.advance(settings.session_idle_timeout_s + 1)
    response = idle.get(ME)
    assert response.status_code == 401
    assert "expired" in response.json()["detail"]

    busy = user_client_factory()
    step = settings.session_idle_timeout_s * 0.9
    elapsed = 0.0
    while elapsed + step < settings.session_absolute_timeout_s:
        clock.advance(step)
        elapsed += step
        assert busy.get(ME).status_code == 200
    clock.advance(step)
    assert busy.get(ME).status_code == 401


def test_a_deactivated_user_loses_the_session_at_once(
    therapist_client: UserClient, db: Session
) -> None:
    db.execute(sa.update(User).where(User.id == therapist_client.user.id).values(active=False))
    db.commit()
    assert therapist_client.get(ME).status_code == 401


def test_api_token_is_shown_once_works_and_can_be_revoked(
    therapist_client: UserClient, app: FastAPI
) -> None:
    created = therapist_client.post(TOKENS, json={"name": "export script"})
    assert created.status_code == 201
    token = created.json()["token"]
    assert token.startswith("hlu_") and created.json()["prefix"] == token[:8]
    listed = therapist_client.get(TOKENS).json()
    assert listed["count"] == 1 and "token" not in listed["items"][0]
    assert token not in therapist_client.get(TOKENS).text

    with TestClient(app, headers={"Authorization": f"Bearer {token}"}) as script:
        assert script.get(ME).json()["id"] == therapist_client.user.id
        # A token cannot mint further tokens.
        assert script.post(TOKENS, json={"name": "more"}).status_code == 403
        token_id = created.json()["id"]
        assert therapist_client.delete(f"{TOKENS}/{token_id}").status_code == 204
        response = script.get(ME)
        assert response.status_code == 401 and "revoked" in response.json()["detail"]


def test_api_tokens_expire(therapist_client: UserClient, app: FastAPI, clock: FakeClock) -> None:
    token = therapist_client.post(TOKENS, json={"name": "t", "expires_in_days": 1}).json()["token"]
    with TestClient(app, headers={"Authorization": f"Bearer {token}"}) as script:
        assert script.get(ME).status_code == 200
        clock.advance(86_400 + 1)
        response = script.get(ME)
        assert response.status_code == 401 and "expired" in response.json()["detail"]


def test_tokens_of_others_cannot_be_revoked(
    therapist_client: UserClient, researcher_client: UserClient
) -> None:
    token_id = therapist_client.post(TOKENS, json={"name": "mine"}).json()["id"]
    assert researcher_client.delete(f"{TOKENS}/{token_id}").status_code == 404
    assert therapist_client.get(TOKENS).json()["items"][0]["revoked_at"] is None


def test_bad_authorization_headers_are_401(client: TestClient) -> None:
    for header in ("Basic dXNlcjpwYXNz", "Bearer", "Bearer hlu_unknown", "Bearer garbage"):
        response = client.get(ME, headers={"Authorization": header})
        assert response.status_code == 401, header
        assert response.headers["www-authenticate"] == "Bearer"


def test_password_change_needs_the_current_password_and_ends_other_sessions(
    therapist_client: UserClient, app: FastAPI
) -> None:
    other = login_client(app, therapist_client.user)
    url = "/api/v1/auth/me/password"
    wrong = {"current_password": "nope", "new_password": "a new long passphrase"}
    response = therapist_client.put(url, json=wrong)
    assert response.status_code == 403 and response.json()["detail"].startswith("current_password")
    weak = {"current_password": DEFAULT_PASSWORD, "new_password": "short"}
    response = therapist_client.put(url, json=weak)
    assert response.status_code == 422 and "new_password" in response.json()["detail"]
    good = {"current_password": DEFAULT_PASSWORD, "new_password": "a new long passphrase"}
    assert therapist_client.put(url, json=good).status_code == 204
    assert therapist_client.get(ME).status_code == 200
    assert other.get(ME).status_code == 401


def test_no_password_or_token_leaks_into_responses_or_logs(
    admin_client: UserClient,
    app: FastAPI,
    client: TestClient,
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.DEBUG)
    password = "a very secret passphrase 42"
    seen: list[str] = []

    def record(response: object) -> None:
        seen.append(response.text)  # type: ignore[attr-defined]
        seen.append(str(response.headers))  # type: ignore[attr-defined]

    created = admin_client.post(
        "/api/v1/users", json={"username": "frank", "role": "researcher", "password": password}
    )
    assert created.status_code == 201 and password not in created.text
    record(client.post(LOGIN, json={"username": "frank", "password": "wrong " + password}))
    login = client.post(LOGIN, json={"username": "frank", "password": password})
    record(login)
    assert login.status_code == 200
    record(client.get(ME))
    record(client.get("/api/v1/users", headers={"Authorization": "Bearer hlu_x"}))
    token_response = client.post(
        TOKENS, json={"name": "t"}, headers={CSRF_HEADER: client.cookies[CSRF_COOKIE]}
    )
    token = token_response.json()["token"]
    robot = admin_client.post("/api/v1/robots", json={"name": "leak-check"}).json()
    robot_token = robot["token"]
    with TestClient(app, headers={"Authorization": f"Bearer {token}"}) as script:
        record(script.get(ME))
        record(script.get(TOKENS))
        record(script.get("/api/v1/subjects"))
    with TestClient(app, headers={"Authorization": f"Bearer {robot_token}"}) as robot_client:
        record(robot_client.get("/api/v1/robot/me"))
        record(robot_client.get(ME))
    record(admin_client.get("/api/v1/robots"))
    record(admin_client.get(f"/api/v1/robots/{robot['id']}"))
    record(admin_client.get("/api/v1/users"))

    everything = "\n".join(seen) + "\n".join(
        record.getMessage() + str(record.args) for record in caplog.records
    )
    for secret in (password, token, robot_token, admin_client.password):
        assert secret not in everything
    assert "$argon2id$" not in everything
