"""The UI's API types and field constraints match the backend's current OpenAPI schema.

The committed ``frontend/src/api/schema.d.ts`` (openapi-typescript) and ``fields.gen.ts`` (the
request models' bounds, lengths, patterns, choices and defaults, which the forms check before
submission) are regenerated here from ``create_app().openapi()`` by the UI's own generator,
``frontend/scripts/gen-api.mjs``; any difference fails, naming the file and the first lines
that differ. To update them after a backend change::

    .venv/bin/python -m tests.frontend.test_openapi_types     # or: cd frontend && npm run gen:api
"""

from __future__ import annotations

import difflib
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any, Final

import pytest
from pydantic import SecretStr

from backend.app import create_app
from backend.settings import Settings

REPO: Final = Path(__file__).resolve().parents[2]
FRONTEND: Final = REPO / "frontend"
API_DIR: Final = FRONTEND / "src" / "api"
GENERATED: Final = ("schema.d.ts", "fields.gen.ts")


def current_openapi(data_dir: Path) -> dict[str, Any]:
    """The backend's OpenAPI schema as the running app serves it."""
    settings = Settings(
        data_dir=data_dir,
        database_url=f"sqlite:///{data_dir / 'openapi.db'}",
        secret_key=SecretStr("x" * 48),
        environment="development",
    )
    app = create_app(settings, check_migrations=False, frontend_dist=None)
    try:
        return app.openapi()
    finally:
        app.state.engine.dispose()


def generate(out_dir: Path, work_dir: Path) -> None:
    """Write the generated files for the current schema into ``out_dir``."""
    if not (FRONTEND / "node_modules" / "openapi-typescript").is_dir():
        raise RuntimeError("frontend/node_modules is missing: run `npm ci` in frontend/")
    node = shutil.which("node")
    if node is None:
        raise RuntimeError("node is not on PATH (the UI's generator needs Node.js)")
    spec = work_dir / "openapi.json"
    spec.write_text(json.dumps(current_openapi(work_dir), sort_keys=True, indent=1), "utf-8")
    result = subprocess.run(
        [node, "scripts/gen-api.mjs", str(spec), str(out_dir)],
        cwd=FRONTEND,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    if result.returncode != 0:
        raise RuntimeError(f"gen-api.mjs failed: {result.stderr.strip()}")


def test_committed_api_types_match_the_backend(tmp_path: Path) -> None:
    out = tmp_path / "api"
    out.mkdir()
    try:
        generate(out, tmp_path)
    except RuntimeError as exc:
        pytest.fail(str(exc))
    for name in GENERATED:
        fresh = (out / name).read_text(encoding="utf-8").splitlines()
        committed = (API_DIR / name).read_text(encoding="utf-8").splitlines()
        if fresh != committed:
            diff = "\n".join(
                list(difflib.unified_diff(committed, fresh, f"committed {name}", "from the API",
                                          lineterm=""))[:40]
            )  # fmt: skip
            pytest.fail(
                f"frontend/src/api/{name} is out of date with the backend's OpenAPI schema; "
                f"regenerate it with `.venv/bin/python -m tests.frontend.test_openapi_types`:\n"
                f"{diff}"
            )


def test_generated_constraints_are_the_backends() -> None:
    """The forms' bounds come from the schema: spot-check one against the model itself."""
    from controller.fpvc import FPVCParams

    text = (API_DIR / "fields.gen.ts").read_text(encoding="utf-8")
    body = json.loads(text[text.index("= {") + 2 : text.rindex("} as const") + 1])
    k_n = body["FPVCParams"]["properties"]["k_n_per_s"]
    field = FPVCParams.model_fields["k_n_per_s"]
    bounds = {type(m).__name__: m for m in field.metadata}
    assert k_n["exclusiveMinimum"] == bounds["Gt"].gt
    assert k_n["maximum"] == bounds["Le"].le
    assert k_n["default"] == field.default


def main() -> int:
    """Regenerate the committed files from the current schema."""
    with tempfile.TemporaryDirectory() as work:
        generate(API_DIR, Path(work))
    for name in GENERATED:
        print(f"wrote frontend/src/api/{name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
