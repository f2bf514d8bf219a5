"""scripts/build_core.py: up to date means nothing to do; a failed build leaves no partial build
behind and says so in one line (the build itself is exercised by ./scripts/setup)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import pytest

from controller import core

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "build_core.py"


def load_script(monkeypatch: pytest.MonkeyPatch) -> ModuleType:
    # The script sets HELRR_PURE_CORE for its own process: undone after the test.
    monkeypatch.setenv(core.PURE_ENV, "1")
    spec = importlib.util.spec_from_file_location("build_core_under_test", SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture
def fake_build(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> list[Path]:
    """Point the build's files at a scratch directory (the real build stays untouched)."""
    files = [tmp_path / "kinematics.cpython-311-x86_64-linux-gnu.so"]
    monkeypatch.setattr(core, "STAMP_PATH", tmp_path / "core-build.json")
    monkeypatch.setattr(core, "extension_paths", lambda: [f for f in files if f.exists()])
    return files


def test_a_failed_build_removes_the_partial_one_and_says_so_in_one_line(
    fake_build: list[Path], monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    script = load_script(monkeypatch)

    def failing_build() -> tuple[bool, str]:
        fake_build[0].write_bytes(b"half a module")  # what a broken compile leaves
        core.write_stamp()
        return False, "error: command 'gcc' failed"

    monkeypatch.setattr(script, "build", failing_build)
    monkeypatch.setattr(sys, "argv", ["build_core.py"])
    assert script.main() == 1
    out = capsys.readouterr().out.strip()
    assert "\n" not in out
    assert out.startswith("build_core: compiled core not built (error: command 'gcc' failed)")
    assert "pure-Python core is used" in out
    assert not fake_build[0].exists() and not core.STAMP_PATH.exists()
    assert core.build_state() == "none"


def test_an_up_to_date_build_is_left_alone(
    fake_build: list[Path], monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    script = load_script(monkeypatch)
    fake_build[0].write_bytes(b"a module")
    core.write_stamp()

    def forbidden() -> tuple[bool, str]:
        raise AssertionError("an up-to-date build must not be rebuilt")

    monkeypatch.setattr(script, "build", forbidden)
    monkeypatch.setattr(sys, "argv", ["build_core.py"])
    assert script.main() == 0
    assert capsys.readouterr().out == ""
    assert fake_build[0].exists()
