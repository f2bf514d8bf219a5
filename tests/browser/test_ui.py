"""The web UI in a real browser against the real stack: a therapist's whole session (sign in,
create a subject, plan and start a short simulated MOTomed session, watch the live charts,
tune a parameter live, stop, answer the questionnaire, open the report, download the CSV), and
the things around it (login errors, keyboard use, refused values, idle logoff, admin pages).

Screenshots of every page go to ``artifacts/screenshots/`` (gitignored).
"""

from __future__ import annotations

import csv
import io
import re
import time
from collections.abc import Callable
from pathlib import Path

import httpx
import pytest
from playwright.sync_api import Page, expect

from controller.telemetry import COLUMN_NAMES
from tests.browser.conftest import ConsoleWatch
from tests.browser.stack import ADMIN_PASSWORD, ADMIN_USER, MISSED_DEADLINES, ROBOT_NAME, Stack

Shot = Callable[[Page, str], Path]

# Chromium logs every HTTP error answer to fetch() as a console error; tests that provoke one on
# purpose allow exactly that message.
HTTP_ERROR_LOG = r"Failed to load resource: the server responded with a status of {status}"


def sign_in(page: Page, username: str = ADMIN_USER, password: str = ADMIN_PASSWORD) -> None:
    page.goto("/subjects")
    page.get_by_label("Username").fill(username)
    page.get_by_label("Password").fill(password)
    page.get_by_role("button", name="Sign in").click()
    expect(page.get_by_role("heading", name="Subjects")).to_be_visible()


def unique(prefix: str) -> str:
    return f"{prefix}{int(time.time() * 1000) % 10_000_000}"


def create_subject(page: Page, code: str) -> int:
    page.get_by_role("link", name="+ New subject").click()
    page.get_by_label("Code (pseudonym, no names)").fill(code)
    page.get_by_label("Sex").select_option("male")
    page.get_by_label("Birth year").fill("1961")
    page.get_by_label("Affected side").select_option("left")
    # The paper's subject 1 (Table 2).
    page.get_by_label("Height (mm)").fill("1720")
    page.get_by_label("Weight (kg)").fill("75")
    page.get_by_label("Thigh length (mm)").fill("430")
    page.get_by_label("Calf length (mm)").fill("400")
    page.get_by_label("Diagnosis").fill("ischaemic stroke, left hemiparesis")
    page.get_by_role("button", name="Create subject").click()
    expect(page.get_by_role("heading", name=f"Subject {code}")).to_be_visible()
    match = re.search(r"/subjects/(\d+)$", page.url)
    assert match, page.url
    return int(match.group(1))


