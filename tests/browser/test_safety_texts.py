"""Safety events on the live page in plain words (issue 9, part 5): an emergency stop pressed on
the page shows what happened and what to do, with the technical code folded underneath, in the
banner and on the timeline — without reloading."""

from __future__ import annotations

import re

from playwright.sync_api import Page, expect

from tests.browser.stack import MISSED_DEADLINES, Stack
from tests.browser.test_ui import sign_in, unique


def test_an_emergency_stop_is_explained_in_plain_words(page: Page, stack: Stack) -> None:
    with stack.client() as client:
        subject = client.post("/api/v1/subjects", json={"code": unique("ST")}).json()
        planned = client.post("/api/v1/sessions", json={
            "subject_id": subject["id"], "robot_id": stack.robot_id, "mode": "motomed",
            "trajectory": {"kind": "circle"}, "duration_s": 60.0, "period_s": 0.01,
            "safety": {"max_missed_deadlines": MISSED_DEADLINES}, "synthetic": True,
        })  # fmt: skip
        assert planned.status_code == 201, planned.text
        session_id = planned.json()["id"]
    sign_in(page)
    page.goto(f"/sessions/{session_id}/live")
    expect(page.get_by_test_id("session-status")).to_have_text("planned")
    if page.get_by_test_id("banner-latched").count():
        page.get_by_role("button", name="Reset the robot").click()
        expect(page.get_by_test_id("banner-latched")).to_have_count(0)
    page.get_by_role("button", name="▶ Start").click()
    expect(page.get_by_test_id("session-status")).to_have_text("running")
    try:
        page.get_by_role("button", name=re.compile("emergency stop", re.I)).first.click()
        alert = page.locator('[data-testid="safety-alert"][data-kind="estop_request"]')
        expect(alert).to_be_visible(timeout=15_000)
        expect(alert).to_contain_text("Emergency stop")
        expect(alert).to_contain_text("Someone pressed an emergency stop button")
        expect(alert.get_by_test_id("safety-todo")).to_contain_text("Reset the robot")
        # The code stays available, folded under the technical details.
        expect(alert.locator("details code")).to_contain_text("estop_request")
        line = page.get_by_test_id("safety-list").locator('[data-kind="estop_request"]')
        expect(line).to_contain_text("Emergency stop")
        # The latched banner names its cause in words too (the last event: the request or the
        # robot's own e-stop that followed it).
        expect(page.get_by_test_id("banner-latched")).to_contain_text(
            re.compile("emergency stop", re.I)
        )
        expect(page.get_by_test_id("banner-latched")).not_to_contain_text("estop_")
    finally:
        with stack.client() as client:
            client.post(f"/api/v1/robots/{stack.robot_id}/estop")
            client.post(f"/api/v1/robots/{stack.robot_id}/reset")
