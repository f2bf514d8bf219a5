"""Accounts people manage themselves: the password policy (length, common passwords), the
admin's guard against locking themselves out, and the TOTP second factor of admins."""

from __future__ import annotations

import datetime as dt
from collections.abc import Callable

import pytest
import sqlalchemy as sa
from fastapi import FastAPI
from fastapi.testclient import TestClient
from pydantic import SecretStr
from sqlalchemy.orm import Session

from backend.app import create_app
from backend.models import AuditEvent, User
from backend.security import common_passwords, password_problem
from backend.settings import Settings
from backend.totp import STEP_S, code_at
from tests.backend.conftest import FakeClock, UserClient, make_test_settings
from tests.factories import DEFAULT_PASSWORD, make_user

LOGIN = "/api/v1/auth/login"
SETUP = "/api/v1/auth/totp/setup"
ENABLE = "/api/v1/auth/totp/enable"
DISABLE = "/api/v1/auth/totp/disable"


def _actions(db: Session, user_id: int) -> list[tuple[str, str]]:
    db.expire_all()
    rows = db.scalars(
        sa.select(AuditEvent)
        .where(AuditEvent.object_id == str(user_id), AuditEvent.object_type == "user")
        .order_by(AuditEvent.id)
    ).all()
    return [(row.action, row.outcome) for row in rows]


# --- password policy ----------------------------------------------------------------------


def test_the_common_password_list_ships_with_the_backend() -> None:
    common = common_passwords()
    assert len(common) == 30_000
    assert {"password", "123456", "qwerty", "dragon", "iloveyou"} <= common


@pytest.mark.parametrize(
    "password",
    [
        "password",  # too short as well
        "qazwsxedcrfv",  # on the list as it is
        "Password2024!",  # a common word with digits and punctuation around it
        "iloveyouiloveyou",  # a common word repeated
        "!!dragon123456",
    ],
)
def test_common_passwords_are_refused_with_a_reason(password: str) -> None:
    problem = password_problem(password)
    assert problem is not None
    assert ("too common" in problem) or ("at least" in problem)


def test_good_passphrases_pass_and_the_username_does_not() -> None:
    assert password_problem(DEFAULT_PASSWORD) is None
    assert password_problem("xK9!vq2LmZ#p") is None
    assert password_problem("therapist.ann42", username="therapist.ann") is not None


def test_every_way_to_set_a_password_refuses_a_common_one(
    admin_client: UserClient, db: Session
) -> None:
    common = "Password123456"
    created = admin_client.post(
        "/api/v1/users", json={"username": "newbie", "role": "therapist", "password": common}
    )
    assert created.status_code == 422 and "password: is too common" in created.json()["detail"]
    other = make_user(db, username="other")
    reset = admin_client.post(f"/api/v1/users/{other.id}/password", json={"password": common})
    assert reset.status_code == 422 and "too common" in reset.json()["detail"]
    change = admin_client.put(
        "/api/v1/auth/me/password",
        json={"current_password": DEFAULT_PASSWORD, "new_password": common},
    )
    assert change.status_code == 422 and change.json()["detail"].startswith("new_password")


def test_a_short_password_is_refused_by_the_schema_naming_the_field(
    admin_client: UserClient,
) -> None:
    response = admin_client.post(
        "/api/v1/users", json={"username": "shorty", "role": "therapist", "password": "abc"}
    )
    assert response.status_code == 422
    assert response.json()["errors"][0]["loc"] == ["body", "password"]


# --- an admin cannot lock themselves out ------------------------------------------------------


@pytest.mark.parametrize(
    ("method", "body", "what"),
    [
        ("patch", {"active": False}, "deactivate"),
        ("patch", {"role": "therapist"}, "demote"),
        ("delete", None, "delete"),
    ],
)
def test_an_admin_cannot_deactivate_demote_or_delete_themselves(
    user_client_factory: Callable[..., UserClient],
    db: Session,
    method: str,
    body: dict[str, object] | None,
    what: str,
) -> None:
    admin = user_client_factory("admin")
    user_client_factory("admin")  # another admin exists: the last-admin rule is not what stops it
    url = f"/api/v1/users/{admin.user.id}"
    response = admin.request(method.upper(), url, json=body)
    assert response.status_code == 409, response.text
    assert f"cannot {what} your own account" in response.json()["detail"]
    db.expire_all()
    me = db.get(User, admin.user.id)
    assert me is not None and (me.active, me.role) == (True, "admin")


