"""Program templates and the subject's spasm response.

- ``program_templates``: named sequences of training segments, per subject or for the clinic
  (``subject_id`` NULL), names unique per scope (a partial unique index for the clinic's).
- ``subjects`` gains ``spasm_response`` (hold / release / reverse, default hold).

Revision ID: 0008
Revises: 0007
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0008"
down_revision: str | None = "0007"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_SPASM_RESPONSES = ("hold", "release", "reverse")


def upgrade() -> None:
    op.create_table(
        "program_templates",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=80), nullable=False),
        sa.Column("subject_id", sa.Integer(), nullable=True),
        sa.Column(
            "mode",
            sa.Enum("motomed", "cpm", name="program_template_mode", native_enum=False,
                    create_constraint=True, length=16),
            nullable=False,
        ),
        sa.Column("segments", sa.JSON(), nullable=False),
        sa.Column("notes", sa.Text(), nullable=True),
        sa.Column("created_by_id", sa.Integer(), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["created_by_id"], ["users.id"],
            name=op.f("fk_program_templates_created_by_id_users"), ondelete="SET NULL",
        ),
        sa.ForeignKeyConstraint(
            ["subject_id"], ["subjects.id"],
            name=op.f("fk_program_templates_subject_id_subjects"), ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_program_templates")),
        sa.UniqueConstraint(
            "subject_id", "name", name=op.f("uq_program_templates_subject_id_name")
        ),
    )  # fmt: skip
    op.create_index(
        op.f("ix_program_templates_subject_id"), "program_templates", ["subject_id"], unique=False
    )
    op.create_index(
        "uq_program_templates_clinic_name",
        "program_templates",
        ["name"],
        unique=True,
        sqlite_where=sa.text("subject_id IS NULL"),
        postgresql_where=sa.text("subject_id IS NULL"),
    )
    # Plain ADD COLUMN (see 0006: a batch rebuild of `subjects` is refused by the foreign keys
    # that refer to it), its CHECK inline; alembic will not emit that for SQLite, which
    # accepts it, so SQLite gets the statement written out.
    values = ", ".join(f"'{value}'" for value in _SPASM_RESPONSES)
    if op.get_bind().dialect.name == "sqlite":
        op.execute(
            "ALTER TABLE subjects ADD COLUMN spasm_response VARCHAR(16) DEFAULT 'hold' NOT NULL "
            "CONSTRAINT ck_subjects_subject_spasm_response "
            f"CHECK (spasm_response IN ({values}))"
        )
    else:
        op.add_column(
            "subjects",
            sa.Column(
                "spasm_response",
                sa.Enum(*_SPASM_RESPONSES, name="subject_spasm_response", native_enum=False,
                        create_constraint=True, length=16),
                nullable=False,
                server_default="hold",
            ),
        )  # fmt: skip


def downgrade() -> None:
    with op.batch_alter_table("subjects") as batch:
        batch.drop_constraint(op.f("ck_subjects_subject_spasm_response"), type_="check")
        batch.drop_column("spasm_response")
    op.drop_index("uq_program_templates_clinic_name", table_name="program_templates")
    op.drop_index(op.f("ix_program_templates_subject_id"), table_name="program_templates")
    op.drop_table("program_templates")
