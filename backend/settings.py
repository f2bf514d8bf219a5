"""The backend's one settings object, read from the environment once at the edge and passed down.

Environment variables carry the prefix ``HELRR_`` (``HELRR_DATA_DIR``, ``HELRR_ENVIRONMENT`` …),
except ``DATABASE_URL`` and ``REDIS_URL``, which keep their conventional names. Nothing here is a
module-level singleton: ``create_app(settings)`` stores the instance on ``app.state.settings``
and dependencies read it from there.

The secret key is never defaulted: unless ``HELRR_SECRET_KEY`` is given, one is generated with
:func:`secrets.token_urlsafe` on first run and kept in ``<data_dir>/secret_key`` (mode 0600), so
it survives restarts. Outside development a placeholder-looking or short key refuses to start.
"""

from __future__ import annotations

import logging
import os
import secrets
from pathlib import Path
from typing import Annotated, Literal

from pydantic import AliasChoices, Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

logger = logging.getLogger(__name__)

SECRET_KEY_FILE = "secret_key"
MIN_SECRET_KEY_CHARS = 32
_PLACEHOLDER_SECRETS = frozenset(
    {"changeme", "change-me", "change_me", "secret", "password", "development", "dev", "test"}
)
# OWASP's floor for Argon2id (19 MiB, 2 passes); production refuses anything cheaper.
MIN_PRODUCTION_ARGON2_MEMORY_KIB = 19 * 1024
MIN_PRODUCTION_ARGON2_TIME_COST = 2


class SettingsError(ValueError):
    """The settings cannot be used (unreadable secret file, placeholder secret in production)."""


def _normalise_database_url(url: str) -> str:
    """Map the common PostgreSQL URL spellings onto SQLAlchemy's psycopg 3 driver."""
    for prefix in ("postgres://", "postgresql://"):
        if url.startswith(prefix):
            return "postgresql+psycopg://" + url[len(prefix) :]
    return url


