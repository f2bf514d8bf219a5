"""The patient's screen and the end-of-session ratings beside the feeling.

- ``patient_view_tokens``: view-only tokens of a session's patient screen (hash only).
- ``questionnaires`` gains ``borg_cr10`` (exertion, 0-10) and ``pain_nrs`` (pain, 0-10), NULL
  in the answers stored before, with range checks.

Revision ID: 0007
Revises: 0006
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0007"
down_revision: str | None = "0006"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "patient_view_tokens",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("session_id", sa.Integer(), nullable=False),
        sa.Column("issued_by_id", sa.Integer(), nullable=True),
        sa.Column("token_hash", sa.String(length=64), nullable=False),
        sa.Column("prefix", sa.String(length=8), nullable=False),
        sa.Column("allow_stop", sa.Boolean(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("expires_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("revoked_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("revoked_reason", sa.String(length=120), nullable=True),
        sa.ForeignKeyConstraint(
            ["issued_by_id"], ["users.id"],
            name=op.f("fk_patient_view_tokens_issued_by_id_users"), ondelete="SET NULL",
        ),
        sa.ForeignKeyConstraint(
            ["session_id"], ["training_sessions.id"],
            name=op.f("fk_patient_view_tokens_session_id_training_sessions"), ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_patient_view_tokens")),
        sa.UniqueConstraint("token_hash", name=op.f("uq_patient_view_tokens_token_hash")),
    )  # fmt: skip
    with op.batch_alter_table("patient_view_tokens", schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f("ix_patient_view_tokens_session_id"), ["session_id"], unique=False
        )
    # Nothing refers to questionnaires, so SQLite's table rebuild for the checks is safe.
    with op.batch_alter_table("questionnaires", schema=None) as batch_op:
        batch_op.add_column(sa.Column("borg_cr10", sa.Double(), nullable=True))
        batch_op.add_column(sa.Column("pain_nrs", sa.Integer(), nullable=True))
        batch_op.create_check_constraint(
            op.f("ck_questionnaires_borg_cr10_range"), "borg_cr10 >= 0 AND borg_cr10 <= 10"
        )
        batch_op.create_check_constraint(
            op.f("ck_questionnaires_pain_nrs_range"), "pain_nrs >= 0 AND pain_nrs <= 10"
        )


def downgrade() -> None:
    with op.batch_alter_table("questionnaires", schema=None) as batch_op:
        batch_op.drop_constraint(op.f("ck_questionnaires_pain_nrs_range"), type_="check")
        batch_op.drop_constraint(op.f("ck_questionnaires_borg_cr10_range"), type_="check")
        batch_op.drop_column("pain_nrs")
        batch_op.drop_column("borg_cr10")
    with op.batch_alter_table("patient_view_tokens", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_patient_view_tokens_session_id"))
    op.drop_table("patient_view_tokens")
