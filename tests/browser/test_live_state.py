"""The pages follow the robot's and the session's true state as it changes, WITHOUT a reload:
an e-stop, a reset, a fault injected into the simulated robot (through the controller's
debug fault socket, controller/robot/fault_socket.py), Pause/Resume/Stop, the controller killed
and back, the backend killed and back. Every test marks the page's window and checks at the
end that the mark is still there (the page never reloaded), and every route of the UI's router
is reloaded once to prove it serves the UI.

The pushes reach the page within milliseconds; PUSH_MS allows for the shared, loaded machine
these tests run on (the requirement is 1 s on a clinic's computer).
"""

from __future__ import annotations

import re
import time
from collections.abc import Iterator
from typing import Any

import pytest
from playwright.sync_api import Dialog, Page, expect

from controller.robot.fault_socket import inject_fault
from tests.browser.conftest import ConsoleWatch
from tests.browser.stack import MISSED_DEADLINES, ROBOT_NAME, Stack
from tests.browser.test_ui import Shot, sign_in, unique

PUSH_MS = 3000
"""How long a pushed change may take to show (1 s required; the margin is the machine's load)."""
RESTART_MS = 90_000
"""A killed process started again: the controller's start-up and the link's backoff."""
CONNECTION_ERRORS = (
    r"WebSocket connection to .* failed",
    r"Failed to load resource",
    r"ERR_CONNECTION_REFUSED",
)


def plan_session(stack: Stack, *, duration_s: float = 120.0) -> int:
    """A planned simulated MOTomed session on the stack's robot (through the API)."""
    with stack.client() as client:
        subject = client.post(
            "/api/v1/subjects",
            json={"code": unique("L"), "sex": "female", "birth_year": 1958,
                  "affected_side": "right", "height_mm": 1650.0, "weight_kg": 62.0,
                  "thigh_length_mm": 420.0, "calf_length_mm": 390.0},
        )  # fmt: skip
        assert subject.status_code == 201, subject.text
        session = client.post(
            "/api/v1/sessions",
            json={"subject_id": subject.json()["id"], "robot_id": stack.robot_id,
                  "mode": "motomed", "trajectory": {"kind": "circle"}, "direction": "ccw",
                  "duration_s": duration_s, "period_s": stack.period_s,
                  "safety": {"max_missed_deadlines": MISSED_DEADLINES}, "synthetic": True},
        )  # fmt: skip
        assert session.status_code == 201, session.text
        return int(session.json()["id"])


def robot_state(stack: Stack) -> str | None:
    with stack.client() as client:
        link = client.get(f"/api/v1/robots/{stack.robot_id}/link").json()
    state: str | None = link["state"] if link["online"] else None
    return state


def settle_robot(stack: Stack) -> None:
    """Leave the robot ready for the next test (a reset when a test left it latched)."""
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        state = robot_state(stack)
        if state in ("ready", "stopped"):
            return
        if state in ("fault", "estop"):
            inject_fault(stack.fault_socket, {"kind": "clear"})
            with stack.client() as client:
                client.post(f"/api/v1/robots/{stack.robot_id}/reset")
        time.sleep(0.5)
    pytest.fail(f"the robot did not get ready again: {robot_state(stack)}")


IDLE_TIMING_FAULT = "consecutive control deadlines missed"
"""The idle simulator's deadline-streak fault on a loaded machine (issue 9 part 5, fixed on its
own branch): not what these tests are about, so a test meeting it between its steps resets it
and goes on; every other latch fails the test."""


def expect_ready(page: Page, stack: Stack, timeout_ms: float = PUSH_MS) -> None:
    """Start becomes enabled; an idle timing fault meanwhile is reset (see IDLE_TIMING_FAULT)."""
    banner = page.get_by_test_id("banner-latched")
    deadline = time.monotonic() + timeout_ms / 1000 + 60
    while True:
        try:
            expect(start_button(page)).to_be_enabled(timeout=timeout_ms)
            return
        except AssertionError:
            shown = (banner.text_content() or "") if banner.count() else ""
            if time.monotonic() > deadline or IDLE_TIMING_FAULT not in shown:
                raise
            with stack.client() as client:
                client.post(f"/api/v1/robots/{stack.robot_id}/reset")
            timeout_ms = 30_000


def mark_window(page: Page) -> None:
    page.evaluate("window.__notReloaded = true")


