"""The patient's screen in a real browser against the real stack: the therapist opens it from the
live page (link and QR code), it runs signed out at tablet (1024×768) and TV (1920×1080) sizes
with the effort marker over the green band, pace and time left readable from 3 m, it closes when
the therapist revokes it, and the patient's stop request stops the session, after which the link
no longer opens anything.

Readable from 3 m, as checked here: the goal and the figures are at least 48/56 CSS px high on
the tablet (≈ 10 mm on a 10" screen: ≈ 12 arcminutes at 3 m, over twice the acuity limit) and
96/110 px on the TV (≈ 60 mm on a 55" screen), white or saturated colours on black with a
contrast ratio of at least 7:1 (WCAG AAA), and nothing needs scrolling.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from contextlib import contextmanager

from playwright.sync_api import Browser, ConsoleMessage, Page, expect

from tests.browser.stack import Stack
from tests.browser.test_live_state import (
    PUSH_MS,
    expect_ready,
    live_page,  # noqa: F401 - the fixture: a signed-in page, the robot settled before and after
    open_live,
    plan_session,
    start_button,
)
from tests.browser.test_ui import Shot

TABLET = {"width": 1024, "height": 768}
TV = {"width": 1920, "height": 1080}
# (goal, figure) minimum font sizes, CSS px, per screen (see the module text).
MIN_FONT_PX = {"tablet": (48, 56), "tv": (96, 110)}

CONTRAST_JS = """(el) => {
  const rgb = (s) => s.match(/[\\d.]+/g).slice(0, 3).map(Number);
  const lum = ([r, g, b]) => {
    const f = (c) => { c /= 255; return c <= 0.03928 ? c / 12.92 : ((c + 0.055) / 1.055) ** 2.4; };
    return 0.2126 * f(r) + 0.7152 * f(g) + 0.0722 * f(b);
  };
  const clear = (e) => getComputedStyle(e).backgroundColor.includes('rgba(0, 0, 0, 0)');
  let bg = el;
  while (bg && clear(bg)) bg = bg.parentElement;
  const a = lum(rgb(getComputedStyle(el).color));
  const b = lum(rgb(getComputedStyle(bg).backgroundColor));
  return (Math.max(a, b) + 0.05) / (Math.min(a, b) + 0.05);
}"""


@contextmanager
def signed_out_screen(browser: Browser, stack: Stack, viewport: dict[str, int]) -> Iterator[Page]:
    """A fresh browser context (no cookies: nobody signed in) whose console errors fail."""
    context = browser.new_context(viewport=viewport, base_url=stack.url)  # type: ignore[arg-type]
    context.set_default_timeout(20_000)
    screen = context.new_page()
    errors: list[str] = []

    def on_console(message: ConsoleMessage) -> None:
        if message.type == "error":
            errors.append(message.text)

    screen.on("console", on_console)
    screen.on("pageerror", lambda error: errors.append(str(error)))
    try:
        yield screen
    finally:
        context.close()
    assert errors == [], errors


def issue_link(page: Page) -> str:
    card = page.get_by_test_id("patient-link")
    card.get_by_role("button", name=re.compile(r"^(Open a patient screen|New link)$")).click()
    expect(card.get_by_test_id("patient-qr")).to_be_visible()
    url = card.get_by_test_id("patient-url").get_attribute("href")
    assert url is not None and re.search(r"/patient#token=hlp_[\w-]{43}$", url), url
    return url


def check_readable(screen: Page, size: str) -> None:
    goal_px, figure_px = MIN_FONT_PX[size]
    goal = screen.get_by_test_id("patient-goal")
    value = screen.get_by_test_id("patient-time-left").locator(".patient-value")
    for element, minimum in ((goal, goal_px), (value, figure_px)):
        font = float(element.evaluate("(el) => parseFloat(getComputedStyle(el).fontSize)"))
        assert font >= minimum, (size, font)
        assert float(element.evaluate(CONTRAST_JS)) >= 7.0
    fits = screen.evaluate(
        "() => [document.documentElement.scrollWidth <= innerWidth,"
        " document.documentElement.scrollHeight <= innerHeight]"
    )
    assert fits == [True, True], (size, fits)


def test_the_patient_screen_follows_the_session_at_tablet_and_tv_sizes(
    live_page: Page,  # noqa: F811 - the fixture imported above
    stack: Stack,
    browser: Browser,
    shot: Shot,
) -> None:
    page = live_page
    session_id = plan_session(stack, duration_s=180.0)
    open_live(page, session_id)
    expect_ready(page, stack)
    url = issue_link(page)
    shot(page, "patient-01-live-page-link")

    with signed_out_screen(browser, stack, TABLET) as screen:
        screen.goto(url)
        board = screen.get_by_test_id("patient-screen")
        expect(board).to_have_attribute("data-status", "planned")
        expect(screen.get_by_test_id("patient-goal")).to_contain_text("Get ready")
        start_button(page).click()
        expect(page.get_by_test_id("session-status")).to_have_text("running")
        expect(board).to_have_attribute("data-status", "running", timeout=PUSH_MS)
        # The marker over the bands, in one of them; the goal names the green band.
        marker = screen.get_by_test_id("effort-marker")
        expect(marker).to_have_attribute("data-zone", re.compile(r"^(rest|green|strong)$"))
        expect(screen.get_by_test_id("patient-goal")).to_contain_text(
            re.compile(r"green band|get the pedal moving|gentler")
        )
        cadence = screen.get_by_test_id("patient-cadence")
        expect(cadence).to_contain_text("rpm")
        expect(screen.get_by_test_id("patient-cadence-target")).to_contain_text("target 8 rpm")
        left = screen.get_by_test_id("patient-time-left").locator(".patient-value")
        expect(left).to_have_text(re.compile(r"^[0-3]:\d\d$"))
        expect(left).not_to_have_text("3:00", timeout=PUSH_MS)
        expect(cadence.locator(".patient-value")).not_to_have_text(re.compile("^—"), timeout=30_000)
        check_readable(screen, "tablet")
        expect(screen.get_by_test_id("patient-stop")).to_be_visible()
        shot(screen, "patient-02-tablet")

        with signed_out_screen(browser, stack, TV) as tv:
            tv.goto(url)
            expect(tv.get_by_test_id("patient-screen")).to_have_attribute("data-status", "running")
            expect(tv.get_by_test_id("effort-marker")).to_be_visible()
            expect(tv.get_by_test_id("patient-time-left").locator(".patient-value")).to_have_text(
                re.compile(r"^[0-2]:\d\d$")
            )
            check_readable(tv, "tv")
            shot(tv, "patient-03-tv")

            # Revoked from the live page: both open screens close within seconds.
            page.get_by_test_id("patient-link").get_by_role(
                "button", name="Close patient screens"
            ).click()
            note = page.get_by_test_id("patient-closed-note")
            expect(note).to_contain_text("1 patient-screen link closed")
            for closed in (screen, tv):
                expect(closed.get_by_test_id("patient-closed")).to_contain_text(
                    "closed", timeout=PUSH_MS + 2000
                )
            tv.reload()
            expect(tv.get_by_test_id("patient-closed")).to_contain_text("closed by admin")

    # A new link; the patient asks to stop: a controlled stop, the session completes.
    url = issue_link(page)
    with signed_out_screen(browser, stack, TABLET) as screen:
        screen.goto(url)
        expect(screen.get_by_test_id("patient-screen")).to_have_attribute("data-status", "running")
        screen.get_by_test_id("patient-stop").click()
        screen.get_by_role("button", name="Yes, stop").click()
        expect(page.get_by_test_id("session-status")).to_have_text("completed", timeout=15_000)
        expect(screen.get_by_test_id("patient-closed")).to_contain_text(
            "Session over — well done!", timeout=PUSH_MS
        )
        shot(screen, "patient-04-stopped")
        # The session's end revoked the link: it opens nothing any more.
        screen.reload()
        expect(screen.get_by_test_id("patient-closed")).to_contain_text("closed")
    expect(page.get_by_test_id("patient-link")).to_have_count(0)

    # The session's end asks the exertion and the pain beside the feeling; the subject's page
    # charts them.
    page.get_by_role("button", name="Answer the questionnaire").click()
    page.get_by_test_id("feeling-excitement").click()
    page.get_by_test_id("scale-borg_cr10").get_by_text("moderate").click()
    page.get_by_test_id("scale-pain_nrs").locator("label").nth(2).click()
    page.get_by_role("button", name="Store the answer").click()
    expect(page).to_have_url(re.compile(rf"/sessions/{session_id}/report$"))
    # The report's mechanical output, from every stored sample of the active phase.
    expect(page.get_by_test_id("mean-power")).to_have_text(re.compile(r"^\d+\.\d\d W$"))
    expect(page.get_by_test_id("work")).to_have_text(re.compile(r"^\d+ J$"))
    with stack.client() as client:
        answer = client.get(f"/api/v1/sessions/{session_id}/questionnaire").json()
        subject_id = client.get(f"/api/v1/sessions/{session_id}").json()["subject_id"]
        progress = client.get(f"/api/v1/subjects/{subject_id}/progress").json()
    assert (answer["score"], answer["borg_cr10"], answer["pain_nrs"]) == (3, 3.0, 2)
    verdict = next(s for s in progress["sessions"] if s["session_id"] == session_id)
    page.goto(f"/subjects/{subject_id}")
    if verdict["trained"]:
        expect(page.get_by_test_id("chart-ratings")).to_be_visible()
    else:
        # Stopped within its first minute (as it usually is here), the session did not train:
        # its ratings stay in the history table; the trends leave it out and say why.
        expect(page.get_by_test_id(f"left-out-{session_id}")).to_contain_text(verdict["reason"])
    row = page.get_by_test_id("history-table").locator("tbody tr").first
    expect(row).to_contain_text("3 (excitement)")
    shot(page, "patient-05-subject-ratings")
