from __future__ import annotations

import stat
from pathlib import Path

import pytest
from pydantic import SecretStr, ValidationError

from backend.settings import SECRET_KEY_FILE, Settings


@pytest.fixture(autouse=True)
def _clean_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in ("DATABASE_URL", "REDIS_URL", "HELRR_SECRET_KEY", "HELRR_ENVIRONMENT"):
        monkeypatch.delenv(name, raising=False)


def test_secret_key_is_generated_once_and_kept_private(tmp_path: Path) -> None:
    first = Settings(data_dir=tmp_path)
    key_file = tmp_path / SECRET_KEY_FILE
    assert key_file.exists()
    assert stat.S_IMODE(key_file.stat().st_mode) == 0o600
    key = first.secret_key.get_secret_value()
    assert len(key) >= 32
    # A second process start reads the same key instead of inventing another.
    assert Settings(data_dir=tmp_path).secret_key.get_secret_value() == key
    # Another data directory gets another key: nothing is defaulted.
    assert Settings(data_dir=tmp_path / "other").secret_key.get_secret_value() != key


def test_given_secret_key_is_used_and_not_written(tmp_path: Path) -> None:
    settings = Settings(data_dir=tmp_path, secret_key=SecretStr("k" * 40))
    assert settings.secret_key.get_secret_value() == "k" * 40
    assert not (tmp_path / SECRET_KEY_FILE).exists()


def test_secret_key_never_shows_in_repr(tmp_path: Path) -> None:
    settings = Settings(data_dir=tmp_path)
    assert settings.secret_key.get_secret_value() not in repr(settings)


def test_empty_secret_file_is_an_error(tmp_path: Path) -> None:
    (tmp_path / SECRET_KEY_FILE).write_text("\n")
    with pytest.raises(ValidationError, match=r"secret_key: .* is empty"):
        Settings(data_dir=tmp_path)


def test_default_database_is_sqlite_in_the_data_dir(tmp_path: Path) -> None:
    settings = Settings(data_dir=tmp_path)
    assert settings.database_url == f"sqlite:///{tmp_path.resolve() / 'helrr.db'}"


def test_database_url_from_the_conventional_variable(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("DATABASE_URL", "postgresql://u:p@db:5432/helrr")
    monkeypatch.setenv("HELRR_DATA_DIR", str(tmp_path))
    settings = Settings()
    assert settings.database_url == "postgresql+psycopg://u:p@db:5432/helrr"
    assert settings.data_dir == tmp_path


def test_allowed_origins_from_a_comma_separated_variable(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("HELRR_ALLOWED_ORIGINS", "https://a.example/, https://b.example:8443")
    settings = Settings(data_dir=tmp_path)
    assert settings.allowed_origins == ["https://a.example", "https://b.example:8443"]


@pytest.mark.parametrize("key", ["change-me", "short-but-random"])
def test_production_refuses_placeholder_or_short_secret(tmp_path: Path, key: str) -> None:
    with pytest.raises(ValidationError, match="secret_key"):
        Settings(data_dir=tmp_path, environment="production", secret_key=SecretStr(key))


def test_production_refuses_cheap_password_hashing(tmp_path: Path) -> None:
    with pytest.raises(ValidationError, match="argon2"):
        Settings(data_dir=tmp_path, environment="production", argon2_memory_kib=8)


def test_production_refuses_insecure_cookies(tmp_path: Path) -> None:
    with pytest.raises(ValidationError, match="cookie_secure"):
        Settings(data_dir=tmp_path, environment="production", cookie_secure=False)


def test_production_with_generated_secret_starts_and_cookies_are_secure(tmp_path: Path) -> None:
    settings = Settings(data_dir=tmp_path, environment="production")
    assert settings.secure_cookies
    assert not Settings(data_dir=tmp_path / "dev").secure_cookies


def test_inconsistent_limits_name_the_field(tmp_path: Path) -> None:
    with pytest.raises(ValidationError, match="page_size_default"):
        Settings(data_dir=tmp_path, page_size_default=500, page_size_max=100)
    with pytest.raises(ValidationError, match="session_idle_timeout_s"):
        Settings(data_dir=tmp_path, session_idle_timeout_s=100, session_absolute_timeout_s=10)
    with pytest.raises(ValidationError, match="max_body_bytes"):
        Settings(data_dir=tmp_path, max_body_bytes=0)


def test_previous_secret_keys_come_comma_separated_from_the_environment(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("HELRR_PREVIOUS_SECRET_KEYS", " first old key , second old key,")
    settings = Settings(data_dir=tmp_path, secret_key=SecretStr("k" * 40))
    assert [key.get_secret_value() for key in settings.previous_secret_keys] == [
        "first old key",
        "second old key",
    ]
    assert "first old key" not in repr(settings)
