"""Range-of-motion limits on subjects (hip and knee, degrees; null: the clinical norm).

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-20 00:20:00
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0006"
down_revision: str | None = "0005"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

COLUMNS = (
    "rom_hip_flexion_deg",
    "rom_hip_extension_deg",
    "rom_knee_flexion_deg",
    "rom_knee_extension_deg",
)


def upgrade() -> None:
    # Plain ADD COLUMN: a batch rebuild of `subjects` would be refused by the foreign keys of
    # the tables that refer to it (sessions, care teams) while foreign keys are enforced.
    for name in COLUMNS:
        op.add_column("subjects", sa.Column(name, sa.Double(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("subjects") as batch:
        for name in reversed(COLUMNS):
            batch.drop_column(name)
