"""The plan page's leg model and range-of-motion fields (components/LegSetup.tsx, LegView.tsx):
the patient's leg is drawn at the path's extremes with its angles against the limits, a limit
the path passes is flagged and the backend's refusal names the joint, the angle and the place;
the live page then shows the hip and knee angles (components/JointAngles.tsx)."""

from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path

from playwright.sync_api import Page, expect

from tests.browser.conftest import ConsoleWatch
from tests.browser.stack import MISSED_DEADLINES, Stack
from tests.browser.test_ui import HTTP_ERROR_LOG, create_subject, sign_in, unique

Shot = Callable[[Page, str], Path]


def test_plan_page_draws_the_leg_and_checks_the_range_of_motion(
    page: Page, stack: Stack, console: ConsoleWatch, shot: Shot
) -> None:
    sign_in(page)
    subject_id = create_subject(page, unique("ROM"))  # Table 2's subject 1: 1720, 430, 400 mm
    expect(page.get_by_test_id("subject-rom")).to_have_text(
        re.compile(r"hip -30…120°,\s*knee 0…135° \(the norm\)")
    )
    page.goto(f"/sessions/new?subject={subject_id}")
    expect(page.get_by_role("heading", name="Plan a session")).to_be_visible()
    leg = page.get_by_test_id("leg-setup")
    # The hip from the subject's height and the robot's seat: (−1050, 850 + 0.05 × 1720) mm.
    expect(leg).to_contain_text("Thigh 430 mm, calf 400 mm; hip at (-1050, 936) mm")
    view = page.get_by_test_id("leg-view")
    drawing = view.get_by_role("img", name="The patient's leg drawn at the path's extremes")
    expect(drawing).to_be_visible()
    expect(view).to_have_attribute("data-within", "yes")
    # The circle's extremes for this leg (controller/leg.py: knee 114.3° at most).
    expect(page.get_by_test_id("extreme-knee-flexion")).to_contain_text("114.3°")
    expect(page.get_by_test_id("extreme-knee-flexion")).to_contain_text("within")
    expect(leg.get_by_label("Knee flexion, most (°)")).to_have_value("")
    expect(leg).to_contain_text("empty: 135° (the norm)")
    shot(page, "leg-rom-01-within")

    # A tighter knee limit than the path needs: flagged here, refused by the backend.
    leg.get_by_label("Knee flexion, most (°)").fill("100")
    expect(view).to_have_attribute("data-within", "no")
    expect(page.get_by_test_id("extreme-knee-flexion")).to_contain_text("beyond the limit")
    expect(page.get_by_test_id("leg-warning")).to_contain_text("knee flexion")
    page.get_by_label("Active duration (s)").fill("30")
    console.expect(HTTP_ERROR_LOG.format(status=422))
    page.get_by_role("button", name=re.compile("Plan session")).click()
    refusal = leg.get_by_role("alert").filter(has_text="beyond the limit 100°")
    named = r"knee flexion 1\d\d\.\d° beyond the limit 100° at \d+ % of the path"
    expect(refusal).to_contain_text(re.compile(named))
    shot(page, "leg-rom-02-refused")

    # Out of range for the field itself: refused before sending.
    leg.get_by_label("Knee flexion, most (°)").fill("200")
    expect(page.get_by_test_id("setup-problems")).to_contain_text("Knee flexion, most")

    # A measured hip and the norm again: planned, and the live page shows the angles.
    leg.get_by_label("Knee flexion, most (°)").fill("")
    leg.get_by_label("Hip Y (measured) (mm)").fill("-1040")
    leg.get_by_label("Hip Z (measured) (mm)").fill("930")
    expect(leg).to_contain_text("hip at (-1040, 930) mm as measured")
    page.get_by_text("Safety and timing").click()
    page.get_by_label("Control period").select_option("10")
    page.get_by_label("Missed deadlines before a fault (ticks in a row)").fill(
        str(MISSED_DEADLINES)
    )
    page.get_by_role("button", name=re.compile("Plan session")).click()
    expect(page.get_by_test_id("session-status")).to_have_text("planned")
    session_id = int(re.search(r"/sessions/(\d+)/live", page.url).group(1))  # type: ignore[union-attr]
    expect(page.get_by_test_id("hip-angle")).to_contain_text("Hip flexion")
    expect(page.get_by_test_id("knee-angle")).to_contain_text("range 0…135°")

    # Running: the angles follow the pedal, within the seated range.
    if page.get_by_test_id("banner-latched").count():
        page.get_by_role("button", name="Reset the robot").click()
        expect(page.get_by_test_id("banner-latched")).to_have_count(0)
    page.get_by_role("button", name="▶ Start").click()
    expect(page.get_by_test_id("session-status")).to_have_text("running")
    for joint, low, high in (("hip", 45, 120), ("knee", 20, 130)):
        value = page.get_by_test_id(f"{joint}-value")
        expect(value).to_have_text(re.compile(r"^-?\d+ °$"))
        assert low <= int(value.inner_text().removesuffix(" °")) <= high
    page.wait_for_timeout(4000)
    shot(page, "leg-rom-03-live")
    page.once("dialog", lambda dialog: dialog.accept())
    page.get_by_role("button", name="■ Stop").click()
    expect(page.get_by_test_id("session-status")).to_have_text("completed", timeout=15_000)

    # The report: hip and knee over the cycle, with the range reached.
    page.goto(f"/sessions/{session_id}/report")
    expect(page.get_by_test_id("report-hip").locator("canvas")).to_have_count(1)
    expect(page.get_by_test_id("report-knee").locator("canvas")).to_have_count(1)
    expect(page.get_by_test_id("rom-reached")).to_contain_text("leg model with the hip as measured")
    shot(page, "leg-rom-04-report")