def test_an_admin_deactivates_and_resets_another_user(
    admin_client: UserClient, app: FastAPI, db: Session
) -> None:
    target = make_user(db, username="tess", role="therapist")
    with TestClient(app) as tess:
        assert tess.post(LOGIN, json={"username": "tess", "password": DEFAULT_PASSWORD}).is_success
        done = admin_client.post(f"/api/v1/users/{target.id}/password", json={})
        assert done.status_code == 200
        new_password = done.json()["password"]
        assert len(new_password) >= 12
        assert tess.get("/api/v1/auth/me").status_code == 401  # the reset ended her session
        assert tess.post(LOGIN, json={"username": "tess", "password": new_password}).is_success
        deactivated = admin_client.patch(f"/api/v1/users/{target.id}", json={"active": False})
        assert deactivated.status_code == 200 and deactivated.json()["active"] is False
        assert tess.get("/api/v1/auth/me").status_code == 401
        refused = tess.post(LOGIN, json={"username": "tess", "password": new_password})
        assert refused.status_code == 403
    assert ("user.password_reset", "ok") in _actions(db, target.id)
    assert ("user.update", "ok") in _actions(db, target.id)


# --- TOTP -----------------------------------------------------------------------------------


def _enrol(admin: UserClient, clock: FakeClock) -> str:
    setup = admin.post(SETUP, json={"current_password": DEFAULT_PASSWORD})
    assert setup.status_code == 200, setup.text
    body = setup.json()
    secret: str = body["secret"]
    assert body["otpauth_uri"].startswith("otpauth://totp/HE-LRR%20Studio:")
    assert f"secret={secret}" in body["otpauth_uri"]
    assert body["qr_svg"].startswith("data:image/svg+xml")
    wrong = admin.post(ENABLE, json={"code": _other_code(code_at(secret, clock()))})
    assert wrong.status_code == 422 and wrong.json()["detail"].startswith("code:")
    assert admin.post(ENABLE, json={"code": code_at(secret, clock())}).status_code == 204
    return secret


def _other_code(code: str) -> str:
    return f"{(int(code) + 1) % 1_000_000:06d}"


def _login(client: TestClient, username: str, code: str | None = None) -> object:
    body: dict[str, object] = {"username": username, "password": DEFAULT_PASSWORD}
    if code is not None:
        body["totp_code"] = code
    return client.post(LOGIN, json=body)


def test_totp_enrolment_then_sign_in_needs_a_fresh_code(
    admin_client: UserClient, client: TestClient, clock: FakeClock, db: Session
) -> None:
    username = admin_client.user.username
    secret = _enrol(admin_client, clock)
    assert admin_client.get("/api/v1/auth/me").json()["totp_enabled"] is True

    missing = _login(client, username)
    assert missing.status_code == 422  # type: ignore[attr-defined]
    assert missing.json()["errors"][0]["loc"] == ["totp_code"]  # type: ignore[attr-defined]
    assert "session" not in str(missing.cookies)  # type: ignore[attr-defined]

    clock.advance(STEP_S)  # the enrolment's code is spent; the next step's is new
    code = code_at(secret, clock())
    wrong = _login(client, username, _other_code(code))
    assert wrong.status_code == 401  # type: ignore[attr-defined]
    assert "one-time code" in wrong.json()["detail"]  # type: ignore[attr-defined]

    assert _login(client, username, code).status_code == 200  # type: ignore[attr-defined]
    with TestClient(client.app) as eavesdropper:
        replay = _login(eavesdropper, username, code)
        assert replay.status_code == 401  # type: ignore[attr-defined]
        assert "already used" in replay.json()["detail"]  # type: ignore[attr-defined]
        clock.advance(STEP_S)
        later = _login(eavesdropper, username, code_at(secret, clock()))
        assert later.status_code == 200  # type: ignore[attr-defined]

    actions = _actions(db, admin_client.user.id)
    assert ("auth.totp_setup", "ok") in actions and ("auth.totp_enable", "ok") in actions
    assert actions.count(("auth.login", "denied")) == 3  # missing, wrong, replayed


def test_a_code_from_the_step_before_is_accepted_but_not_two_steps_old(
    admin_client: UserClient, client: TestClient, clock: FakeClock
) -> None:
    secret = _enrol(admin_client, clock)
    clock.advance(3 * STEP_S)
    previous = code_at(secret, clock() - dt.timedelta(seconds=STEP_S))
    assert _login(client, admin_client.user.username, previous).status_code == 200  # type: ignore[attr-defined]
    clock.advance(3 * STEP_S)
    stale = code_at(secret, clock() - dt.timedelta(seconds=2 * STEP_S))
    assert _login(client, admin_client.user.username, stale).status_code == 401  # type: ignore[attr-defined]


