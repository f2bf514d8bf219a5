"""Accounts in the browser: a therapist changes their password and makes and revokes an API
token; an admin resets another user's password and deactivates them; an admin turns on the
one-time-code second factor and signs in with it; and /docs renders with every host but the
server blocked (a clinic network without internet)."""

from __future__ import annotations

import datetime as dt
import re
from urllib.parse import urlsplit

import httpx
import pyotp
from playwright.sync_api import Page, Route, expect

from tests.browser.conftest import ConsoleWatch
from tests.browser.stack import Stack
from tests.browser.test_ui import HTTP_ERROR_LOG, sign_in, unique

PASSWORD = "a therapist's own passphrase"


def _make_user(stack: Stack, role: str = "therapist") -> str:
    name = unique(role[:4])
    with stack.client() as admin:
        response = admin.post(
            "/api/v1/users", json={"username": name, "role": role, "password": PASSWORD}
        )
        response.raise_for_status()
    return name


def _can_sign_in(stack: Stack, username: str, password: str) -> int:
    response = httpx.post(
        f"{stack.url}/api/v1/auth/login",
        json={"username": username, "password": password},
        timeout=10,
    )
    return response.status_code


def _sign_out(page: Page) -> None:
    page.get_by_role("button", name="Sign out").click()
    expect(page.get_by_role("button", name="Sign in")).to_be_visible()


def test_api_docs_render_with_the_internet_blocked(
    page: Page, stack: Stack, console: ConsoleWatch
) -> None:
    server = urlsplit(stack.url).netloc
    blocked: list[str] = []

    def only_the_server(route: Route) -> None:
        if urlsplit(route.request.url).netloc == server:
            route.continue_()
        else:
            blocked.append(route.request.url)
            route.abort("internetdisconnected")

    page.route("**/*", only_the_server)
    page.goto("/docs")
    # Swagger UI parses the whole document in the page: slow on a loaded test machine.
    expect(page.locator(".swagger-ui .info .title")).to_contain_text(
        "HE-LRR Studio", timeout=60_000
    )
    expect(page.get_by_role("button", name=re.compile("Authorize"))).to_be_visible()
    expect(page.locator(".opblock-summary-path", has_text="/api/v1/auth/login")).to_be_visible()
    page.get_by_role("button", name=re.compile("Authorize")).click()
    dialog = page.locator(".modal-ux")
    for scheme in ("sessionCookie", "csrfHeader", "personalToken", "robotToken"):
        expect(dialog).to_contain_text(scheme)
    assert blocked == [], f"/docs asked other hosts: {blocked}"


def test_therapist_changes_password_and_manages_tokens(
    page: Page, stack: Stack, console: ConsoleWatch
) -> None:
    name = _make_user(stack)
    sign_in(page, name, PASSWORD)
    page.get_by_role("link", name="Account").click()
    expect(page.get_by_role("heading", name="Your account")).to_be_visible()

    # A wrong current password is refused with the reason, and nothing changes.
    console.expect(HTTP_ERROR_LOG.format(status=403))
    console.expect(HTTP_ERROR_LOG.format(status=422))
    new_password = "my second passphrase here"
    form = page.get_by_role("form", name="Change password")
    form.get_by_label("Current password").fill("not my password")
    form.get_by_label("New password", exact=True).fill(new_password)
    form.get_by_label("Repeat the new password").fill(new_password)
    form.get_by_role("button", name="Change password").click()
    expect(form.locator(".error-notice")).to_contain_text("current_password is wrong")
    # A common password is refused by the server's list.
    form.get_by_label("Current password").fill(PASSWORD)
    form.get_by_label("New password", exact=True).fill("Password123456")
    form.get_by_label("Repeat the new password").fill("Password123456")
    form.get_by_role("button", name="Change password").click()
    expect(form.locator(".error-notice")).to_contain_text("too common")
    form.get_by_label("New password", exact=True).fill(new_password)
    form.get_by_label("Repeat the new password").fill(new_password)
    form.get_by_role("button", name="Change password").click()
    expect(page.get_by_text("Password changed.")).to_be_visible()
    assert _can_sign_in(stack, name, PASSWORD) == 401
    assert _can_sign_in(stack, name, new_password) == 200

    # A token: shown once, works as a bearer token, revoked from the list.
    tokens = page.get_by_role("form", name="New API token")
    tokens.get_by_label("Name").fill("weekly export")
    tokens.get_by_label("Expires").select_option("30")
    tokens.get_by_role("button", name="Create token").click()
    secret = page.get_by_test_id("secret").locator(".secret-value")
    expect(secret).to_have_text(re.compile(r"^hlu_"))
    token = secret.inner_text().strip()
    me = httpx.get(
        f"{stack.url}/api/v1/auth/me", headers={"Authorization": f"Bearer {token}"}, timeout=10
    )
    assert me.status_code == 200 and me.json()["username"] == name
    page.get_by_role("button", name="Done").click()
    expect(page.get_by_test_id("secret")).to_have_count(0)
    table = page.get_by_test_id("tokens-table")
    row = table.locator("tbody tr", has_text="weekly export")
    expect(row).to_contain_text(token[:8])
    expect(row).to_contain_text("valid until")
    page.once("dialog", lambda dialog: dialog.accept())
    row.get_by_role("button", name="Revoke").click()
    expect(row).to_contain_text("revoked")
    revoked = httpx.get(
        f"{stack.url}/api/v1/auth/me", headers={"Authorization": f"Bearer {token}"}, timeout=10
    )
    assert revoked.status_code == 401


