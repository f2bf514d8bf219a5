"""scripts/setup: ./scripts/up installs no test-only tools, ./scripts/test's setup waits for
another apt-get's package lock (bounded) instead of failing, and the output stays short.

The script runs in a sandbox whose .venv/bin/python, npm and apt-get are stand-ins that log
their arguments, so nothing is installed and no network is used."""

from __future__ import annotations

import os
import shutil
import stat
import subprocess
import sys
import textwrap
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "scripts"))

import wait_for_package_lock  # noqa: E402 - a script, not a package

# A lock holder that dies with its parent (PR_SET_PDEATHSIG) and in any case after 30 s.
HOLDER = textwrap.dedent(
    """
    import ctypes, fcntl, os, signal, sys, time
    ctypes.CDLL(None).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT)
    fcntl.lockf(fd, fcntl.LOCK_EX)
    print("held", flush=True)
    time.sleep(min(float(sys.argv[2]), 30.0))
    """
)


@pytest.fixture
def hold_lock(tmp_path: Path) -> Iterator[object]:
    started: list[subprocess.Popen[str]] = []

    def hold(seconds: float) -> Path:
        path = tmp_path / "lock-frontend"
        process = subprocess.Popen(
            [sys.executable, "-c", HOLDER, str(path), str(seconds)],
            stdout=subprocess.PIPE,
            text=True,
        )
        started.append(process)
        assert process.stdout is not None and process.stdout.readline() == "held\n"
        return path

    yield hold
    for process in started:
        process.kill()
        process.wait(timeout=10)
        if process.stdout is not None:
            process.stdout.close()


def test_the_lock_wait_returns_once_the_other_apt_get_finished(
    hold_lock: object, capsys: pytest.CaptureFixture[str]
) -> None:
    path = hold_lock(1.0)  # type: ignore[operator]
    assert wait_for_package_lock.held_lock([str(path)]) == str(path)
    assert wait_for_package_lock.wait_for_locks([str(path)], timeout_s=20.0, poll_s=0.1)
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("setup: waiting for another apt-get or dpkg")
    assert wait_for_package_lock.held_lock([str(path)]) is None


def test_the_lock_wait_is_bounded(hold_lock: object, capsys: pytest.CaptureFixture[str]) -> None:
    path = hold_lock(30.0)  # type: ignore[operator]
    assert not wait_for_package_lock.wait_for_locks([str(path)], timeout_s=0.3, poll_s=0.1)
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 2 and "is still held" in lines[1]
    assert wait_for_package_lock.main(["--timeout", "0", "--lock", str(path)]) == 1


def test_absent_or_free_locks_do_not_wait(tmp_path: Path) -> None:
    free = tmp_path / "free"
    free.write_text("")
    assert wait_for_package_lock.held_lock([str(tmp_path / "absent"), str(free)]) is None


# --- the script itself, in a sandbox ---------------------------------------------------------


def _stand_in(path: Path, body: str) -> None:
    path.write_text("#!/usr/bin/env bash\n" + body)
    path.chmod(path.stat().st_mode | stat.S_IXUSR)


@pytest.fixture
def sandbox(tmp_path: Path) -> Path:
    (tmp_path / "scripts").mkdir()
    shutil.copy(ROOT / "scripts" / "setup", tmp_path / "scripts" / "setup")
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    (tmp_path / "frontend" / "node_modules").mkdir(parents=True)
    shutil.copy(ROOT / "frontend" / "package-lock.json", tmp_path / "frontend")
    (tmp_path / ".venv" / "bin").mkdir(parents=True)
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    log = 'echo "$(basename "$0") $*" >> "$SANDBOX_LOG"\n'
    # pip's stand-in prints what this machine's pip config makes pip print, and one real warning.
    _stand_in(
        tmp_path / ".venv" / "bin" / "python",
        log + 'if [ "$2" = pip ]; then\n'
        "  echo \"WARNING: Location 'file:///opt/pypi-more/simple' is ignored: it is neither a "
        'file nor a directory." >&2\n'
        '  echo "WARNING: a real warning" >&2\nfi\n',
    )
    _stand_in(bin_dir / "npm", log)
    _stand_in(bin_dir / "apt-get", log)
    return tmp_path


def _run(sandbox: Path, *args: str) -> tuple[subprocess.CompletedProcess[str], list[str]]:
    log = sandbox / "calls.log"
    log.write_text("")
    env = {
        **os.environ,
        "PATH": f"{sandbox / 'bin'}:{os.environ['PATH']}",
        "SANDBOX_LOG": str(log),
        "HELRR_CHROMIUM": str(sandbox / "no-chromium"),
        "PYTHON": sys.executable,
    }
    result = subprocess.run(
        ["bash", str(sandbox / "scripts" / "setup"), *args],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    return result, log.read_text().splitlines()


def test_setup_for_up_installs_no_test_tools_and_says_little(sandbox: Path) -> None:
    result, calls = _run(sandbox)
    assert result.returncode == 0, result.stderr
    assert not [call for call in calls if call.startswith("apt-get")]
    pip_installs = [call for call in calls if " pip " in f" {call} " and "install" in call]
    assert any(call.endswith("install -e .") for call in pip_installs), calls
    assert not any("[dev]" in call for call in calls)
    assert "chromium" not in result.stdout + result.stderr
    assert len(result.stdout.splitlines()) <= 3, result.stdout
    # The machine's pip-config noise is gone; a real warning still shows.
    assert "is ignored" not in result.stderr
    assert "WARNING: a real warning" in result.stderr
    # A second run has nothing to do and prints nothing (the compiled core's own stamp check
    # runs every time and builds nothing when its sources did not change).
    again, calls = _run(sandbox)
    assert again.returncode == 0 and again.stdout == "" and _installs(calls) == []


def test_setup_for_the_tests_adds_the_dev_extras_and_chromium_after_the_lock(
    sandbox: Path,
) -> None:
    _run(sandbox)
    result, calls = _run(sandbox, "--test")
    assert result.returncode == 0, result.stderr
    assert any(call.endswith("install -e .[dev]") for call in calls), calls
    if os.getuid() != 0:
        assert "browser tests will be skipped" in result.stderr
        return
    waits = [i for i, call in enumerate(calls) if "wait_for_package_lock.py" in call]
    installs = [
        i for i, call in enumerate(calls) if call.startswith("apt-get") and "chromium" in call
    ]
    assert waits and installs and waits[0] < installs[0], calls
    assert all("DPkg::Lock::Timeout=300" in calls[i] for i in installs)
    assert len(result.stdout.splitlines()) <= 3, result.stdout
    # Installed for the tests, the packages also serve ./scripts/up: no reinstall.
    _, calls = _run(sandbox)
    assert _installs(calls) == []


def _installs(calls: list[str]) -> list[str]:
    return [call for call in calls if "scripts/build_core.py" not in call]


def test_setup_refuses_an_unknown_option(sandbox: Path) -> None:
    result, _ = _run(sandbox, "--everything")
    assert result.returncode == 2 and "usage" in result.stderr