def test_therapist_runs_a_session_end_to_end(page: Page, stack: Stack, shot: Shot) -> None:
    if not stack.controller_available:
        pytest.fail("this checkout has no `helrr controller`: the live session cannot run")
    page.goto("/subjects")
    shot(page, "01-login")
    sign_in(page)

    code = unique("S")
    page.get_by_role("link", name="+ New subject").click()
    # A value outside the backend's range is refused before submission, with the reason.
    page.get_by_label("Code (pseudonym, no names)").fill(code)
    page.get_by_label("Height (mm)").fill("100")
    expect(page.get_by_text("Height: must be at least 500")).to_be_visible()
    expect(page.get_by_role("button", name="Create subject")).to_be_disabled()
    shot(page, "02-subject-form-refused")
    page.get_by_role("button", name="Cancel").click()
    subject_id = create_subject(page, code)
    expect(page.get_by_text("430 mm")).to_be_visible()
    shot(page, "03-subject-new")

    # Plan: the robot is listed online; the Eq. 20 map and the preview are drawn.
    page.get_by_role("main").get_by_role("button", name="Plan a session").click()
    expect(page.get_by_role("heading", name="Plan a session")).to_be_visible()
    expect(page.get_by_label("Subject")).to_have_value(str(subject_id))
    expect(page.get_by_test_id(f"robot-status-{ROBOT_NAME}")).to_contain_text("online")
    expect(page.get_by_test_id("eq20-plot").locator("canvas")).to_have_count(1)
    expect(page.get_by_role("img", name=re.compile("To-scale preview"))).to_be_visible()
    # Out of range: k_n above 10 s⁻¹ is refused with the reason, then corrected.
    page.get_by_label("Pull back onto the path").fill("20")
    expect(page.get_by_test_id("setup-problems")).to_contain_text("must be at most 10")
    expect(page.get_by_role("button", name=re.compile("Plan session"))).to_be_disabled()
    page.get_by_label("Pull back onto the path").fill("1")
    page.get_by_label("Active duration (s)").fill("40")
    page.get_by_text("Safety and timing").click()
    page.get_by_label("Control period").select_option("10")
    page.get_by_label("Missed deadlines before a fault (ticks in a row)").fill(
        str(MISSED_DEADLINES)
    )
    expect(page.get_by_test_id("setup-problems")).to_have_count(0)
    shot(page, "04-session-setup")
    # By keyboard: focus the submit button and press Enter.
    page.get_by_role("button", name=re.compile("Plan session")).press("Enter")

    expect(page.get_by_test_id("session-status")).to_have_text("planned")
    session_id = int(re.search(r"/sessions/(\d+)/live", page.url).group(1))  # type: ignore[union-attr]
    if page.get_by_test_id("banner-latched").count():
        page.get_by_role("button", name="Reset the robot").click()
        expect(page.get_by_test_id("banner-latched")).to_have_count(0)
    page.get_by_role("button", name="▶ Start").click()
    expect(page.get_by_test_id("session-status")).to_have_text("running")
    # The emergency stop: in the page's sticky bar, and in the header for the running robot.
    estops = page.get_by_role("button", name=re.compile("emergency stop", re.I))
    expect(estops).to_have_count(2)
    expect(estops.first).to_be_visible()
    expect(estops.last).to_be_visible()

    # Live chart data arrive: the charts' sample count grows while the robot runs.
    charts = page.get_by_test_id("live-charts")
    page.wait_for_function(
        "el => Number(el.dataset.samples) > 100", arg=charts.element_handle(), timeout=20_000
    )
    first = int(charts.get_attribute("data-samples") or 0)
    page.wait_for_timeout(1500)
    assert int(charts.get_attribute("data-samples") or 0) > first
    expect(page.get_by_test_id("elapsed")).not_to_have_text("—")

    # A live parameter change, confirmed and put on the timeline.
    tuning = page.get_by_role("form", name="Live parameter tuning")
    tuning.get_by_label("Effort needed to start moving").fill("12")
    tuning.get_by_role("button", name="Apply 1 change").click()
    entry = page.get_by_test_id("param-timeline").locator("li").last
    expect(entry).to_contain_text("F_i 10 → 12")
    expect(entry).to_have_attribute("data-state", "applied", timeout=15_000)
    page.wait_for_timeout(1000)
    shot(page, "05-live-session")

    # The robot's 3-D view, through the backend's authenticated proxy, while the pedal moves.
    expect(page.get_by_test_id("toggle-view3d")).to_have_text("Show the 3-D view")
    view = page.context.new_page()
    view.goto(f"/robots/{stack.robot_id}/view/")
    view.wait_for_selector("canvas", timeout=30_000)
    view.wait_for_timeout(4000)
    shot(view, "05b-view3d")
    view.close()

    # Stop ends the session early: it asks first.
    page.once("dialog", lambda dialog: dialog.accept())
    page.get_by_role("button", name="■ Stop").click()
    expect(page.get_by_test_id("session-status")).to_have_text("completed", timeout=15_000)
    expect(page.get_by_test_id("session-ended")).to_be_visible()
    shot(page, "06-live-ended")

    # The questionnaire keeps its draft across a reload.
    page.get_by_role("button", name="Answer the questionnaire").click()
    expect(page.get_by_role("heading", name="How did the session feel?")).to_be_visible()
    page.get_by_test_id("feeling-excitement").click()
    page.get_by_label("Comment (optional)").fill("liked the pace; calf tired at the end")
    page.reload()
    expect(page.get_by_text("Your unsent answer was restored.")).to_be_visible()
    expect(page.get_by_role("radio", name=re.compile("excitement"))).to_be_checked()
    expect(page.get_by_label("Comment (optional)")).to_have_value(
        "liked the pace; calf tired at the end"
    )
    shot(page, "07-questionnaire")
    page.get_by_role("button", name="Store the answer").click()

    # The report: plots, features, timeline, questionnaire, exports.
    expect(
        page.get_by_role("heading", name=re.compile(f"Session report {session_id}"))
    ).to_be_visible()
    expect(page.get_by_test_id("report-questionnaire")).to_contain_text("excitement")
    expect(page.get_by_test_id("report-changes")).to_contain_text("F_i 10 → 12")
    for chart in ("report-error", "report-force", "report-speed"):
        expect(page.get_by_test_id(chart).locator("canvas")).to_have_count(1)
    page.wait_for_timeout(500)
    shot(page, "08-report")

    with page.expect_download() as download_info:
        page.get_by_test_id("export-csv").click()
    download = download_info.value
    assert download.suggested_filename == f"session-{session_id}.csv"
    text = Path(download.path()).read_text(encoding="utf-8")
    rows = list(csv.reader(io.StringIO(text)))
    assert rows[0] == list(COLUMN_NAMES)
    with stack.client() as client:
        stored = client.get(f"/api/v1/sessions/{session_id}").json()
    assert len(rows) - 1 == stored["n_samples"] > 500
    ticks = [int(row[0]) for row in rows[1:]]
    assert ticks == list(range(ticks[0], ticks[0] + len(ticks)))  # complete, in order
    assert all(len(row) == len(COLUMN_NAMES) for row in rows[1:])
    f_i_col = COLUMN_NAMES.index("mcf_filtered_n")
    assert max(abs(float(row[f_i_col])) for row in rows[1:]) > 10.0  # the patient pushed

    with page.expect_download() as json_info:
        page.get_by_test_id("export-json").click()
    assert json_info.value.suggested_filename == f"session-{session_id}.json"

    # The subject's history lists the session with its features and score.
    page.goto(f"/subjects/{subject_id}")
    history = page.get_by_test_id("history-table")
    expect(history).to_contain_text("completed")
    expect(history).to_contain_text("3 (excitement)")
    page.wait_for_timeout(500)
    shot(page, "09-subject-history")