def test_admin_resets_a_password_and_deactivates_the_user(page: Page, stack: Stack) -> None:
    name = _make_user(stack)
    sign_in(page)
    page.get_by_role("link", name="Admin").click()
    row = page.get_by_test_id("users-table").locator("tbody tr", has_text=name)
    page.once("dialog", lambda dialog: dialog.accept())
    row.get_by_role("button", name="Reset password").click()
    secret = page.get_by_test_id("secret")
    expect(secret).to_contain_text(f"New password of {name}")
    generated = secret.locator(".secret-value").inner_text().strip()
    assert _can_sign_in(stack, name, PASSWORD) == 401
    assert _can_sign_in(stack, name, generated) == 200
    row.get_by_role("button", name="Deactivate").click()
    expect(row.get_by_role("button", name="Reactivate")).to_be_visible()
    expect(row).to_contain_text("no")
    assert _can_sign_in(stack, name, generated) == 403


def test_admin_turns_on_one_time_codes_and_signs_in_with_one(
    page: Page, stack: Stack, console: ConsoleWatch
) -> None:
    name = _make_user(stack, "admin")
    sign_in(page, name, PASSWORD)
    page.goto("/account")
    expect(page.get_by_test_id("totp-status")).to_have_text("off")
    setup = page.get_by_role("form", name="Set up the second factor")
    setup.get_by_label("Current password").fill(PASSWORD)
    setup.get_by_role("button", name="Set up").click()
    expect(page.get_by_test_id("totp-qr")).to_be_visible()
    totp = pyotp.TOTP(page.get_by_test_id("totp-secret").inner_text().strip())
    confirm = page.get_by_role("form", name="Confirm the second factor")
    confirm.get_by_label("Code from the app").fill(totp.now())
    confirm.get_by_role("button", name="Turn on").click()
    expect(page.get_by_test_id("totp-status")).to_have_text("on")
    _sign_out(page)  # and back in without reloading (a sign-out once left ?next=/login behind)

    # The password alone now asks for the code; the code of the next 30-s step (the current
    # one was spent on enrolment) signs in.
    page.get_by_label("Username").fill(name)
    page.get_by_label("Password").fill(PASSWORD)
    console.expect(HTTP_ERROR_LOG.format(status=422))
    console.expect(HTTP_ERROR_LOG.format(status=401))
    page.get_by_role("button", name="Sign in").click()
    code_field = page.get_by_label("One-time code")
    expect(code_field).to_be_visible()
    later = dt.datetime.now(dt.UTC) + dt.timedelta(seconds=30)
    code_field.fill(f"{(int(totp.at(later)) + 1) % 1_000_000:06d}")
    page.get_by_role("button", name="Sign in").click()
    expect(page.locator(".error-notice")).to_contain_text("one-time code")
    expect(page.get_by_label("Password")).to_have_value(PASSWORD)  # kept for the retry
    code_field.fill(totp.at(later))
    page.get_by_role("button", name="Sign in").click()
    expect(page.get_by_role("heading", name="Subjects")).to_be_visible(timeout=20_000)