class Settings(BaseSettings):
    """Validated configuration of one backend process.

    Durations are in seconds (``_s``), sizes in bytes, page sizes in rows.
    """

    model_config = SettingsConfigDict(
        env_prefix="HELRR_", extra="ignore", frozen=True, populate_by_name=True
    )

    environment: Literal["development", "production"] = "development"
    data_dir: Path = Path("./data")
    database_url: str = Field(
        default="",
        validation_alias=AliasChoices("DATABASE_URL", "database_url"),
        description="SQLAlchemy URL; empty means sqlite:///<data_dir>/helrr.db",
    )
    redis_url: str | None = Field(
        default=None, validation_alias=AliasChoices("REDIS_URL", "redis_url")
    )
    secret_key: SecretStr = Field(
        default=SecretStr(""), description="empty means generated into <data_dir>/secret_key"
    )
    previous_secret_keys: Annotated[list[SecretStr], NoDecode] = Field(
        default_factory=list,
        description="keys secret_key replaced (comma-separated in env): what they sealed (TOTP "
        "secrets) still opens and is re-sealed under secret_key when next used",
    )

    session_idle_timeout_s: float = Field(default=30 * 60, gt=0)
    session_absolute_timeout_s: float = Field(default=12 * 3600, gt=0)
    cookie_secure: bool | None = Field(
        default=None, description="Secure flag on cookies; None means on outside development"
    )
    allowed_origins: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="origins allowed for CORS and WebSocket handshakes (comma-separated in env)",
    )

    max_body_bytes: int = Field(default=1024 * 1024, gt=0)
    page_size_default: int = Field(default=50, gt=0)
    page_size_max: int = Field(default=200, gt=0)

    # Sign-in throttling (backend.throttle): failures within the window make the next attempt
    # wait, doubling from the base delay; an account's delay is short because its owner waits
    # it too, an address's (one client guessing many accounts) grows long.
    login_failure_window_s: float = Field(default=15 * 60, gt=0)
    login_free_failures: int = Field(default=3, ge=0, description="per account, before delays")
    login_ip_free_failures: int = Field(default=10, ge=0, description="per address, before delays")
    login_base_delay_s: float = Field(default=1.0, gt=0)
    login_account_max_delay_s: float = Field(default=60.0, gt=0)
    login_ip_max_delay_s: float = Field(default=15 * 60, gt=0)

    link_command_timeout_s: float = Field(
        default=5.0, gt=0, le=60, description="how long a session command waits for the robot"
    )
    link_grace_s: float = Field(
        default=30.0,
        gt=0,
        description="how long a running session's robot may stay offline before it is aborted",
    )
    redis_prefix: str = Field(
        default="helrr", min_length=1, max_length=64, description="namespace of the Redis channels"
    )
    fhir_system: str = Field(
        default="urn:helrr-studio:local",
        min_length=5,
        max_length=200,
        pattern=r"^(https?://|urn:)[^\s#?]+[^/\s#?]$",
        description="the installation's base URI for FHIR identifiers and code systems "
        "(HELRR_FHIR_SYSTEM; a clinic sets it to a URI it owns, e.g. https://rehab.example.org/helrr)",
    )
    link_ipc_socket: Path | None = Field(
        default=None,
        description="Unix socket between the API process and its link workers (set by helrr "
        "serve when there is no Redis); None: no link workers to talk to",
    )
    link_ipc_serve: bool = Field(
        default=True, description="listen on link_ipc_socket (the API process) or connect to it"
    )

    argon2_time_cost: int = Field(default=3, ge=1)
    argon2_memory_kib: int = Field(default=64 * 1024, ge=8)
    argon2_parallelism: int = Field(default=4, ge=1)

    @field_validator("allowed_origins", mode="before")
    @classmethod
    def _split_origins(cls, value: object) -> object:
        if isinstance(value, str):
            return [part.strip().rstrip("/") for part in value.split(",") if part.strip()]
        return value

    @field_validator("previous_secret_keys", mode="before")
    @classmethod
    def _split_previous_keys(cls, value: object) -> object:
        if isinstance(value, str):
            return [part.strip() for part in value.split(",") if part.strip()]
        return value

    @field_validator("database_url")
    @classmethod
    def _database_url(cls, value: str) -> str:
        return _normalise_database_url(value.strip())

    @model_validator(mode="after")
    def _complete(self) -> Settings:
        if self.page_size_default > self.page_size_max:
            raise ValueError("page_size_default must not exceed page_size_max")
        if self.session_idle_timeout_s > self.session_absolute_timeout_s:
            raise ValueError("session_idle_timeout_s must not exceed session_absolute_timeout_s")
        if not self.database_url:
            object.__setattr__(
                self, "database_url", f"sqlite:///{self.data_dir.resolve() / 'helrr.db'}"
            )
        if not self.secret_key.get_secret_value():
            object.__setattr__(self, "secret_key", SecretStr(_load_or_create_secret(self.data_dir)))
        if self.is_production:
            self._check_production()
        return self

    def _check_production(self) -> None:
        key = self.secret_key.get_secret_value()
        if len(key) < MIN_SECRET_KEY_CHARS or key.lower() in _PLACEHOLDER_SECRETS:
            raise SettingsError(
                f"secret_key: a production secret needs at least {MIN_SECRET_KEY_CHARS} random "
                "characters; unset HELRR_SECRET_KEY to have one generated"
            )
        if (
            self.argon2_memory_kib < MIN_PRODUCTION_ARGON2_MEMORY_KIB
            or self.argon2_time_cost < MIN_PRODUCTION_ARGON2_TIME_COST
        ):
            raise SettingsError(
                "argon2_memory_kib/argon2_time_cost: below the production floor "
                f"({MIN_PRODUCTION_ARGON2_MEMORY_KIB} KiB, "
                f"{MIN_PRODUCTION_ARGON2_TIME_COST} passes)"
            )
        if self.cookie_secure is False:
            raise SettingsError("cookie_secure: cookies must be Secure in production")

    @property
    def is_production(self) -> bool:
        return self.environment == "production"

    @property
    def secure_cookies(self) -> bool:
        """Whether cookies carry the Secure flag (always in production)."""
        if self.cookie_secure is None:
            return self.is_production
        return self.cookie_secure


def _load_or_create_secret(data_dir: Path) -> str:
    """Read ``<data_dir>/secret_key``, creating it (mode 0600) with a fresh random key if absent."""
    path = data_dir / SECRET_KEY_FILE
    try:
        data_dir.mkdir(parents=True, exist_ok=True, mode=0o700)
        try:
            # O_EXCL: two processes starting at once must not each write a different key.
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        except FileExistsError:
            key = path.read_text(encoding="utf-8").strip()
            if not key:
                raise SettingsError(
                    f"secret_key: {path} is empty; delete it to regenerate"
                ) from None
            return key
        key = secrets.token_urlsafe(48)
        with os.fdopen(fd, "w", encoding="utf-8") as handle:
            handle.write(key + "\n")
        logger.info("generated a new secret key in %s", path)
        return key
    except OSError as exc:
        raise SettingsError(f"secret_key: cannot read or create {path}: {exc.strerror}") from exc