def assert_not_reloaded(page: Page) -> None:
    assert page.evaluate("window.__notReloaded === true"), "the page reloaded"


def open_live(page: Page, session_id: int) -> None:
    page.goto(f"/sessions/{session_id}/live")
    expect(page.get_by_test_id("session-status")).to_have_text("planned")
    mark_window(page)


def start_button(page: Page) -> Any:
    return page.get_by_role("button", name="▶ Start")


def live_bar_estop(page: Page) -> Any:
    return page.locator(".live-bar").get_by_test_id("estop")


@pytest.fixture
def live_page(page: Page, stack: Stack) -> Iterator[Page]:
    if not stack.controller_available:
        pytest.fail("this checkout has no `helrr controller`: the live session cannot run")
    settle_robot(stack)
    sign_in(page)
    yield page
    # The next test (of any file) finds the robot ready, whatever this one left behind.
    settle_robot(stack)


def test_estop_reset_and_start_again_without_a_reload(live_page: Page, stack: Stack) -> None:
    page = live_page
    first = plan_session(stack)
    second = plan_session(stack)
    open_live(page, first)
    expect_ready(page, stack)
    start_button(page).click()
    expect(page.get_by_test_id("session-status")).to_have_text("running")
    expect(page.get_by_test_id("remaining").get_by_role("progressbar")).to_be_visible()
    expect(page.get_by_test_id("remaining")).to_contain_text("of 2:00")

    # Pause needs no confirmation; the phase card follows the state.
    dialogs: list[str] = []

    def dismiss(dialog: Dialog) -> None:
        dialogs.append(dialog.message)
        dialog.dismiss()

    page.on("dialog", dismiss)
    page.get_by_role("button", name="❚❚ Pause").click()
    expect(page.get_by_test_id("session-status")).to_have_text("paused")
    expect(page.get_by_test_id("phase")).to_contain_text("paused")
    assert dialogs == []
    page.get_by_role("button", name="▶ Resume").click()
    expect(page.get_by_test_id("session-status")).to_have_text("running")
    expect(page.get_by_test_id("phase")).not_to_contain_text("paused")
    # Stop asks; dismissed, the session goes on.
    page.get_by_role("button", name="■ Stop").click()
    assert len(dialogs) == 1 and "End session" in dialogs[0]
    expect(page.get_by_test_id("session-status")).to_have_text("running")
    page.remove_listener("dialog", dismiss)

    # The emergency stop: the banner with its cause and Reset, the session aborted, no controls.
    live_bar_estop(page).click()
    banner = page.get_by_test_id("banner-latched")
    expect(banner).to_contain_text("EMERGENCY STOP", timeout=PUSH_MS)
    expect(page.get_by_test_id("session-status")).to_have_text("aborted", timeout=PUSH_MS)
    expect(page.get_by_test_id("phase")).to_have_text("aborted")
    expect(page.get_by_role("button", name="■ Stop")).to_have_count(0)
    # The header's pill names the latch too, in red, with its Reset.
    pill = page.locator(".app-header").get_by_test_id(f"latch-{ROBOT_NAME}")
    expect(pill).to_contain_text("EMERGENCY STOP")

    banner.get_by_role("button", name="Reset the robot").click()
    expect(banner).to_have_count(0, timeout=PUSH_MS)
    expect(pill).to_have_count(0, timeout=PUSH_MS)

    # Start again: the next planned session, reached through the sessions list (client routes).
    page.locator(".app-header").get_by_role("link", name="Sessions").click()
    row = page.get_by_test_id(f"session-row-{first}")
    expect(row.get_by_test_id("session-row-status")).to_have_text("aborted")
    page.get_by_test_id(f"session-row-{second}").get_by_role("link", name="Live view").click()
    expect(page.get_by_test_id("session-status")).to_have_text("planned")
    expect_ready(page, stack, 30_000)  # idle → ready after a reset
    start_button(page).click()
    expect(page.get_by_test_id("session-status")).to_have_text("running")
    page.once("dialog", lambda dialog: dialog.accept())
    page.get_by_role("button", name="■ Stop").click()
    expect(page.get_by_test_id("session-status")).to_have_text("completed", timeout=15_000)
    expect(page.get_by_test_id("phase")).to_have_text("completed")
    assert_not_reloaded(page)


