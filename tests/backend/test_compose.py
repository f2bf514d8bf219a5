"""docker-compose.yml and the Dockerfile, checked as data (there is no Docker engine here)."""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path
from typing import Any

import pytest
import yaml

from helrr.cli import build_parser

ROOT = Path(__file__).resolve().parents[2]
SECRET_NAME = re.compile(r"(password|secret|token|key)", re.IGNORECASE)


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    data = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    assert isinstance(data, dict)
    return data


@pytest.fixture(scope="module")
def services(compose: dict[str, Any]) -> dict[str, Any]:
    result: dict[str, Any] = compose["services"]
    return result


def _command(service: dict[str, Any]) -> list[str]:
    command = service["command"]
    return shlex.split(command) if isinstance(command, str) else list(command)


def test_the_four_services_exist(services: dict[str, Any]) -> None:
    assert set(services) == {"postgres", "redis", "backend", "controller-sim"}
    assert services["postgres"]["image"] == "postgres:15"
    assert services["backend"]["build"]["dockerfile"] == "Dockerfile"
    # controller-sim runs the image the backend service builds.
    assert services["controller-sim"]["image"] == services["backend"]["image"]


def test_postgres_keeps_its_data_in_a_named_volume(
    compose: dict[str, Any], services: dict[str, Any]
) -> None:
    mounts = services["postgres"]["volumes"]
    named = [m.split(":")[0] for m in mounts if m.endswith(":/var/lib/postgresql/data")]
    assert named and named[0] in compose["volumes"]


@pytest.mark.parametrize(
    ("name", "probe"),
    [("postgres", "pg_isready"), ("redis", "redis-cli"), ("backend", "/api/v1/health")],
)
def test_services_have_healthchecks(services: dict[str, Any], name: str, probe: str) -> None:
    check = services[name]["healthcheck"]
    test = check["test"]
    assert test[0] in {"CMD", "CMD-SHELL"}
    assert probe in " ".join(test)
    assert check["retries"] >= 3


def test_the_backend_waits_for_healthy_services_and_migrates_first(
    services: dict[str, Any],
) -> None:
    backend = services["backend"]
    assert backend["depends_on"]["postgres"]["condition"] == "service_healthy"
    assert backend["depends_on"]["redis"]["condition"] == "service_healthy"
    script = " ".join(_command(backend))
    assert script.index("helrr db upgrade") < script.index("helrr serve")
    assert "--host 0.0.0.0" in script
    assert services["controller-sim"]["depends_on"]["backend"]["condition"] == "service_healthy"


def _helrr_invocations(command: list[str]) -> list[list[str]]:
    """The ``helrr …`` command lines a container command runs (directly or in ``sh -c``)."""
    if command[:2] == ["sh", "-c"]:
        lines = [shlex.split(part) for part in re.split(r"&&|;|\|\|", " ".join(command[2:]))]
        lines = [words[1:] if words and words[0] == "exec" else words for words in lines]
    else:
        lines = [command]
    return [words for words in lines if words and words[0] == "helrr"]


