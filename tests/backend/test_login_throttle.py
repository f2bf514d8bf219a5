"""Sign-in throttling: progressive delays per account and per address instead of a hard lock,
the admin's unlock, the audit trail, and forwarded headers trusted only from named proxies."""

from __future__ import annotations

import pytest
import sqlalchemy as sa
import uvicorn
from fastapi import FastAPI
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session

from backend.cli import uvicorn_options
from backend.models import AuditEvent
from backend.settings import Settings
from backend.throttle import DelayPolicy, LoginThrottle, Wait
from helrr.cli import build_parser
from tests.backend.conftest import FakeClock, UserClient
from tests.factories import DEFAULT_PASSWORD, make_user

LOGIN = "/api/v1/auth/login"
WRONG = "not the password"
OWNER_ADDRESS = ("198.51.100.7", 40000)
LOOPBACK = ("127.0.0.1", 50123)

ACCOUNT = DelayPolicy(free_failures=3, base_delay_s=1.0, max_delay_s=60.0)
ADDRESS = DelayPolicy(free_failures=10, base_delay_s=1.0, max_delay_s=900.0)


def _throttle() -> LoginThrottle:
    return LoginThrottle(window_s=900.0, account=ACCOUNT, address=ADDRESS)


# --- the pure throttle --------------------------------------------------------------------


def test_delays_grow_by_doubling_up_to_the_cap() -> None:
    assert [ACCOUNT.delay_s(n) for n in range(1, 10)] == [0, 0, 0, 1, 2, 4, 8, 16, 32]
    assert ACCOUNT.delay_s(10) == ACCOUNT.delay_s(10_000) == 60.0


def test_an_attack_never_locks_the_owner_out() -> None:
    """Thousands of failures from other addresses: the owner's own, unthrottled address is
    never held back by the account's delay."""
    throttle = _throttle()
    for i in range(2000):
        throttle.fail(account="user:ann", address=f"10.0.{i // 250}.{i % 250}", now_s=float(i))
    assert throttle.failures("user:ann", 2000.0) > 100
    assert throttle.wait(account="user:ann", address="10.0.7.249", now_s=2000.0) is not None
    assert throttle.wait(account="user:ann", address="198.51.100.7", now_s=2000.0) is None


def test_the_owners_announced_delay_is_not_extended_by_others() -> None:
    throttle = _throttle()
    for t in range(3):
        throttle.fail(account="user:ann", address="owner", now_s=float(t))
    wait, failures = throttle.fail(account="user:ann", address="owner", now_s=3.0)
    assert failures == 4 and wait == Wait("account", 1.0)
    for t in range(30):  # the attacker keeps failing meanwhile, pushing the account's delay up
        throttle.fail(account="user:ann", address="attacker", now_s=3.0 + t / 100)
    assert throttle.wait(account="user:ann", address="owner", now_s=3.5) == Wait("account", 0.5)
    assert throttle.wait(account="user:ann", address="owner", now_s=4.0) is None
    assert throttle.wait(account="user:ann", address="attacker", now_s=4.0) is not None


def test_one_address_guessing_many_accounts_is_slowed_for_all() -> None:
    throttle = _throttle()
    for i in range(10):
        assert throttle.fail(account=f"user:u{i}", address="a", now_s=0.0)[0] is None
    wait, _ = throttle.fail(account="user:u10", address="a", now_s=0.0)
    assert wait == Wait("address", 1.0)
    assert throttle.wait(account="user:fresh", address="a", now_s=0.5) == Wait("address", 0.5)
    assert throttle.wait(account="user:fresh", address="b", now_s=0.5) is None


def test_failures_outside_the_window_are_forgotten_and_unlock_clears_the_account() -> None:
    throttle = _throttle()
    for t in range(4):
        throttle.fail(account="user:ann", address="a", now_s=float(t))
    assert throttle.failures("user:ann", 3.0) == 4
    assert throttle.failures("user:ann", 3.0 + 900.0) == 0
    for t in range(6):
        throttle.fail(account="user:bob", address="a", now_s=1000.0 + t)
    assert throttle.wait(account="user:bob", address="a", now_s=1005.5) is not None
    throttle.unlock("user:bob")
    assert throttle.failures("user:bob", 1005.5) == 0
    assert throttle.wait(account="user:bob", address="a", now_s=1005.5) is None


