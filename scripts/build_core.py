"""Compile the control loop's pure core with mypyc, in place (run by ./scripts/setup).

    .venv/bin/python scripts/build_core.py [--force] [--remove]

Idempotent: nothing is done while the build beside the sources was made from them (the SHA-256
stamp in controller/core-build.json); after a source changed, it is rebuilt. A failed build
never leaves a partial one behind: the pure-Python core is then used, this prints one line
saying so (the compiler's output goes to build/core-build.log) and exits with status 1.
``--remove`` deletes the build (the sources are used from then on).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
# This process only reads the sources: the build it replaces must not be loaded here.
os.environ["HELRR_PURE_CORE"] = "1"

from controller import core  # noqa: E402 - the checkout's own package, not an installed one

LOG = ROOT / "build" / "core-build.log"


def remove_build() -> None:
    for path in core.extension_paths():
        path.unlink()
    core.STAMP_PATH.unlink(missing_ok=True)


def _last_error(text: str) -> str:
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    errors = [line for line in lines if "error" in line.lower()]
    return (errors or lines or ["no output"])[0][:160]


def build() -> tuple[bool, str]:
    LOG.parent.mkdir(exist_ok=True)
    env = {**os.environ, "HELRR_COMPILE_CORE": "1", "PYTHONDONTWRITEBYTECODE": "1"}
    with tempfile.TemporaryDirectory(prefix="helrr-core-") as tmp:
        env["HELRR_CORE_BUILD_DIR"] = str(Path(tmp) / "c")
        command = [sys.executable, "setup.py", "--quiet", "build_ext", "--inplace",
                   "--build-temp", str(Path(tmp) / "o")]  # fmt: skip
        try:
            result = subprocess.run(
                command, cwd=ROOT, env=env, capture_output=True, text=True, check=False
            )
        except OSError as exc:
            return False, f"cannot run the build: {exc}"
    LOG.write_text(result.stdout + result.stderr)
    if result.returncode != 0:
        return False, _last_error(result.stderr or result.stdout)
    # The build must load and be the one in use (not shadowed, not stale) in a fresh process.
    check = subprocess.run(
        [sys.executable, "-c", "import sys; from controller import core; "
         "sys.exit(0 if all(core.compiled_modules().values()) else 1)"],
        cwd=ROOT, env={k: v for k, v in os.environ.items() if k != core.PURE_ENV},
        capture_output=True, text=True, check=False,
    )  # fmt: skip
    if check.returncode != 0:
        return False, "the built modules do not load: " + _last_error(check.stderr or "not used")
    return True, ""


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--force", action="store_true", help="rebuild even when up to date")
    parser.add_argument("--remove", action="store_true", help="delete the compiled build")
    args = parser.parse_args()
    if args.remove:
        remove_build()
        print("build_core: compiled core removed; the pure-Python core is used")
        return 0
    if not args.force and core.build_state() == "current":
        return 0
    remove_build()
    ok, reason = build()
    if not ok:
        remove_build()
        print(f"build_core: compiled core not built ({reason}); the pure-Python core is used "
              f"(log: {LOG.relative_to(ROOT)})")  # fmt: skip
        return 1
    print(f"build_core: compiled core built with mypyc ({len(core.CORE_MODULES)} modules)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
