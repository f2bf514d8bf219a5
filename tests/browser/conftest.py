"""Browser-test fixtures: the real stack (``helrr serve`` on a temporary SQLite database and a
simulated ``helrr controller``, see :mod:`tests.browser.stack`) and Debian's Chromium driven by
Playwright (never a Playwright browser download).

- ``stack`` (session): the running backend and controller; ``stack.url``, ``stack.client()``.
- ``browser`` (session): headless Chromium at ``/usr/bin/chromium`` (skips when it is absent:
  ``./scripts/test`` installs it).
- ``page``: a fresh browser context and page (1280×900, downloads accepted). Every console
  error and uncaught exception fails the test; a test that provokes an expected one (e.g. a
  wrong password's 401) lists it with ``console.expect(pattern)``.
- ``shot(page, name)``: a full-page screenshot in ``artifacts/screenshots/<name>.png``.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from playwright.sync_api import Browser, ConsoleMessage, Page, sync_playwright

from tests.browser.stack import CHROMIUM, CHROMIUM_ARGS, REPO, Stack

SCREENSHOTS = REPO / "artifacts" / "screenshots"


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    here = Path(__file__).parent
    for item in items:
        if Path(str(item.fspath)).is_relative_to(here):
            item.add_marker(pytest.mark.browser)
            item.add_marker(pytest.mark.slow)


@pytest.fixture(scope="session")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    with Stack(root=tmp_path_factory.mktemp("stack")) as running:
        yield running


@pytest.fixture(scope="session")
def browser() -> Iterator[Browser]:
    if not Path(CHROMIUM).exists():
        pytest.skip(f"{CHROMIUM} is missing: ./scripts/test installs Debian's chromium")
    with sync_playwright() as p:
        instance = p.chromium.launch(executable_path=CHROMIUM, args=list(CHROMIUM_ARGS))
        yield instance
        instance.close()


@dataclass
class ConsoleWatch:
    """Console errors and page errors seen by one page."""

    errors: list[str] = field(default_factory=list)
    expected: list[re.Pattern[str]] = field(default_factory=list)

    def expect(self, pattern: str) -> None:
        """Allow console errors matching ``pattern`` (a regular expression) from now on."""
        self.expected.append(re.compile(pattern))

    def unexpected(self) -> list[str]:
        return [e for e in self.errors if not any(p.search(e) for p in self.expected)]


@pytest.fixture
def console() -> ConsoleWatch:
    return ConsoleWatch()


@pytest.fixture
def page(browser: Browser, stack: Stack, console: ConsoleWatch) -> Iterator[Page]:
    context = browser.new_context(
        viewport={"width": 1280, "height": 900}, accept_downloads=True, base_url=stack.url
    )
    context.set_default_timeout(20_000)
    page = context.new_page()

    def on_console(message: ConsoleMessage) -> None:
        if message.type == "error":
            console.errors.append(f"console: {message.text} at {message.location}")

    page.on("console", on_console)
    page.on("pageerror", lambda error: console.errors.append(f"page error: {error}"))
    yield page
    context.close()
    assert console.unexpected() == [], "the page logged errors"


@pytest.fixture
def shot() -> Callable[[Page, str], Path]:
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)

    def take(page: Page, name: str) -> Path:
        path = SCREENSHOTS / f"{name}.png"
        page.screenshot(path=str(path), full_page=True)
        # A full-page screenshot resizes the viewport and back: let the charts re-lay out
        # before the next click, which would otherwise land on a moving target.
        page.wait_for_timeout(400)
        return path

    return take
