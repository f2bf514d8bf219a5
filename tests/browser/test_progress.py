"""The subject's progress page in a real browser against the real stack: two sessions simulated
on the virtual patient (``helrr simulate cohort``, 90 s of active phase each: they train) and
one that the robot reports as faulted after 1 s with 0 cycles (through the robot's own HTTP
routes, as a controller does). The weekly table counts the two, the faulted one is listed and
marked, the subject page's trends leave it out the same way, and the print stylesheet hides the
navigation and the buttons and keeps the table and charts within an A4 portrait page.

Screenshots go to ``artifacts/screenshots/`` (gitignored).
"""

from __future__ import annotations

import json
import subprocess
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import pytest
from playwright.sync_api import Page, expect

from tests.browser.stack import REPO, Stack, helrr_command
from tests.browser.test_ui import sign_in, unique

Shot = Callable[[Page, str], Path]

A4_PORTRAIT_PRINTABLE_PX = 703
"""A4's 210 mm less the page's 2 × 12 mm margins, in CSS pixels (96 per inch)."""


@pytest.fixture(scope="module")
def subject_with_a_fault(stack: Stack) -> dict[str, Any]:
    prefix = unique("PG")
    result = subprocess.run(
        [*helrr_command(), "simulate", "cohort", "--subjects", "1", "--tasks", "2",
         "--task-seconds", "90", "--prefix", prefix, "--json"],
        cwd=REPO, env=stack.env(), capture_output=True, text=True, timeout=300, check=False,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["statuses"] == {"completed": 2}
    subject: dict[str, Any] = report["subjects"][0]
    token = (stack.root / "robot-token").read_text(encoding="utf-8").strip()
    with stack.client() as admin:
        planned = admin.post("/api/v1/sessions", json={
            "subject_id": subject["id"], "mode": "motomed", "duration_s": 600.0,
            "robot_id": stack.robot_id,
        })  # fmt: skip
        assert planned.status_code == 201, planned.text
        session_id = planned.json()["id"]
    robot = httpx.Client(base_url=stack.url, timeout=10.0,
                         headers={"Authorization": f"Bearer {token}"})  # fmt: skip
    with robot:
        events = [
            {"type": "state", "tick": 0, "time_s": 0.0, "status": "running"},
            {"type": "state", "tick": 100, "time_s": 1.0, "status": "fault"},
        ]
        answer = robot.post(f"/api/v1/robot/sessions/{session_id}/events", json={"events": events})
        assert answer.status_code == 200, answer.text
        answer = robot.post(f"/api/v1/robot/sessions/{session_id}/summary", json={
            "wall_s": 1.0, "active_s": 1.0,
            "cycles": 0, "distance_mm": 0.0, "mean_speed_mm_s": 0.0, "rms_error_mm": 30.0,
            "mav_n": 90.0, "rms_n": 95.0, "var_n2": 9000.0, "zc": 0, "n_samples": 0,
            "dropped_samples": 0,
        })  # fmt: skip
        assert answer.status_code == 200, answer.text
    subject["faulted_session_id"] = session_id
    return subject


def test_progress_page_marks_the_faulted_session_and_prints(
    page: Page, stack: Stack, shot: Shot, subject_with_a_fault: dict[str, Any]
) -> None:
    subject_id = subject_with_a_fault["id"]
    faulted = subject_with_a_fault["faulted_session_id"]
    sign_in(page)
    page.goto(f"/subjects/{subject_id}")
    # The subject page's trends leave the faulted session out and say why.
    expect(page.get_by_test_id("history-trends")).to_be_visible()
    left_out = page.get_by_test_id(f"left-out-{faulted}")
    expect(left_out).to_contain_text("faulted after 1 s with 0 cycles")
    page.get_by_role("link", name="Progress by week (printable)").click()
    expect(
        page.get_by_role("heading", name=f"Progress of subject {subject_with_a_fault['code']}")
    ).to_be_visible()

    weeks = page.get_by_test_id("progress-weeks")
    expect(weeks).to_be_visible()
    expect(weeks.get_by_role("columnheader", name="Mean power W")).to_be_visible()
    rows = weeks.locator("tbody tr")
    expect(rows).to_have_count(1)  # all three today: one ISO week
    expect(rows.first.locator("td").nth(1)).to_have_text("2 (1)")  # two trained, one not
    total = page.get_by_test_id("progress-total")
    expect(total).to_contain_text("2 of 3")
    marked = page.get_by_test_id(f"untrained-{faulted}")
    expect(marked).to_contain_text("not trained")
    expect(marked).to_contain_text("faulted after 1 s with 0 cycles")
    expect(page.get_by_test_id("progress-trends")).to_be_visible()
    expect(page.get_by_role("button", name="Print")).to_be_visible()
    expect(page.get_by_role("navigation", name="Main")).to_be_visible()
    shot(page, "progress-screen")

    page.set_viewport_size({"width": A4_PORTRAIT_PRINTABLE_PX, "height": 1000})
    page.emulate_media(media="print")
    expect(page.get_by_role("navigation", name="Main")).to_be_hidden()
    expect(page.get_by_role("button", name="Print")).to_be_hidden()
    expect(page.locator("main button:visible")).to_have_count(0)
    expect(weeks).to_be_visible()
    expect(marked).to_be_visible()
    # Nothing wider than the page: the tables and every chart fit A4 portrait.
    widest = page.evaluate(
        """() => Math.max(...[...document.querySelectorAll('main table, main .chart, main canvas')]
                   .map((e) => e.getBoundingClientRect().right))"""
    )
    assert widest <= A4_PORTRAIT_PRINTABLE_PX + 1, widest
    shot(page, "progress-print")
    page.emulate_media(media="screen")
