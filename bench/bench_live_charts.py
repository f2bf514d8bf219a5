"""Frames per second of the live session page while a simulated session streams at full rate.

Starts the real stack (``helrr serve`` on a temporary SQLite database, a simulated
``helrr controller`` with its 3-D view; see ``tests/browser/stack.py``), plans and starts a
MOTomed session through the API, opens its live page in headless Chromium (Debian's, through
Playwright) and counts ``requestAnimationFrame`` callbacks in the page for ``--seconds``, while
the page draws the three live charts: first as the page opens (3-D view closed), then with the
robot's 3-D view shown in the page. Prints, for each, the mean frame rate, the worst one-second
window, the longest frame, and the samples the charts received per second (the live stream's
rate: at most 60 Hz, 55.6 Hz at T = 2 ms).

    .venv/bin/python bench/bench_live_charts.py [--seconds 20] [--period-ms 2] [--no-view]
"""

from __future__ import annotations

import argparse
import itertools
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


import httpx
from playwright.sync_api import Page, sync_playwright

from tests.browser.stack import (
    ADMIN_PASSWORD,
    ADMIN_USER,
    CHROMIUM,
    CHROMIUM_ARGS,
    MISSED_DEADLINES,
    Stack,
)

COUNTER_JS = """() => {
  window.__bench = { frames: [], samples: [] };
  const charts = document.querySelector('[data-testid=live-charts]');
  const tick = (t) => {
    window.__bench.frames.push(t);
    window.__bench.samples.push(Number(charts.dataset.samples));
    if (!window.__bench.stop) requestAnimationFrame(tick);
  };
  requestAnimationFrame(tick);
}"""


Measured = tuple[float, int, float, int, float]


def measure(page: Page, seconds: float) -> Measured:
    """Count animation frames in the page for ``seconds``: mean fps, worst 1-s window (frames),
    longest frame (ms), frames over 33 ms, chart samples received per second."""
    page.evaluate(COUNTER_JS)
    time.sleep(seconds)
    data = page.evaluate("() => { window.__bench.stop = true; return window.__bench; }")
    frames: list[float] = data["frames"]
    samples: list[int] = data["samples"]
    span_s = (frames[-1] - frames[0]) / 1000
    gaps_ms = [b - a for a, b in itertools.pairwise(frames)]
    windows = []
    t0 = frames[0]
    while t0 + 1000 <= frames[-1]:
        windows.append(sum(1 for t in frames if t0 <= t < t0 + 1000))
        t0 += 1000
    return (
        (len(frames) - 1) / span_s,
        min(windows) if windows else 0,
        max(gaps_ms),
        sum(1 for g in gaps_ms if g > 33.4),
        (samples[-1] - samples[0]) / span_s,
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="measuring time (20 s)")
    parser.add_argument("--period-ms", type=float, default=2.0, choices=[2.0, 5.0, 10.0])
    parser.add_argument("--no-view", action="store_true", help="skip the phase with the 3-D view")
    args = parser.parse_args()

    root = Path(tempfile.mkdtemp(prefix="bench-live-"))
    with Stack(root=root) as stack:
        if not stack.controller_available:
            print("this checkout has no `helrr controller`: nothing to measure", file=sys.stderr)
            return 1
        with stack.client() as client:
            measured = run(stack, client, args)
    report(args, measured)
    return 0


def run(stack: Stack, client: httpx.Client, args: argparse.Namespace) -> list[tuple[str, Measured]]:
    """Plan and start a session, measure its live page, stop the session."""
    subject = client.post("/api/v1/subjects", json={"code": f"BENCH{os.getpid()}"}).json()
    session = client.post(
        "/api/v1/sessions",
        json={
            "subject_id": subject["id"],
            "robot_id": stack.robot_id,
            "mode": "motomed",
            "trajectory": {"kind": "circle"},
            "duration_s": 2 * args.seconds + 30,
            "period_s": args.period_ms / 1000,
            "synthetic": True,
            "safety": {"max_missed_deadlines": MISSED_DEADLINES},
        },
    ).json()
    results: list[tuple[str, Measured]] = []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=list(CHROMIUM_ARGS))
        page = browser.new_page(viewport={"width": 1280, "height": 900}, base_url=stack.url)
        page.goto("/login")
        page.get_by_label("Username").fill(ADMIN_USER)
        page.get_by_label("Password").fill(ADMIN_PASSWORD)
        page.get_by_role("button", name="Sign in").click()
        page.get_by_role("heading", name="Subjects").wait_for()
        page.evaluate("() => localStorage.setItem('helrr.pref.view3d', 'hidden')")
        page.goto(f"/sessions/{session['id']}/live")
        page.get_by_test_id("session-status").wait_for()
        client.post(f"/api/v1/sessions/{session['id']}/start").raise_for_status()
        page.wait_for_function(
            "() => Number(document.querySelector('[data-testid=live-charts]')"
            ".dataset.samples) > 50",
            timeout=30_000,
        )
        results.append(("3-D view closed", measure(page, args.seconds)))
        if not args.no_view:
            page.get_by_test_id("toggle-view3d").click()
            page.get_by_test_id("view3d").wait_for()
            time.sleep(3)  # the view loads its scene
            results.append(("3-D view shown", measure(page, args.seconds)))
        browser.close()
    client.post(f"/api/v1/sessions/{session['id']}/stop")
    return results


def report(args: argparse.Namespace, results: list[tuple[str, Measured]]) -> None:
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, load average "
        f"{os.getloadavg()[0]:.1f}; Chromium headless, software WebGL (SwiftShader), 1280x900"
    )
    print(f"session: MOTomed on the simulated robot, T = {args.period_ms:g} ms")
    for label, (fps, worst, longest_ms, slow, rate) in results:
        print(
            f"{label}: mean {fps:.1f} fps, worst 1-s window {worst} fps, longest frame "
            f"{longest_ms:.0f} ms, frames over 33 ms {slow}; live samples drawn {rate:.1f}/s"
        )


if __name__ == "__main__":
    sys.exit(main())