# --- through the API ----------------------------------------------------------------------


def _audit(db: Session, action: str) -> list[AuditEvent]:
    db.expire_all()
    query = sa.select(AuditEvent).where(AuditEvent.action == action).order_by(AuditEvent.id)
    return list(db.scalars(query))


def test_failures_delay_the_account_then_the_right_password_passes(
    client: TestClient, app: FastAPI, db: Session, settings: Settings, clock: FakeClock
) -> None:
    user = make_user(db, username="carol")
    for _ in range(settings.login_free_failures):
        assert client.post(LOGIN, json={"username": "carol", "password": WRONG}).status_code == 401
    response = client.post(LOGIN, json={"username": "carol", "password": WRONG})
    assert response.status_code == 429
    assert response.json()["detail"] == (
        "too many failed sign-ins for this account from your address: try again in 1 second"
    )
    assert response.headers["retry-after"] == "1"
    # Too early: refused without checking the password, and not counted.
    early = client.post(LOGIN, json={"username": "carol", "password": DEFAULT_PASSWORD})
    assert early.status_code == 429
    # Another, unthrottled address passes at once with the right password.
    owner = TestClient(app, client=OWNER_ADDRESS)
    assert owner.post(LOGIN, json={"username": "carol", "password": DEFAULT_PASSWORD}).is_success
    [throttled] = _audit(db, "auth.throttle")
    assert throttled.object_id == str(user.id)
    assert throttled.detail == {"failures": 4, "delay_s": 1.0}
    # After its delay, the right password from the throttled address passes too.
    clock.advance(1.0)
    assert client.post(LOGIN, json={"username": "carol", "password": DEFAULT_PASSWORD}).is_success
    db.expire_all()
    assert (user.failed_logins, user.locked_until) == (0, None)


def test_no_number_of_failures_locks_the_account(
    client: TestClient, app: FastAPI, db: Session, settings: Settings, clock: FakeClock
) -> None:
    make_user(db, username="dora")
    for _ in range(40):
        response = client.post(LOGIN, json={"username": "dora", "password": WRONG})
        assert response.status_code in {401, 429}
        clock.advance(float(response.headers.get("retry-after", 0)))
    response = client.post(LOGIN, json={"username": "dora", "password": WRONG})
    assert response.status_code == 429
    assert int(response.headers["retry-after"]) <= settings.login_account_max_delay_s
    clock.advance(float(response.headers["retry-after"]))
    assert client.post(LOGIN, json={"username": "dora", "password": DEFAULT_PASSWORD}).is_success


def test_unknown_usernames_are_delayed_too(client: TestClient, settings: Settings) -> None:
    for _ in range(settings.login_free_failures):
        assert client.post(LOGIN, json={"username": "ghost", "password": "x"}).status_code == 401
    response = client.post(LOGIN, json={"username": "ghost", "password": "x"})
    assert response.status_code == 429 and "for this account" in response.json()["detail"]


def test_one_address_trying_many_accounts_is_delayed(
    client: TestClient, app: FastAPI, db: Session, settings: Settings
) -> None:
    make_user(db, username="dave")
    for i in range(settings.login_ip_free_failures):
        response = client.post(LOGIN, json={"username": f"name{i}", "password": "x"})
        assert response.status_code == 401
    response = client.post(LOGIN, json={"username": "another", "password": "x"})
    assert response.status_code == 429
    assert "from your address" in response.json()["detail"]
    response = client.post(LOGIN, json={"username": "dave", "password": DEFAULT_PASSWORD})
    assert response.status_code == 429
    owner = TestClient(app, client=OWNER_ADDRESS)
    assert owner.post(LOGIN, json={"username": "dave", "password": DEFAULT_PASSWORD}).is_success


