"""Program events of a session: segment starts and changes of direction (issue 13 part 2).

- ``program_events``: one row per (session, tick, kind), kind "segment" or "direction", with
  the event's fields in ``detail`` and, for a therapist's reversal, who asked (``by``).

Revision ID: 0009
Revises: 0008 (re-chained after i13programs' 0008 when i13modes was merged into i13programs)
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0009"
down_revision: str | None = "0008"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "program_events",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("session_id", sa.Integer(), nullable=False),
        sa.Column("tick", sa.BigInteger(), nullable=False),
        sa.Column("time_s", sa.Double(), nullable=False),
        sa.Column(
            "kind",
            sa.Enum("segment", "direction", name="program_event_kind", native_enum=False,
                    create_constraint=True, length=16),
            nullable=False,
        ),
        sa.Column("detail", sa.JSON(), nullable=False),
        sa.Column("by", sa.String(length=100), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["session_id"], ["training_sessions.id"],
            name=op.f("fk_program_events_session_id_training_sessions"), ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_program_events")),
        sa.UniqueConstraint(
            "session_id", "tick", "kind", name=op.f("uq_program_events_session_id_tick_kind")
        ),
    )  # fmt: skip
    with op.batch_alter_table("program_events", schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f("ix_program_events_session_id"), ["session_id"], unique=False
        )


def downgrade() -> None:
    with op.batch_alter_table("program_events", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_program_events_session_id"))
    op.drop_table("program_events")