def test_login_errors_are_shown_plainly_and_keyboard_works(
    page: Page, console: ConsoleWatch, shot: Shot
) -> None:
    console.expect(HTTP_ERROR_LOG.format(status=401))
    page.goto("/")
    expect(page).to_have_url(re.compile(r"/login\?next="))
    page.get_by_label("Username").fill(ADMIN_USER)
    page.get_by_label("Password").fill("not-the-password")
    page.keyboard.press("Enter")
    alert = page.get_by_role("alert")
    expect(alert).to_contain_text("Could not sign in: wrong username or password")
    expect(alert).to_contain_text("HTTP 401")
    shot(page, "10-login-error")
    # Keyboard only: focus the password, type, submit with Enter.
    page.get_by_label("Password").fill("")
    page.get_by_label("Password").focus()
    page.keyboard.type(ADMIN_PASSWORD)
    page.keyboard.press("Enter")
    expect(page.get_by_role("heading", name="Subjects")).to_be_visible()
    page.keyboard.press("Tab")
    expect(page.locator(":focus")).to_have_text("Skip to content")


def test_subject_search_and_validation_from_the_api(page: Page, console: ConsoleWatch) -> None:
    sign_in(page)
    code = unique("T")
    create_subject(page, code)
    # A code already taken: the backend's 409 is shown the same way as every API error.
    console.expect(HTTP_ERROR_LOG.format(status=409))
    page.goto("/subjects/new")
    page.get_by_label("Code (pseudonym, no names)").fill(code)
    page.get_by_role("button", name="Create subject").click()
    expect(page.locator(".error-notice")).to_contain_text("Could not save the subject")
    expect(page.locator(".error-notice")).to_contain_text("HTTP 409")
    page.get_by_role("button", name="Cancel").click()
    page.get_by_label("Search by code or diagnosis").fill(code)
    table = page.get_by_test_id("subjects-table")
    expect(table.locator("tbody tr")).to_have_count(1)
    expect(table).to_contain_text(code)


def test_idle_logoff(page: Page, console: ConsoleWatch) -> None:
    # A poll already in flight when the page signs itself out is answered 401, and Chromium
    # logs every failed fetch; that one is the expected end of the session, not a page error.
    console.expect(HTTP_ERROR_LOG.format(status=401))
    page.clock.install()
    sign_in(page)
    page.clock.fast_forward("14:05")
    expect(page.get_by_role("alertdialog", name="Idle logoff")).to_be_visible()
    page.get_by_role("button", name="Stay signed in").click()
    expect(page.get_by_role("alertdialog")).to_have_count(0)
    page.clock.fast_forward("15:30")
    expect(page.get_by_role("heading", name="HE-LRR Studio")).to_be_visible()
    expect(page.get_by_text("signed out after a long time without activity")).to_be_visible()


def test_admin_lists_users_and_robots(page: Page, stack: Stack, shot: Shot) -> None:
    sign_in(page)
    page.get_by_role("link", name="Admin").click()
    expect(page.get_by_test_id("users-table")).to_contain_text(ADMIN_USER)
    robots = page.get_by_test_id("robots-table")
    expect(robots).to_contain_text(ROBOT_NAME)
    if stack.controller_available:
        expect(robots).to_contain_text("online")
    name = unique("therapist")
    page.get_by_label("Username").fill(name)
    page.get_by_label("Display name").fill("Dr. Test")
    page.get_by_role("button", name=re.compile("Create")).click()
    expect(page.get_by_test_id("secret")).to_contain_text(f"Password of {name}")
    expect(page.get_by_test_id("users-table")).to_contain_text(name)
    shot(page, "11-admin")
    # Someone fails to sign in as the new user: the admin sees it and lifts the delays.
    for _ in range(4):
        httpx.post(f"{stack.url}/api/v1/auth/login", json={"username": name, "password": "no"})
    page.get_by_role("link", name="Sessions").click()
    page.get_by_role("link", name="Admin").click()
    expect(page.get_by_test_id(f"failed-{name}")).to_have_text(" · 4 failed sign-ins")
    page.get_by_role("button", name=f"Unlock {name}").click()
    expect(page.get_by_test_id(f"failed-{name}")).to_have_count(0)
    expect(page.get_by_role("button", name=f"Unlock {name}")).to_have_count(0)