def test_an_injected_fault_shows_everywhere_and_resets_without_a_reload(
    live_page: Page, stack: Stack, shot: Shot
) -> None:
    page = live_page
    session_id = plan_session(stack)
    open_live(page, session_id)
    expect_ready(page, stack)

    # A fault while the robot waits: the page must not offer Start on a faulted robot.
    answer = inject_fault(stack.fault_socket, {"kind": "drive_fault", "duration_s": 0.5})
    assert answer["ok"], answer
    banner = page.get_by_test_id("banner-latched")
    expect(banner).to_contain_text("FAULT", timeout=PUSH_MS)
    # The cause in plain words (controller/safety_texts.py), not the technical code.
    expect(banner).to_contain_text("Drive fault — A motor drive reported a fault")
    expect(start_button(page)).to_be_disabled()
    shot(page, "live-state-01-idle-fault")

    # The plan page shows it in red with its cause and Reset, and refuses to plan on it.
    page.locator(".app-header").get_by_role("link", name="Plan a session").click()
    badge = page.get_by_test_id(f"robot-status-{ROBOT_NAME}")
    expect(badge).to_have_text("FAULT")
    expect(badge).to_have_class(re.compile(r"\brobot-latched\b"))
    expect(badge).not_to_have_class(re.compile(r"\brobot-online\b"))
    expect(page.get_by_test_id("setup-problems")).to_contain_text("reset it first")
    latch = page.get_by_role("main").get_by_test_id(f"latch-{ROBOT_NAME}")
    expect(latch).to_contain_text("Drive fault — A motor drive reported a fault")
    shot(page, "live-state-02-plan-fault")
    latch.get_by_role("button", name="Reset the robot").click()
    expect(badge).to_contain_text("ready", timeout=30_000)
    expect(badge).to_have_class(re.compile(r"\brobot-online\b"))

    # Back on the live page (history, not a reload): Start works again.
    page.go_back()
    expect(page.get_by_test_id("session-status")).to_have_text("planned")
    expect(banner).to_have_count(0)
    expect_ready(page, stack)
    start_button(page).click()
    expect(page.get_by_test_id("session-status")).to_have_text("running")

    # A fault during the session: the session ends as a fault, Stop goes, the banner stays.
    answer = inject_fault(stack.fault_socket, {"kind": "drive_fault", "duration_s": 0.5})
    assert answer["ok"], answer
    expect(banner).to_contain_text("FAULT", timeout=PUSH_MS)
    expect(page.get_by_test_id("session-status")).to_have_text("fault", timeout=PUSH_MS)
    expect(page.get_by_test_id("phase")).to_have_text("stopped by a fault")
    expect(page.get_by_role("button", name="■ Stop")).to_have_count(0)
    expect(page.get_by_role("button", name="❚❚ Pause")).to_have_count(0)
    shot(page, "live-state-03-session-fault")
    page.wait_for_timeout(600)  # the injected fault's window ends; then the reset holds
    banner.get_by_role("button", name="Reset the robot").click()
    expect(banner).to_have_count(0, timeout=PUSH_MS)
    expect(page.get_by_test_id("session-status")).to_have_text("fault")  # ended stays ended
    assert_not_reloaded(page)


def test_the_controller_killed_and_back(
    live_page: Page, stack: Stack, console: ConsoleWatch
) -> None:
    page = live_page
    session_id = plan_session(stack)
    open_live(page, session_id)
    expect_ready(page, stack)
    # The 3-D view spans the page, so the robot has room beside viser's panel (~20 rem).
    page.get_by_test_id("toggle-view3d").click()
    box = page.get_by_test_id("view3d").bounding_box()
    assert box is not None and box["width"] >= 1000 and box["height"] >= 500, box
    page.get_by_test_id("toggle-view3d").click()
    stack.kill("controller")
    try:
        lost = page.get_by_test_id("banner-robot")
        expect(lost).to_contain_text("offline", timeout=PUSH_MS)
        expect(start_button(page)).to_be_disabled()
        expect(page.get_by_test_id("start-blocked")).to_contain_text("offline")
    finally:
        stack.restart("controller")
    expect(page.get_by_test_id("banner-robot")).to_have_count(0, timeout=PUSH_MS)
    expect_ready(page, stack, 30_000)
    assert_not_reloaded(page)


