"""Serving the built web UI: index.html for client routes, cached hashed assets, and nothing else
changed (the API's 404s and 405s stay as they were)."""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from backend.app import create_app
from backend.frontend_static import ASSET_CACHE, CLIENT_ROUTES
from backend.settings import Settings
from tests.backend.conftest import FakeClock

INDEX = "<!doctype html><title>ui</title><div id=app></div>"


@pytest.fixture
def dist(tmp_path: Path) -> Path:
    (tmp_path / "dist" / "assets").mkdir(parents=True)
    (tmp_path / "dist" / "index.html").write_text(INDEX, encoding="utf-8")
    (tmp_path / "dist" / "assets" / "index-abc123.js").write_text(
        "console.log(1)", encoding="utf-8"
    )
    return tmp_path / "dist"


def _client(settings: Settings, clock: FakeClock, dist_dir: Path) -> Iterator[TestClient]:
    app = create_app(settings, clock=clock, frontend_dist=dist_dir)
    with TestClient(app) as client:
        yield client
    app.state.engine.dispose()


@pytest.fixture
def ui(settings: Settings, clock: FakeClock, dist: Path) -> Iterator[TestClient]:
    yield from _client(settings, clock, dist)


@pytest.mark.parametrize(
    "path",
    ["/", "/login", "/subjects", "/subjects/12", "/subjects/12/edit", "/sessions/new",
     "/sessions/3/live", "/sessions/3/report?x=1", "/admin"],
)  # fmt: skip
def test_client_routes_answer_the_index_uncached(ui: TestClient, path: str) -> None:
    response = ui.get(path)
    assert response.status_code == 200
    assert response.text == INDEX
    assert response.headers["content-type"].startswith("text/html")
    assert response.headers["cache-control"] == "no-cache"
    assert "default-src 'self'" in response.headers["content-security-policy"]


ROUTES_TS = Path(__file__).resolve().parents[2] / "frontend" / "src" / "routes.ts"


def ui_routes() -> list[str]:
    """The patterns of the UI's router (``ROUTES`` in frontend/src/routes.ts)."""
    text = ROUTES_TS.read_text(encoding="utf-8")
    body = text[text.index("export const ROUTES = [") : text.index("] as const")]
    return re.findall(r'"(/[^"]*)"', body)


def test_the_router_list_is_what_the_app_routes() -> None:
    routes = ui_routes()
    assert "/participation" in routes and "/sessions/:id/live" in routes
    app = (ROUTES_TS.parent / "App.tsx").read_text(encoding="utf-8")
    # The shell routes through the list only: no route literal of its own.
    assert not re.search(r"match\(\s*\"/", app)
    assert not re.search(r'path === "/(?!login")[a-z]', app)


@pytest.mark.parametrize("pattern", ui_routes())
def test_every_route_of_the_ui_router_serves_the_ui_on_reload(ui: TestClient, pattern: str) -> None:
    path = re.sub(r":[a-z_]+", "7", pattern)
    for url in (path, f"{path}?from=bookmark"):
        response = ui.get(url)
        assert response.status_code == 200, url
        assert response.text == INDEX, url


def test_every_client_route_prefix_is_served(ui: TestClient) -> None:
    for name in CLIENT_ROUTES:
        assert ui.get(f"/{name}").status_code == 200


def test_hashed_assets_are_cached_for_good(ui: TestClient) -> None:
    response = ui.get("/assets/index-abc123.js")
    assert response.status_code == 200
    assert response.text == "console.log(1)"
    assert response.headers["cache-control"] == ASSET_CACHE
    missing = ui.get("/assets/nope.js")
    assert missing.status_code == 404
    assert "cache-control" not in missing.headers or missing.headers["cache-control"] != ASSET_CACHE


def test_other_paths_keep_their_answers(ui: TestClient) -> None:
    unknown = ui.get("/not-a-page")
    assert unknown.status_code == 404
    assert unknown.json() == {"detail": "Not Found"}
    api_unknown = ui.get("/api/v1/no-such-thing")
    assert api_unknown.status_code == 404
    assert api_unknown.headers["content-type"].startswith("application/json")
    # A GET on a POST-only API route is still "method not allowed", not the UI.
    assert ui.get("/api/v1/auth/login").status_code == 405
    assert ui.get("/api/v1/health").headers["content-type"].startswith("application/json")


def test_unbuilt_ui_says_how_to_build_it(
    settings: Settings, clock: FakeClock, tmp_path: Path
) -> None:
    for client in _client(settings, clock, tmp_path / "missing"):
        response = client.get("/subjects")
        assert response.status_code == 503
        assert "npm run build" in response.text
        assert client.get("/assets/index.js").status_code == 404