def _parse_with_the_cli(words: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    try:
        args = build_parser().parse_args(words[1:])
    except SystemExit:
        usage = capsys.readouterr().err
        pytest.fail(f"`{shlex.join(words)}` is refused by helrr's parser: {usage}")
    assert callable(args.handler), words


def _commands() -> list[tuple[str, list[str]]]:
    data = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    found = [
        (name, _command(service))
        for name, service in data["services"].items()
        if "command" in service
    ]
    dockerfile = (ROOT / "Dockerfile").read_text()
    cmd = re.findall(r"^CMD (\[.*\])$", dockerfile, re.MULTILINE)
    found.append(("Dockerfile CMD", json.loads(cmd[-1])))
    return found


@pytest.mark.parametrize(("name", "command"), _commands(), ids=lambda value: str(value)[:40])
def test_every_helrr_command_passes_the_clis_own_parser(
    name: str, command: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    """A required option missing in a container's command (``--device``) would make the
    container exit with a usage error; argparse is the judge, not the YAML."""
    invocations = _helrr_invocations(command)
    if name in {"postgres", "redis"}:
        assert not invocations
        return
    assert invocations, f"{name} runs no helrr command"
    for words in invocations:
        _parse_with_the_cli(words, capsys)
        for word in words:
            # The image copies the repository to /src: a file named there must exist here.
            if word.startswith("/src/"):
                assert (ROOT / word.removeprefix("/src/")).is_file(), word


def test_the_parser_check_catches_a_missing_required_option(
    capsys: pytest.CaptureFixture[str],
) -> None:
    with pytest.raises(pytest.fail.Exception, match="--device"):
        _parse_with_the_cli(["helrr", "controller", "--backend", "ws://backend:8000"], capsys)


def test_the_backend_reaches_postgres_and_redis_by_service_name(services: dict[str, Any]) -> None:
    env = services["backend"]["environment"]
    assert env["DATABASE_URL"].startswith("postgresql+psycopg://helrr:")
    assert "@postgres:5432/" in env["DATABASE_URL"]
    assert env["REDIS_URL"].startswith("redis://redis:")


def test_the_controller_dials_the_backend_with_a_token_file(services: dict[str, Any]) -> None:
    command = _command(services["controller-sim"])
    assert command[:2] == ["helrr", "controller"]
    assert command[command.index("--backend") + 1] == "ws://backend:8001"
    token_file = command[command.index("--robot-token-file") + 1]
    assert token_file == "/run/secrets/robot_token"
    assert services["controller-sim"]["secrets"] == ["robot_token"]


def _walk(node: Any, path: str = "") -> list[tuple[str, Any]]:
    if isinstance(node, dict):
        return [item for key, value in node.items() for item in _walk(value, f"{path}.{key}")]
    if isinstance(node, list):
        return [item for i, value in enumerate(node) for item in _walk(value, f"{path}[{i}]")]
    return [(path, node)]


def test_no_secret_is_written_in_the_file(
    compose: dict[str, Any], services: dict[str, Any]
) -> None:
    for name, service in services.items():
        for key, value in (service.get("environment") or {}).items():
            if SECRET_NAME.search(key):
                assert str(value).startswith("${"), f"{name}: {key} holds a literal secret"
    for path, value in _walk(compose):
        if isinstance(value, str) and "://" in value and "@" in value:
            credentials = value.split("://", 1)[1].split("@", 1)[0]
            if ":" in credentials:
                assert credentials.split(":", 1)[1].startswith("${"), f"{path}: password in URL"
        if isinstance(value, str):
            assert "hlr_" not in value and "hlu_" not in value, f"{path}: a token in the file"
    for secret in compose["secrets"].values():
        assert set(secret) == {"file"}, "secrets are read from files, not written here"


def test_the_postgres_password_is_required_from_the_environment(services: dict[str, Any]) -> None:
    password = services["postgres"]["environment"]["POSTGRES_PASSWORD"]
    assert re.fullmatch(r"\$\{POSTGRES_PASSWORD:\?[^}]+\}", password)


def test_the_dockerfile_installs_the_package_and_serves() -> None:
    dockerfile = (ROOT / "Dockerfile").read_text()
    assert re.search(r"^FROM python:3\.1[1-9]", dockerfile, re.MULTILINE)
    # The wheel is built with the compiled pure core, and that wheel is what the image installs.
    assert re.search(r"HELRR_COMPILE_CORE=1 pip wheel .*--wheel-dir /wheels \.", dockerfile)
    assert re.search(r"pip install /wheels/\*\.whl", dockerfile)
    assert re.search(r"^USER (?!root)\S+", dockerfile, re.MULTILINE)
    assert '"helrr", "serve"' in dockerfile
    ignored = (ROOT / ".dockerignore").read_text().split()
    for entry in (".git", ".venv", "data", ".env", "robot_token"):
        assert entry in ignored
