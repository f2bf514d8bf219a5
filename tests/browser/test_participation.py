"""The participation pages in a real browser against the real stack: a small simulated cohort
(``helrr simulate cohort``: completed sessions with questionnaires, stored in the stack's
database), the subject's model page (train now, progress, the metrics table with the chosen
model marked, predicted against actual), the pooled model page, and the suggestion in session
setup — shown with the backend's own figures, and applied to the form only on a click.

Screenshots go to ``artifacts/screenshots/`` (gitignored).
"""

from __future__ import annotations

import json
import re
import subprocess
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from playwright.sync_api import Page, expect

from controller.fpvc import DEFAULT_PARAMS
from tests.browser.stack import REPO, Stack, helrr_command
from tests.browser.test_ui import sign_in, unique

Shot = Callable[[Page, str], Path]

MODELS_EVALUATED = 7
"""PSO-BP and every baseline (participation.evaluate.default_models)."""
TRAIN_TIMEOUT_MS = 120_000


@pytest.fixture(scope="module")
def cohort_subject(stack: Stack) -> dict[str, Any]:
    """One virtual patient with 12 short completed, answered sessions (≈10 s to simulate)."""
    prefix = unique("PT")
    result = subprocess.run(
        [*helrr_command(), "simulate", "cohort", "--subjects", "1", "--tasks", "12",
         "--task-seconds", "10", "--prefix", prefix, "--json"],
        cwd=REPO, env=stack.env(), capture_output=True, text=True, timeout=300, check=False,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["statuses"] == {"completed": 12}
    subject: dict[str, Any] = report["subjects"][0]
    return subject


def _share(value: float) -> str:
    return f"{round(value * 100)} %"


def test_model_page_trains_and_shows_metrics_and_fig11(
    page: Page, stack: Stack, shot: Shot, cohort_subject: dict[str, Any]
) -> None:
    subject_id = cohort_subject["id"]
    sign_in(page)
    page.goto(f"/subjects/{subject_id}")
    page.get_by_role("link", name="Participation model", exact=True).click()
    heading = f"Participation model · {cohort_subject['code']}"
    expect(page.get_by_role("heading", name=heading)).to_be_visible()
    expect(page.get_by_test_id("model-none")).to_be_visible()

    page.get_by_role("button", name="Train now").click()
    table = page.get_by_test_id("metrics-table")
    expect(table).to_be_visible(timeout=TRAIN_TIMEOUT_MS)
    expect(page.get_by_test_id("model-state")).to_have_text("ready")
    expect(page.get_by_test_id("model-version")).to_have_text("v1")

    with stack.client() as client:
        view = client.get(f"/api/v1/subjects/{subject_id}/participation").json()
    model = view["model"]
    chosen = model["chosen_model"]
    assert model["status"] == "ready" and chosen
    expect(page.get_by_test_id("chosen-model")).to_have_text(chosen)

    rows = table.locator("tbody tr")
    expect(rows).to_have_count(MODELS_EVALUATED)
    marked = table.locator("tbody tr.chosen")
    expect(marked).to_have_count(1)
    expect(marked).to_have_attribute("data-model", chosen)
    expect(marked.locator("th")).to_contain_text("chosen")
    # The chosen row shows the backend's own cross-validated figures with their intervals.
    api_row = next(r for r in model["evaluation"]["rows"] if r["model"] == chosen)
    cells = marked.locator("td")
    expect(cells.nth(0)).to_have_text(str(api_row["n_sessions"]))
    mae = api_row["mae"]
    expect(cells.nth(5)).to_have_text(f"{mae['value']:.2f} [{mae['low']:.2f}–{mae['high']:.2f}]")
    expect(cells.nth(2)).to_contain_text(_share(api_row["within_05"]["value"]))

    expect(page.get_by_test_id("fig11-chart").locator("canvas")).to_be_visible()
    assert len(view["predictions"]) == 12
    answered = sum(p["actual_score"] is not None for p in view["predictions"])
    caption = f"12 completed sessions in order ({answered} answered)"
    expect(page.get_by_text(caption)).to_be_visible()
    page.get_by_text("Every session's prediction").click()
    first = view["predictions"][0]
    predictions = page.get_by_test_id("predictions-table")
    expect(predictions.locator("tbody tr")).to_have_count(12)
    expect(predictions.locator("tbody tr").first).to_contain_text(f"{first['predicted_score']:.2f}")
    shot(page, "participation-subject")

    page.get_by_role("link", name="Models", exact=True).click()
    expect(page.get_by_role("heading", name="Pooled participation model")).to_be_visible()
    expect(page.get_by_role("button", name="Train now")).to_be_enabled()
    shot(page, "participation-pooled")


def test_setup_shows_the_suggestion_and_applies_it_only_on_click(
    page: Page, stack: Stack, shot: Shot, cohort_subject: dict[str, Any]
) -> None:
    subject_id = cohort_subject["id"]
    with stack.client() as client:
        view = client.get(f"/api/v1/subjects/{subject_id}/participation").json()
        if view["model"] is None:
            client.post(f"/api/v1/subjects/{subject_id}/participation").raise_for_status()
        sign_in(page)
        page.goto(f"/subjects/{subject_id}/participation")
        expect(page.get_by_test_id("model-state")).to_have_text("ready", timeout=TRAIN_TIMEOUT_MS)
        rec = client.get(
            f"/api/v1/subjects/{subject_id}/recommendation", params={"mode": "motomed"}
        ).json()
    assert rec["suggestion"] is True

    page.goto(f"/sessions/new?subject={subject_id}")
    panel = page.get_by_test_id("recommendation")
    expect(panel).to_contain_text("Suggestion")
    expect(page.get_by_test_id("suggestion-score")).to_have_text(
        f"{rec['predicted_score']:.2f} ± {rec['score_sd']:.2f}"
    )
    suggested = {name: rec["params"][name] for name in ("f_i_n", "k_l_mm_per_n_s", "v_lm_mm_s")}
    table = page.get_by_test_id("suggestion-table")
    for value in suggested.values():
        expect(table).to_contain_text(str(value).removesuffix(".0"))
    # Nothing is applied until the therapist asks: the form still holds the defaults.
    defaults = DEFAULT_PARAMS.model_dump()
    for name in suggested:
        value = page.locator(f'input[name="params.{name}"]').input_value()
        assert float(value) == defaults[name], name
    shot(page, "setup-suggestion")

    if all(suggested[name] == defaults[name] for name in suggested):
        pytest.skip("the suggestion is the defaults: nothing to apply")  # seed-dependent
    panel.get_by_role("button", name=re.compile("Apply the suggested values")).click()
    for name, value in suggested.items():
        assert float(page.locator(f'input[name="params.{name}"]').input_value()) == value, name
    expect(panel.get_by_role("button", name="Suggested values are in the form")).to_be_disabled()