def test_totp_is_for_admins_from_a_browser_session_with_the_password(
    therapist_client: UserClient, admin_client: UserClient, app: FastAPI, db: Session
) -> None:
    refused = therapist_client.post(SETUP, json={"current_password": DEFAULT_PASSWORD})
    assert refused.status_code == 403 and "admin" in refused.json()["detail"]
    wrong = admin_client.post(SETUP, json={"current_password": "not my password"})
    assert wrong.status_code == 403
    token = admin_client.post("/api/v1/auth/tokens", json={"name": "script"}).json()["token"]
    with TestClient(app) as script:
        response = script.post(
            SETUP,
            json={"current_password": DEFAULT_PASSWORD},
            headers={"Authorization": f"Bearer {token}"},
        )
        assert response.status_code == 403 and "browser" in response.json()["detail"]
    no_setup = admin_client.post(ENABLE, json={"code": "123456"})
    assert no_setup.status_code == 409


def test_disabling_needs_password_and_code_and_another_admin_can_remove_it(
    user_client_factory: Callable[..., UserClient],
    client: TestClient,
    clock: FakeClock,
    db: Session,
) -> None:
    first = user_client_factory("admin")
    second = user_client_factory("admin")
    secret = _enrol(first, clock)
    clock.advance(STEP_S)
    bad = first.post(DISABLE, json={"current_password": DEFAULT_PASSWORD, "code": "000000"})
    assert bad.status_code in {422, 204}
    if bad.status_code == 422:  # "000000" is, once in a million, the right code
        code = code_at(secret, clock())
        done = first.post(DISABLE, json={"current_password": DEFAULT_PASSWORD, "code": code})
        assert done.status_code == 204
    assert _login(client, first.user.username).status_code == 200  # type: ignore[attr-defined]

    _enrol(first, clock)
    assert second.delete(f"/api/v1/users/{second.user.id}/totp").status_code == 409
    assert second.delete(f"/api/v1/users/{first.user.id}/totp").status_code == 204
    assert first.get("/api/v1/auth/me").status_code == 401  # their sessions ended
    assert _login(client, first.user.username).status_code == 200  # type: ignore[attr-defined]
    assert ("user.totp_remove", "ok") in _actions(db, first.user.id)


def test_the_totp_secret_is_stored_sealed_and_survives_a_key_rotation(
    admin_client: UserClient,
    user_client_factory: Callable[..., UserClient],
    settings: Settings,
    clock: FakeClock,
    db: Session,
) -> None:
    other_admin = user_client_factory("admin")
    db_url = settings.database_url
    secret = _enrol(admin_client, clock)
    user_id = admin_client.user.id

    def stored() -> str:
        db.expire_all()
        value = db.get(User, user_id).totp_secret  # type: ignore[union-attr]
        assert value is not None
        return value

    sealed = stored()
    assert sealed.startswith("v1:") and secret not in sealed
    old_key = settings.secret_key.get_secret_value()
    new_key = "a new secret key for the rotation test, long and random"

    rotated = create_app(
        make_test_settings(
            settings.data_dir, db_url, secret_key=SecretStr(new_key),
            previous_secret_keys=[SecretStr(old_key)],
        ),
        clock=clock,
    )  # fmt: skip
    try:
        with TestClient(rotated) as client:
            clock.advance(STEP_S)
            signed_in = _login(client, admin_client.user.username, code_at(secret, clock()))
            assert signed_in.status_code == 200  # type: ignore[attr-defined]
    finally:
        rotated.state.engine.dispose()
    resealed = stored()
    assert resealed != sealed and resealed.startswith("v1:")  # now under the new key

    # The key changed and nobody named the old one: the second factor cannot be checked.
    changed = create_app(
        make_test_settings(settings.data_dir, db_url, secret_key=SecretStr("yet another key " * 3)),
        clock=clock,
    )
    try:
        with TestClient(changed) as client:
            clock.advance(STEP_S)
            refused = _login(client, admin_client.user.username, code_at(secret, clock()))
            assert refused.status_code == 409  # type: ignore[attr-defined]
            detail = refused.json()["detail"]  # type: ignore[attr-defined]
            assert "secret key" in detail and f"/users/{user_id}/totp" in detail
    finally:
        changed.state.engine.dispose()
    assert stored() == resealed  # nothing was lost
    assert ("auth.login", "denied") in _actions(db, user_id)
    # Another admin removes the factor, which needs no key.
    assert other_admin.delete(f"/api/v1/users/{user_id}/totp").status_code == 204
