"""Schemathesis against a live ``helrr serve``, as a client on the network sees it.

The ``st`` CLI runs every operation of ``/openapi.json`` with ``--checks all`` (server errors,
schema conformance of responses, positive data accepted, negative data rejected, ``Allow`` on
405, ignored auth, use after free, …), at least 50 cases per operation, and its stateful phase
follows the document's OpenAPI links (create → read → update → delete). It authenticates as an
admin with a personal token made through the API itself (sign in, ``POST /auth/tokens``).
Nothing deactivates that admin: the server refuses an admin's disabling their own account,
and ``schemathesis_hooks`` keeps the run from revoking its own token.

Every check runs, ``positive_data_acceptance`` and ``negative_data_rejection`` included: the
document states the input rules the server enforces (text patterns, change models, strict
query flags and times, enums, bounds), so what the schema admits is accepted and what it
refuses is refused. The rules that depend on the date are kept inside today by the hooks
(``schemathesis_hooks``). ``schemathesis-baseline.json`` beside this file lists failures
already known, each with its owner and why (two today): a known failure does not fail the run, any
other does. Regenerate it with ``HELRR_FUZZ_BASELINE_UPDATE=1`` (and say why in the entry's
``why``).
"""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Final

import httpx
import pytest

from tests.e2e.processes import free_port, wait_for

pytestmark = pytest.mark.slow

REPO: Final = Path(__file__).resolve().parents[2]
BIN: Final = Path(sys.executable).parent
BASELINE: Final = Path(__file__).with_name("schemathesis-baseline.json")
ADMIN: Final = "fuzz-admin"
PASSWORD: Final = "fuzz admin passphrase 1"
MAX_EXAMPLES: Final = 50
_PR_SET_PDEATHSIG: Final = 1


def _die_with_parent() -> None:
    # A killed pytest must not leave the server running.
    ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


def _stop_group(process: subprocess.Popen[bytes]) -> None:
    if process.poll() is not None:
        return
    os.killpg(process.pid, signal.SIGTERM)
    try:
        process.wait(15)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)
        process.wait()


@pytest.fixture
def live_server(tmp_path: Path) -> Iterator[tuple[str, dict[str, str]]]:
    data = tmp_path / "data"
    env = {k: v for k, v in os.environ.items() if not k.startswith(("HELRR_", "DATABASE_URL"))}
    env.update(
        HELRR_DATA_DIR=str(data),
        DATABASE_URL=f"sqlite:///{data / 'helrr.db'}",
        HELRR_ENVIRONMENT="development",
        HELRR_ARGON2_TIME_COST="1",
        HELRR_ARGON2_MEMORY_KIB="8",
        HELRR_ARGON2_PARALLELISM="1",
    )
    helrr = str(BIN / "helrr")
    subprocess.run([helrr, "db", "upgrade"], env=env, check=True, capture_output=True)
    subprocess.run(
        [helrr, "user", "create", "--username", ADMIN, "--role", "admin", "--password-stdin"],
        env=env, input=PASSWORD + "\n", text=True, check=True, capture_output=True,
    )  # fmt: skip
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    log = (tmp_path / "serve.log").open("wb")
    process = subprocess.Popen(
        [helrr, "serve", "--port", str(port)], env=env, stdout=log, stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL, start_new_session=True,
        preexec_fn=_die_with_parent,  # noqa: PLW1509 - prctl only, before exec; no locks taken
    )  # fmt: skip
    log.close()
    try:
        wait_for(
            lambda: httpx.get(f"{url}/api/v1/health", timeout=2).status_code == 200,
            90.0,
            "helrr serve answers /health",
        )
        yield url, env
    finally:
        _stop_group(process)


def _admin_token(url: str) -> tuple[str, int]:
    with httpx.Client(base_url=url, timeout=20) as client:
        client.post(
            "/api/v1/auth/login", json={"username": ADMIN, "password": PASSWORD}
        ).raise_for_status()
        response = client.post(
            "/api/v1/auth/tokens",
            json={"name": "schemathesis", "expires_in_days": 1},
            headers={"X-CSRF-Token": client.cookies["helrr_csrf"]},
        )
        response.raise_for_status()
        body = response.json()
        return str(body["token"]), int(body["id"])


def test_schemathesis_finds_nothing_new_against_a_live_server(
    live_server: tuple[str, dict[str, str]], tmp_path: Path
) -> None:
    url, env = live_server
    token, token_id = _admin_token(url)
    command = [
        sys.executable, "-m", "schemathesis.cli", "run", f"{url}/openapi.json",
        "-H", f"Authorization: Bearer {token}",
        "--checks", "all",
        "--max-examples", str(MAX_EXAMPLES),
        # One worker: hypothesis' lambda introspection crashed CPython 3.11 with two threads.
        "--workers", "1",
        "--no-color",
        "--baseline", str(BASELINE),
        "--report-dir", str(tmp_path / "report"),
        "--generation-database", "none",
        # A fixed seed: a CI run fails on what the schema or the server changed, not on luck.
        "--seed", "20261219",
    ]  # fmt: skip
    if os.environ.get("HELRR_FUZZ_BASELINE_UPDATE") == "1":
        command.append("--baseline-update")
    st_env = {
        **env,
        "SCHEMATHESIS_HOOKS": "tests.backend.schemathesis_hooks",
        "HELRR_FUZZ_TOKEN_ID": str(token_id),
        "PYTHONPATH": str(REPO),
    }
    started = time.monotonic()
    result = subprocess.run(
        command, env=st_env, cwd=REPO, capture_output=True, text=True, timeout=3000,
        check=False,
        preexec_fn=_die_with_parent,
    )  # fmt: skip
    elapsed = time.monotonic() - started
    output = result.stdout + result.stderr
    (tmp_path / "schemathesis.log").write_text(output)
    sys.stdout.write(f"schemathesis took {elapsed:.0f} s (load {os.getloadavg()[0]:.1f})\n")
    assert result.returncode == 0, output[-12000:]
    assert "Stateful" in output  # the links were followed
