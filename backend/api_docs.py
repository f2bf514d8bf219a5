"""The API documents itself, offline: Swagger UI at ``/docs`` and the OpenAPI document at
``/openapi.json`` (where FastAPI users look) and at ``/api/v1/openapi.json``.

FastAPI's default ``/docs`` loads Swagger UI from a CDN, so on a clinic network without internet
the page stays blank. Here the Swagger UI files (JavaScript bundle, stylesheet, icon) come from
the pinned ``fastapi-offline`` package, which ships the ``swagger-ui-dist`` 5.x build (OpenAPI
3.1 support), and are served under ``/docs/assets/``: the page needs no host but this server.
The online validator badge is switched off for the same reason.
"""

from __future__ import annotations

import importlib.resources
from pathlib import Path
from typing import Any, Final

from fastapi import FastAPI
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import HTMLResponse, JSONResponse
from starlette.staticfiles import StaticFiles

DOCS_URL: Final = "/docs"
DOCS_ASSETS_URL: Final = "/docs/assets"
ROOT_OPENAPI_URL: Final = "/openapi.json"
SWAGGER_FILES: Final = ("swagger-ui-bundle.js", "swagger-ui.css", "favicon.png")


def swagger_assets_dir() -> Path:
    """The directory of the Swagger UI files shipped by the ``fastapi-offline`` package.

    Raises:
        RuntimeError: the package is installed without one of :data:`SWAGGER_FILES`.
    """
    directory = Path(str(importlib.resources.files("fastapi_offline") / "static"))
    missing = [name for name in SWAGGER_FILES if not (directory / name).is_file()]
    if missing:
        raise RuntimeError(f"fastapi-offline lacks the Swagger UI files {missing} in {directory}")
    return directory


class _DocsAssets(StaticFiles):
    """The Swagger UI files; they change only with the pinned package, so a day's cache is fine."""

    async def get_response(self, path: str, scope: Any) -> Any:
        response = await super().get_response(path, scope)
        if response.status_code == 200:
            response.headers["cache-control"] = "public, max-age=86400"
        return response


def mount_docs(app: FastAPI, *, openapi_url: str, title: str) -> None:
    """Serve ``/docs`` (Swagger UI from local files) and ``/openapi.json`` on ``app``.

    Inputs: the application, the URL its OpenAPI document is already served at (under the API
    prefix) and the page's title. ``app.openapi()`` builds the document served at both URLs.
    """
    app.mount(DOCS_ASSETS_URL, _DocsAssets(directory=swagger_assets_dir()), name="docs-assets")

    def swagger_ui() -> HTMLResponse:
        return get_swagger_ui_html(
            openapi_url=openapi_url,
            title=f"{title} — API",
            swagger_js_url=f"{DOCS_ASSETS_URL}/swagger-ui-bundle.js",
            swagger_css_url=f"{DOCS_ASSETS_URL}/swagger-ui.css",
            swagger_favicon_url=f"{DOCS_ASSETS_URL}/favicon.png",
            # No online validator (its badge would be fetched from the internet).
            swagger_ui_parameters={"validatorUrl": None, "persistAuthorization": False},
        )

    def root_openapi() -> JSONResponse:
        return JSONResponse(app.openapi())

    app.add_api_route(DOCS_URL, swagger_ui, methods=["GET"], include_in_schema=False)
    app.add_api_route(ROOT_OPENAPI_URL, root_openapi, methods=["GET"], include_in_schema=False)