def test_the_backend_killed_and_back(live_page: Page, stack: Stack, console: ConsoleWatch) -> None:
    for pattern in CONNECTION_ERRORS:
        console.expect(pattern)
    page = live_page
    session_id = plan_session(stack)
    open_live(page, session_id)
    expect_ready(page, stack)
    stack.kill("backend")
    try:
        expect(page.get_by_test_id("banner-link")).to_contain_text(
            "Connection to the server lost", timeout=PUSH_MS
        )
        # Nothing can be started while the robot's state is unknown.
        expect(start_button(page)).to_be_disabled()
        expect(page.get_by_test_id("start-blocked")).to_contain_text("No connection")
        # It stays up while the server is away (no flicker between reconnect attempts).
        page.wait_for_timeout(1500)
        expect(page.get_by_test_id("banner-link")).to_be_visible()
        expect(live_bar_estop(page)).to_be_enabled()
    finally:
        stack.restart("backend")
    expect(page.get_by_test_id("banner-link")).to_have_count(0, timeout=RESTART_MS)
    # The controller dials back in by itself; the page learns it from the stream's snapshot.
    expect_ready(page, stack, RESTART_MS)
    start_button(page).click()
    expect(page.get_by_test_id("session-status")).to_have_text("running")
    page.once("dialog", lambda dialog: dialog.accept())
    page.get_by_role("button", name="■ Stop").click()
    expect(page.get_by_test_id("session-status")).to_have_text("completed", timeout=15_000)
    assert_not_reloaded(page)


def test_the_figures_survive_a_reload(live_page: Page, stack: Stack) -> None:
    page = live_page
    session_id = plan_session(stack)
    open_live(page, session_id)
    expect_ready(page, stack)
    start_button(page).click()
    expect(page.get_by_test_id("session-status")).to_have_text("running")
    expect(page.get_by_test_id("cycles")).not_to_have_text(re.compile(r"^(—|0)"), timeout=30_000)
    page.reload()
    # At once from the robot's latest status and the stored samples, not blank until new data.
    expect(page.get_by_test_id("elapsed")).not_to_have_text("—", timeout=PUSH_MS)
    expect(page.get_by_test_id("cycles")).not_to_have_text(re.compile(r"^(—|0)"), timeout=PUSH_MS)
    expect(page.get_by_test_id("phase")).to_have_text("active (FPVC)")
    expect(page.get_by_test_id("remaining").get_by_role("progressbar")).to_be_visible()
    page.once("dialog", lambda dialog: dialog.accept())
    page.get_by_role("button", name="■ Stop").click()
    expect(page.get_by_test_id("session-status")).to_have_text("completed", timeout=15_000)
    expect(page.get_by_test_id("phase")).to_have_text("completed")


ROUTES = [
    "/", "/subjects", "/subjects/new", "/participation", "/sessions", "/sessions/new", "/admin",
]  # fmt: skip


def test_reloading_a_route_serves_the_ui(page: Page, stack: Stack) -> None:
    sign_in(page)
    for path in ROUTES:
        page.goto(path)
        expect(page.get_by_text('{"detail":"Not Found"}')).to_have_count(0)
        expect(page.locator(".app-header")).to_be_visible()


def test_reverse_turns_a_motomed_session_without_a_reload(live_page: Page, stack: Stack) -> None:
    page = live_page
    session_id = plan_session(stack)
    open_live(page, session_id)
    expect_ready(page, stack)
    start_button(page).click()
    expect(page.get_by_test_id("session-status")).to_have_text("running")
    direction = page.get_by_test_id("session-direction")
    expect(direction).to_have_text(", counter-clockwise")
    # The controller refuses a reversal during the approach to the path's start.
    expect(page.get_by_test_id("phase")).to_have_text("active (FPVC)", timeout=60_000)
    page.get_by_test_id("reverse-direction").click()
    expect(direction).to_have_text(", clockwise", timeout=PUSH_MS + 10_000)  # through a stop
    expect(page.get_by_test_id("session-status")).to_have_text("running")
    with stack.client() as client:
        events = client.get(f"/api/v1/sessions/{session_id}/events").json()["items"]
    turned = [e for e in events if e["type"] == "direction"]
    assert [(e["direction"], e["cause"]) for e in turned] == [("cw", "therapist")], turned
    assert turned[0]["by"], turned  # who asked, from the signed-in user
    page.once("dialog", lambda dialog: dialog.accept())
    page.get_by_role("button", name="■ Stop").click()
    expect(page.get_by_test_id("session-status")).to_have_text("completed", timeout=15_000)
    assert_not_reloaded(page)
