"""Care teams and the audit log in a real browser: a therapist outside a subject's care team
gets the pseudonymous page (no identity, notes or plan button, and a note why); a member adds a
colleague, who then gets the full page without reloading; an admin finds both looks in the
audit log by subject and checks the hash chain."""

from __future__ import annotations

import secrets

from playwright.sync_api import Page, expect

from tests.browser.stack import Stack
from tests.browser.test_ui import sign_in, unique


def _therapist(stack: Stack) -> tuple[str, str]:
    username, password = unique("ct"), secrets.token_urlsafe(18)
    with stack.client() as client:
        response = client.post(
            "/api/v1/users", json={"username": username, "role": "therapist", "password": password}
        )
        assert response.status_code == 201, response.text
    return username, password


def test_care_team_pages_and_the_audit_log(page: Page, stack: Stack) -> None:
    member, member_password = _therapist(stack)
    outsider, outsider_password = _therapist(stack)
    code = unique("CT-")
    with stack.client() as client:
        subject = client.post(
            "/api/v1/subjects",
            json={"code": code, "notes": "prefers mornings", "identity": {"full_name": "Ada L"}},
        ).json()
        member_id = next(u["id"] for u in client.get("/api/v1/users", params={"limit": 100})
                         .json()["items"] if u["username"] == member)  # fmt: skip
        outsider_id = next(u["id"] for u in client.get("/api/v1/users", params={"limit": 100})
                           .json()["items"] if u["username"] == outsider)  # fmt: skip
        added = client.put(f"/api/v1/subjects/{subject['id']}/care-team/{member_id}")
        assert added.status_code == 200, added.text

    sign_in(page, outsider, outsider_password)
    page.goto(f"/subjects/{subject['id']}")
    expect(page.get_by_role("heading", name=f"Subject {code}")).to_be_visible()
    expect(page.get_by_test_id("not-on-care-team")).to_contain_text(
        "not on this subject's care team"
    )
    expect(page.get_by_role("button", name="Plan a session")).to_have_count(0)
    expect(
        page.get_by_role("button", name="Show identifying details (recorded in the audit log)")
    ).to_have_count(0)
    expect(page.get_by_text("prefers mornings")).to_have_count(0)
    team = page.get_by_test_id("care-team")
    expect(team).to_contain_text(member)
    expect(team.get_by_role("button", name="Remove")).to_have_count(0)
    page.get_by_role("button", name="Sign out").click()

    sign_in(page, member, member_password)
    page.goto(f"/subjects/{subject['id']}")
    expect(page.get_by_text("prefers mornings")).to_be_visible()
    expect(page.get_by_role("button", name="Plan a session")).to_be_visible()
    page.get_by_label("Add a therapist").select_option(str(outsider_id))
    page.get_by_role("button", name="Add to the care team").click()
    expect(page.get_by_test_id("care-team")).to_contain_text(outsider)
    page.get_by_role("button", name="Show identifying details (recorded in the audit log)").click()
    expect(page.get_by_text("Ada L")).to_be_visible()
    page.get_by_role("button", name="Sign out").click()

    sign_in(page)
    page.get_by_role("link", name="Audit log").click()
    page.get_by_label("Subject").fill(code)
    page.get_by_role("button", name="Apply").click()
    table = page.get_by_test_id("audit-table")
    expect(table).to_contain_text("subject.identity.read")
    expect(table).to_contain_text(outsider)
    expect(table).to_contain_text(member)
    expect(table).to_contain_text("care_team.add")
    page.get_by_role("button", name="Verify the hash chain").click()
    expect(page.get_by_test_id("audit-verdict")).to_contain_text("audit log intact")
    with page.expect_download() as download:
        page.get_by_role("link", name="Download as CSV").click()
    text = download.value.path().read_text()
    assert text.startswith("id,at,actor_id,actor,action") and outsider in text
