"""The README and every page in docs/ link only to files that exist (relative links)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("**/*.md"))]
# [text](target) and ![alt](target); the target ends at whitespace or ")".
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)")


def relative_links(page: Path) -> list[str]:
    targets = LINK.findall(page.read_text(encoding="utf-8"))
    return [t for t in targets if not re.match(r"^[a-z][a-z0-9+.-]*:|^#", t)]


@pytest.mark.parametrize("page", PAGES, ids=[str(p.relative_to(ROOT)) for p in PAGES])
def test_every_relative_link_resolves(page: Path) -> None:
    missing = [
        target
        for target in relative_links(page)
        if not (page.parent / target.split("#", 1)[0]).exists()
    ]
    assert missing == [], f"{page.relative_to(ROOT)} links to missing files: {missing}"


def test_readme_links_every_docs_page() -> None:
    readme_targets = set(relative_links(ROOT / "README.md"))
    pages = {f"docs/{p.name}" for p in (ROOT / "docs").glob("*.md")}
    # Pages reached from another docs page (register-map.md from hardware.md) need no README link.
    linked_from_docs = {
        f"docs/{t}" for p in (ROOT / "docs").glob("*.md") for t in relative_links(p)
    }
    assert pages - readme_targets - linked_from_docs == set()


def test_the_readme_stays_a_front_door() -> None:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    assert "./scripts/up" in text and "./scripts/test" in text
    assert len(text.splitlines()) <= 150