def test_an_admin_unlocks_an_account_and_it_is_audited(
    client: TestClient, admin_client: UserClient, therapist_client: UserClient, db: Session
) -> None:
    user = make_user(db, username="erik")
    for _ in range(6):
        client.post(LOGIN, json={"username": "erik", "password": WRONG})
    assert (
        client.post(LOGIN, json={"username": "erik", "password": DEFAULT_PASSWORD}).status_code
        == 429
    )
    db.expire_all()
    assert user.failed_logins == 4 and user.locked_until is not None
    listed = admin_client.get(f"/api/v1/users/{user.id}").json()
    assert listed["locked_until"] is not None

    assert therapist_client.post(f"/api/v1/users/{user.id}/unlock").status_code == 403
    assert admin_client.post("/api/v1/users/424242/unlock").status_code == 404
    response = admin_client.post(f"/api/v1/users/{user.id}/unlock")
    assert response.status_code == 200, response.text
    assert response.json()["locked_until"] is None
    [event] = _audit(db, "user.unlock")
    assert event.actor == admin_client.user.username and event.object_id == str(user.id)
    assert event.detail == {"failed_logins": 4, "was_delayed": True}
    # The throttled address may try again at once.
    assert client.post(LOGIN, json={"username": "erik", "password": DEFAULT_PASSWORD}).is_success


# --- forwarded headers ----------------------------------------------------------------------


def _served(app: FastAPI, *serve_args: str) -> uvicorn.Config:
    """The app wrapped the way ``helrr serve`` has uvicorn wrap it."""
    args = build_parser().parse_args(["serve", *serve_args])
    config = uvicorn.Config(app, **uvicorn_options(args))
    config.load()
    return config


def test_serve_trusts_no_forwarded_headers_by_default(
    app: FastAPI, settings: Settings, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("FORWARDED_ALLOW_IPS", "*")  # uvicorn's variable must not widen it
    config = _served(app)
    assert config.proxy_headers is False
    client = TestClient(config.loaded_app, client=LOOPBACK)
    for i in range(settings.login_ip_free_failures):
        forged = {"X-Forwarded-For": f"203.0.113.{i}"}
        response = client.post(LOGIN, json={"username": f"n{i}", "password": "x"}, headers=forged)
        assert response.status_code == 401
    response = client.post(
        LOGIN, json={"username": "n", "password": "x"}, headers={"X-Forwarded-For": "192.0.2.1"}
    )
    assert response.status_code == 429 and "from your address" in response.json()["detail"]


def test_serve_keys_the_throttle_on_the_client_a_named_proxy_forwards(
    app: FastAPI,
    settings: Settings,
) -> None:
    config = _served(app, "--forwarded-allow-ips", "127.0.0.1")
    client = TestClient(config.loaded_app, client=LOOPBACK)
    attacker = {"X-Forwarded-For": "203.0.113.50"}
    for i in range(settings.login_ip_free_failures):
        response = client.post(LOGIN, json={"username": f"n{i}", "password": "x"}, headers=attacker)
        assert response.status_code == 401
    response = client.post(LOGIN, json={"username": "n", "password": "x"}, headers=attacker)
    assert response.status_code == 429
    # Another client behind the same proxy is not held back by the first one's failures.
    other = {"X-Forwarded-For": "203.0.113.51"}
    response = client.post(LOGIN, json={"username": "n", "password": "x"}, headers=other)
    assert response.status_code == 401


def test_a_password_reset_lifts_the_delays_too(
    client: TestClient, admin_client: UserClient, db: Session
) -> None:
    user = make_user(db, username="fay")
    for _ in range(5):
        client.post(LOGIN, json={"username": "fay", "password": WRONG})
    reset = admin_client.post(
        f"/api/v1/users/{user.id}/password", json={"password": "a new long passphrase"}
    )
    assert reset.status_code == 200, reset.text
    login = {"username": "fay", "password": "a new long passphrase"}
    assert client.post(LOGIN, json=login).is_success
