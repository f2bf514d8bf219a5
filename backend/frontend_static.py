"""Serving the built web UI (``frontend/dist``): ``/assets/…`` and ``index.html`` for client routes.

The UI routes in the browser with real paths (``/subjects/3``, ``/sessions/7/live``), so a
reload or a bookmark asks the server for such a path: each GET whose first segment is one of
:data:`CLIENT_ROUTES` answers ``index.html`` (never cached, so a new build is picked up at
once). Hashed assets are cached for a year. Everything else keeps its own answer: the API,
the robots' 3-D views and the docs live under other prefixes, and an unknown path is a JSON
404 like any other.

When the UI has not been built, a client route answers 503 with the command that builds it.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Final

from fastapi import FastAPI
from fastapi.responses import FileResponse, HTMLResponse, Response
from starlette.staticfiles import StaticFiles
from starlette.types import Scope

logger = logging.getLogger(__name__)

DEFAULT_DIST_DIR: Final = Path(__file__).resolve().parent.parent / "frontend" / "dist"
"""Where ``npm run build`` in ``frontend/`` puts the UI."""

CLIENT_ROUTES: Final = frozenset(
    {"", "login", "subjects", "sessions", "participation", "admin", "audit", "account", "patient"}
)
"""First path segments the UI routes itself (``ROUTES`` in frontend/src/routes.ts; a test checks
that every route there is served)."""

ASSET_CACHE: Final = "public, max-age=31536000, immutable"
CONTENT_SECURITY_POLICY: Final = (
    "default-src 'self'; script-src 'self'; style-src 'self' 'unsafe-inline'; "
    "img-src 'self' data: blob:; connect-src 'self' ws: wss:; frame-src 'self'; "
    "object-src 'none'; base-uri 'self'; form-action 'self'; frame-ancestors 'self'"
)

_NOT_BUILT: Final = """<!doctype html><html lang="en"><meta charset="utf-8">
<title>HE-LRR Studio</title><h1>The web UI is not built</h1>
<p>Run <code>npm ci &amp;&amp; npm run build</code> in <code>frontend/</code> (or start with
<code>helrr up</code>, which builds it), then reload this page.</p></html>"""


class _HashedAssets(StaticFiles):
    """Static files whose names carry a content hash: cached for good."""

    async def check_config(self) -> None:
        # Not built yet: answer 404 per request instead of failing (the build may come later).
        if self.directory is not None and Path(self.directory).is_dir():
            await super().check_config()

    async def get_response(self, path: str, scope: Scope) -> Response:
        response = await super().get_response(path, scope)
        if response.status_code == 200:
            response.headers["cache-control"] = ASSET_CACHE
        return response


def mount_frontend(app: FastAPI, dist_dir: Path = DEFAULT_DIST_DIR) -> None:
    """Serve the UI built into ``dist_dir`` from ``app``.

    Inputs: the application and the build directory (holding ``index.html`` and ``assets/``).
    The directory may not exist yet: requests are answered from what is there at request time.
    """
    index = dist_dir / "index.html"
    app.mount("/assets", _HashedAssets(directory=dist_dir / "assets", check_dir=False), "assets")

    def client_route() -> Response:
        if not index.is_file():
            logger.warning("the web UI is not built: %s is missing", index)
            return HTMLResponse(_NOT_BUILT, status_code=503, headers={"cache-control": "no-store"})
        return FileResponse(
            index,
            media_type="text/html",
            headers={
                "cache-control": "no-cache",
                "content-security-policy": CONTENT_SECURITY_POLICY,
            },
        )

    # Only the UI's own prefixes: a catch-all would turn the API's 405s into 404s.
    for name in sorted(CLIENT_ROUTES):
        paths = ["/"] if name == "" else [f"/{name}", f"/{name}/{{rest:path}}"]
        for path in paths:
            app.add_api_route(path, client_route, methods=["GET"], include_in_schema=False)
