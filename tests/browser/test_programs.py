"""Programs on the plan page (components/ProgramSegments.tsx): a 2-segment program built in the
form, saved as a template, planned from the template and run on the simulated robot, the live
page showing the current segment and its marker without a reload; "Repeat the last session"
fills the form with that plan."""

from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path

from playwright.sync_api import Page, expect

from tests.browser.stack import MISSED_DEADLINES, Stack
from tests.browser.test_ui import create_subject, sign_in, unique

Shot = Callable[[Page, str], Path]


def _segment(page: Page, index: int):  # type: ignore[no-untyped-def]
    return page.get_by_test_id(f"segment-{index}")


def test_a_program_is_saved_as_a_template_planned_from_it_run_and_repeated(
    page: Page, stack: Stack, shot: Shot
) -> None:
    sign_in(page)
    subject_id = create_subject(page, unique("PRG"))
    page.goto(f"/sessions/new?subject={subject_id}")
    expect(page.get_by_role("heading", name="Plan a session")).to_be_visible()

    # Build: a passive half minute at 6 rpm, then an active-assisted half minute.
    page.get_by_text("Segments (a program)").click()
    first = _segment(page, 0)
    first.get_by_label("Segment 1: training").select_option("passive")
    first.get_by_label(re.compile("^Time")).fill("0.5")
    first.get_by_label(re.compile("^Cadence")).fill("6")
    # rpm × cycle / 60: 6 × 2π·100 mm / 60 = 63 mm/s on the default circle.
    expect(first).to_contain_text("pedal speed 63 mm/s")
    first.get_by_label("Label").fill("Loosen")
    page.get_by_role("button", name="Add a segment").click()
    second = _segment(page, 1)
    second.get_by_label("Segment 2: training").select_option("active_assisted")
    second.get_by_label(re.compile("^Time")).fill("0.5")
    second.get_by_label(re.compile("^Minimum assisting speed")).fill("25")
    second.get_by_label("Label").fill("Push")
    expect(page.get_by_test_id("program-total")).to_contain_text("2 segments · total 1:00")
    expect(page.get_by_test_id("program-plan-total")).to_contain_text("Planned time 1:00")

    # Save it as this subject's template.
    page.get_by_text("Save as a template").click()
    name = unique("Two steps ")
    page.get_by_label("Template name").fill(name)
    page.get_by_label("For", exact=True).select_option("subject")
    page.get_by_role("button", name="Save template").click()
    expect(page.get_by_test_id("template-saved")).to_contain_text(f"Saved as “{name}”")
    shot(page, "programs-01-built")

    # Plan from the template: a fresh form, the template loaded.
    page.get_by_role("button", name="Reset the form").click()
    page.get_by_text("Segments (a program)").click()
    expect(page.get_by_test_id("segment-1")).to_have_count(0)
    page.get_by_label("Load a template").select_option(index=1)  # the only template
    page.get_by_role("button", name="Load", exact=True).click()
    expect(_segment(page, 1).get_by_label("Label")).to_have_value("Push")
    expect(_segment(page, 0).get_by_label(re.compile("^Cadence"))).to_have_value("6")
    page.get_by_text("Safety and timing").click()
    page.get_by_label("Control period").select_option("10")
    page.get_by_label("Missed deadlines before a fault (ticks in a row)").fill(
        str(MISSED_DEADLINES)
    )
    page.get_by_role("button", name=re.compile("Plan session")).click()
    expect(page.get_by_test_id("session-status")).to_have_text("planned")
    expect(page.get_by_test_id("current-segment")).to_have_text("2 segments planned")

    # Run it: the current segment follows the segment events, without a reload.
    page.evaluate("window.__notReloaded = true")
    if page.get_by_test_id("banner-latched").count():
        page.get_by_role("button", name="Reset the robot").click()
        expect(page.get_by_test_id("banner-latched")).to_have_count(0)
    page.get_by_role("button", name="▶ Start").click()
    expect(page.get_by_test_id("session-status")).to_have_text("running")
    current = page.get_by_test_id("current-segment")
    expect(current).to_contain_text(re.compile(r"^1 of 2 · Passive “Loosen” · 0:\d\d left$"),
                                    timeout=30_000)  # fmt: skip
    expect(current).to_contain_text(
        re.compile(r"^2 of 2 · Active-assisted “Push” · 0:\d\d left$"), timeout=60_000
    )
    # The controller's segment events reached the page (not only the planned times).
    expect(current).to_have_attribute("data-source", "events")
    shot(page, "programs-02-live")
    assert page.evaluate("window.__notReloaded") is True
    expect(page.get_by_test_id("session-status")).to_have_text("completed", timeout=60_000)
    session_id = int(re.search(r"/sessions/(\d+)/live", page.url).group(1))  # type: ignore[union-attr]

    # The report lists the segments with the times their events gave.
    page.goto(f"/sessions/{session_id}/report")
    segments = page.get_by_test_id("report-segments")
    expect(segments).to_contain_text("Loosen")
    expect(segments).to_contain_text("Active-assisted")
    expect(segments.locator("tbody tr")).to_have_count(2)
    expect(page.get_by_text("when the controller reported the segment's start")).to_be_visible()

    # Repeat the last session: the form holds that plan again.
    page.goto(f"/sessions/new?subject={subject_id}")
    page.get_by_role("button", name="Reset the form").click()
    page.get_by_test_id("repeat-last").click()
    expect(page.get_by_test_id("repeat-done")).to_be_visible()
    expect(_segment(page, 0).get_by_label("Label")).to_have_value("Loosen")
    expect(_segment(page, 1).get_by_label("Label")).to_have_value("Push")
    expect(_segment(page, 1).get_by_label(re.compile("^Minimum assisting speed"))).to_have_value(
        "25"
    )
    expect(page.get_by_label("Control period")).to_have_value("10")
    shot(page, "programs-03-repeated")
