from __future__ import annotations

import io

import pytest
import sqlalchemy as sa
from fastapi import FastAPI
from sqlalchemy.orm import Session

from backend.models import AuditEvent, User
from helrr.cli import main
from tests.backend.conftest import UserClient, login_client
from tests.factories import DEFAULT_PASSWORD, make_session, make_user

USERS = "/api/v1/users"


def test_admin_creates_a_user_with_a_generated_password_shown_once(
    admin_client: UserClient, app: FastAPI
) -> None:
    response = admin_client.post(USERS, json={"username": "Grace", "role": "therapist"})
    assert response.status_code == 201, response.text
    body = response.json()
    assert body["username"] == "grace" and body["role"] == "therapist" and body["active"]
    password = body["password"]
    assert len(password) >= 24
    assert "password_hash" not in body
    read = admin_client.get(f"{USERS}/{body['id']}").json()
    assert "password" not in read and "password_hash" not in read
    with app.state.session_factory() as db:
        user = db.get(User, body["id"])
        assert user is not None
    signed_in = login_client(app, user, password)
    assert signed_in.get("/api/v1/auth/me").json()["username"] == "grace"


def test_given_passwords_follow_the_policy(admin_client: UserClient) -> None:
    response = admin_client.post(
        USERS, json={"username": "hank", "role": "researcher", "password": "short"}
    )
    assert response.status_code == 422
    assert response.json()["detail"] == "password: String should have at least 12 characters"
    response = admin_client.post(
        USERS, json={"username": "hank", "role": "researcher", "password": "a fine passphrase"}
    )
    assert response.status_code == 201 and response.json()["password"] is None


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"username": "x", "role": "therapist"}, "username"),
        ({"username": "has space", "role": "therapist"}, "username"),
        ({"username": "ivy", "role": "superuser"}, "role"),
        ({"username": "ivy", "role": "therapist", "is_admin": True}, "is_admin"),
        ({"role": "therapist"}, "username"),
    ],
)
def test_bad_user_input_names_the_field(
    admin_client: UserClient, body: dict[str, object], field: str
) -> None:
    response = admin_client.post(USERS, json=body)
    assert response.status_code == 422
    assert response.json()["detail"].startswith(f"{field}: ")
    assert response.json()["errors"][0]["loc"][-1] == field


def test_usernames_are_unique(admin_client: UserClient, db: Session) -> None:
    make_user(db, username="jack")
    response = admin_client.post(USERS, json={"username": "JACK", "role": "therapist"})
    assert response.status_code == 409 and "taken" in response.json()["detail"]


def test_list_search_and_pagination(admin_client: UserClient, db: Session) -> None:
    for name in ("kim", "kimberly", "lee"):
        make_user(db, username=name)
    everyone = admin_client.get(USERS).json()
    assert everyone["count"] == 4  # the admin too
    found = admin_client.get(USERS, params={"search": "KIM"}).json()
    assert [u["username"] for u in found["items"]] == ["kim", "kimberly"]
    page = admin_client.get(USERS, params={"limit": 2, "offset": 1}).json()
    assert page["count"] == 4 and len(page["items"]) == 2
    # LIKE wildcards in the search are literal.
    assert admin_client.get(USERS, params={"search": "%"}).json()["count"] == 0


def test_page_size_is_bounded_and_the_error_names_limit(
    admin_client: UserClient, settings: object
) -> None:
    response = admin_client.get(USERS, params={"limit": 10_000})
    assert response.status_code == 422
    assert response.json()["detail"].startswith("limit: must be at most")
    assert admin_client.get(USERS, params={"limit": 0}).status_code == 422
    assert admin_client.get(USERS, params={"offset": -1}).status_code == 422


def test_change_role_and_deactivate(admin_client: UserClient, db: Session, app: FastAPI) -> None:
    user = make_user(db, username="mia", role="researcher")
    signed_in = login_client(app, user)
    response = admin_client.patch(f"{USERS}/{user.id}", json={"role": "therapist"})
    assert response.status_code == 200 and response.json()["role"] == "therapist"
    assert signed_in.get("/api/v1/auth/me").json()["role"] == "therapist"
    response = admin_client.patch(f"{USERS}/{user.id}", json={"active": False})
    assert response.status_code == 200 and response.json()["active"] is False
    assert signed_in.get("/api/v1/auth/me").status_code == 401
    actions = db.scalars(
        sa.select(AuditEvent.action).where(AuditEvent.object_id == str(user.id))
    ).all()
    assert actions.count("user.update") == 2


