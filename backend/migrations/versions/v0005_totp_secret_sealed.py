"""TOTP secrets sealed at rest (AES-GCM under a key derived from the server's secret key).

``users.totp_secret`` grows to 128 characters and every plain base32 secret is replaced by its
sealed text (``backend.secret_box``, bound to the user's id); the downgrade opens them again.
The keys come from the caller (``helrr db upgrade`` passes the server's settings), else from
the settings in the environment. A downgrade that cannot open a secret stops (nothing is
half-converted: the migration runs in one transaction on PostgreSQL, and on SQLite the values
are only written once all of them opened).

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-20 00:30:00
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import cast

import sqlalchemy as sa
from alembic import context, op

from backend.secret_box import SecretKeys, SecretUnreadableError, open_sealed, seal

revision: str = "0005"
down_revision: str | None = "0004"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

# Frozen here rather than imported from backend.totp: what this revision wrote must stay
# readable by this revision's downgrade whatever later code does.
_PURPOSE = "users.totp_secret"
_SEALED_PREFIX = "v1:"

_users = sa.table(
    "users", sa.column("id", sa.Integer), sa.column("totp_secret", sa.String)
)  # fmt: skip


def _keys() -> SecretKeys:
    given = context.config.attributes.get("totp_secret_keys")
    if isinstance(given, SecretKeys):
        return given
    from backend.settings import Settings  # noqa: PLC0415 - only when secrets exist

    settings = Settings()
    return SecretKeys.derive(
        settings.secret_key.get_secret_value(),
        purpose=_PURPOSE,
        previous_secret_keys=[key.get_secret_value() for key in settings.previous_secret_keys],
    )


def _rewrite(convert: Callable[[int, str, SecretKeys], str | None]) -> None:
    """Apply ``convert`` (user id, stored value, keys) → new value or None (leave it) to every
    stored secret; all are converted before any is written."""
    bind = op.get_bind()
    rows = bind.execute(
        sa.select(_users.c.id, _users.c.totp_secret).where(_users.c.totp_secret.is_not(None))
    ).all()
    if not rows:
        return
    keys = _keys()
    updates = []
    for user_id, stored in rows:
        new = convert(cast(int, user_id), cast(str, stored), keys)
        if new is not None:
            updates.append({"uid": user_id, "secret": new})
    if updates:
        bind.execute(
            _users.update()
            .where(_users.c.id == sa.bindparam("uid"))
            .values(totp_secret=sa.bindparam("secret")),
            updates,
        )


def _seal(user_id: int, stored: str, keys: SecretKeys) -> str | None:
    if stored.startswith(_SEALED_PREFIX):
        return None  # already sealed (a base32 secret never holds ":")
    return seal(stored, keys=keys, context=f"{_PURPOSE}:{user_id}")


def _open(user_id: int, stored: str, keys: SecretKeys) -> str | None:
    if not stored.startswith(_SEALED_PREFIX):
        return None
    try:
        secret, _ = open_sealed(stored, keys=keys, context=f"{_PURPOSE}:{user_id}")
    except SecretUnreadableError as exc:
        raise RuntimeError(
            f"cannot open the TOTP secret of user {user_id} ({exc}): run the downgrade with "
            "the secret key that sealed it (HELRR_SECRET_KEY or HELRR_PREVIOUS_SECRET_KEYS)"
        ) from exc
    return secret


def _resize(length: int) -> None:
    if op.get_bind().dialect.name == "sqlite":
        # SQLite keeps the declared type only as text; rebuilding `users` is refused while
        # care_team_members refers to it, so the column is replaced in place (SQLite ≥ 3.35).
        op.execute(f"ALTER TABLE users ADD COLUMN totp_secret_resized VARCHAR({length})")
        op.execute("UPDATE users SET totp_secret_resized = totp_secret")
        op.execute("ALTER TABLE users DROP COLUMN totp_secret")
        op.execute("ALTER TABLE users RENAME COLUMN totp_secret_resized TO totp_secret")
    else:
        op.alter_column(
            "users", "totp_secret", type_=sa.String(length), existing_nullable=True
        )  # fmt: skip


def upgrade() -> None:
    _resize(128)
    _rewrite(_seal)


def downgrade() -> None:
    _rewrite(_open)
    _resize(64)
