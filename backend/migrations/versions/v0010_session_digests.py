"""Session digests: what a subject's progress page needs from an ended session's telemetry
(mechanical work and mean power, the hip and knee angles reached), computed once.

Revision ID: 0010
Revises: 0009
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0010"
down_revision: str | None = "0009"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "session_digests",
        sa.Column("session_id", sa.Integer(), nullable=False),
        sa.Column("n_samples", sa.Integer(), nullable=False),
        sa.Column("work_j", sa.Double(), nullable=False),
        sa.Column("mean_power_w", sa.Double(), nullable=True),
        sa.Column("mechanics_active_s", sa.Double(), nullable=False),
        sa.Column("hip_min_deg", sa.Double(), nullable=True),
        sa.Column("hip_max_deg", sa.Double(), nullable=True),
        sa.Column("knee_min_deg", sa.Double(), nullable=True),
        sa.Column("knee_max_deg", sa.Double(), nullable=True),
        sa.Column("computed_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["session_id"], ["training_sessions.id"],
            name=op.f("fk_session_digests_session_id_training_sessions"), ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("session_id", name=op.f("pk_session_digests")),
    )  # fmt: skip


def downgrade() -> None:
    op.drop_table("session_digests")