def test_the_last_admin_stays(admin_client: UserClient) -> None:
    # The only one to try it is the last admin themselves, whom the own-account rule stops.
    me = admin_client.user.id
    for body in ({"role": "therapist"}, {"active": False}):
        response = admin_client.patch(f"{USERS}/{me}", json=body)
        assert response.status_code == 409 and "your own account" in response.json()["detail"]
    assert admin_client.delete(f"{USERS}/{me}").status_code == 409


def test_reset_password_unlocks_and_ends_sessions(
    admin_client: UserClient, db: Session, app: FastAPI, clock: object
) -> None:
    user = make_user(db, username="noah")
    signed_in = login_client(app, user)
    user.failed_logins = 3
    db.commit()
    response = admin_client.post(f"{USERS}/{user.id}/password", json={})
    assert response.status_code == 200
    new_password = response.json()["password"]
    assert signed_in.get("/api/v1/auth/me").status_code == 401
    login_client(app, user, new_password)
    with pytest.raises(AssertionError):
        login_client(app, user, DEFAULT_PASSWORD)


def test_delete_a_user_without_sessions_but_not_one_with(
    admin_client: UserClient, db: Session
) -> None:
    idle = make_user(db, username="olga")
    busy = make_user(db, username="paul")
    make_session(db, therapist=busy)
    assert admin_client.delete(f"{USERS}/{idle.id}").status_code == 204
    assert admin_client.get(f"{USERS}/{idle.id}").status_code == 404
    response = admin_client.delete(f"{USERS}/{busy.id}")
    assert response.status_code == 409 and "deactivate" in response.json()["detail"]


@pytest.mark.parametrize("client_name", ["therapist_client", "researcher_client"])
def test_only_admins_manage_users(
    request: pytest.FixtureRequest, client_name: str, db: Session
) -> None:
    other = make_user(db, username="quinn")
    client: UserClient = request.getfixturevalue(client_name)
    for method, url, body in (
        ("GET", USERS, None),
        ("POST", USERS, {"username": "rita", "role": "admin"}),
        ("GET", f"{USERS}/{other.id}", None),
        ("PATCH", f"{USERS}/{other.id}", {"role": "admin"}),
        ("PATCH", f"{USERS}/{client.user.id}", {"role": "admin"}),
        ("POST", f"{USERS}/{other.id}/password", {}),
        ("DELETE", f"{USERS}/{other.id}", None),
    ):
        response = client.request(method, url, json=body)
        assert response.status_code == 403, (method, url)
        assert "needs the role admin" in response.json()["detail"]
    db.expire_all()
    denied = db.scalars(
        sa.select(AuditEvent).where(
            AuditEvent.outcome == "denied", AuditEvent.actor_id == client.user.id
        )
    ).all()
    assert len(denied) == 7
    assert db.scalar(sa.select(User.role).where(User.id == client.user.id)) != "admin"


def test_missing_user_is_404_and_huge_ids_are_422(admin_client: UserClient) -> None:
    assert admin_client.get(f"{USERS}/999999").status_code == 404
    response = admin_client.get(f"{USERS}/{2**63}")
    assert response.status_code == 422 and response.json()["detail"].startswith("user_id")


def test_cli_user_create(
    db_url: str,
    tmp_path: object,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    db: Session,
) -> None:
    monkeypatch.setenv("DATABASE_URL", db_url)
    monkeypatch.setenv("HELRR_DATA_DIR", f"{tmp_path}/cli")
    assert main(["user", "create", "--username", "Sam", "--role", "admin"]) == 0
    out = capsys.readouterr().out
    assert "created admin 'sam'" in out
    generated = out.split("password (shown once): ")[1].strip()
    assert len(generated) >= 24

    monkeypatch.setattr("sys.stdin", io.StringIO("a passphrase from stdin\n"))
    assert (
        main(["user", "create", "--username", "tess", "--role", "researcher", "--password-stdin"])
        == 0
    )
    assert "shown once" not in capsys.readouterr().out

    assert main(["user", "create", "--username", "sam", "--role", "admin"]) == 2
    assert "username 'sam' is taken" in capsys.readouterr().err
    monkeypatch.setattr("sys.stdin", io.StringIO("weak\n"))
    assert main(["user", "create", "--username", "uma", "--role", "admin", "--password-stdin"]) == 2
    assert "password: String should have at least 12 characters" in capsys.readouterr().err

    from backend.cli import ROLE_CHOICES
    from backend.models import ROLES

    assert ROLE_CHOICES == ROLES
    names = set(db.scalars(sa.select(User.username)))
    assert {"sam", "tess"} <= names and "uma" not in names
