"""Care teams, and an append-only, hash-chained audit log.

- ``care_team_members`` (subject, therapist): who may see a subject's identifying details and
  free text and plan and run its sessions. **Existing subjects** get as their team every active
  therapist who already had them in their care: whoever created the subject (its
  ``subject.create`` audit event) or planned one of its sessions. Subjects with neither get an
  empty team: only admins see their details until an admin assigns therapists.
- ``audit_events`` gains ``subject_id`` (backfilled from subject and session events),
  ``prev_hash`` and ``row_hash`` (the chain, computed here for the existing rows in id order),
  and loses the foreign key on ``actor_id`` (deleting a user must not rewrite audit rows).
- ``audit_chain_head``: one row, the newest event's id and hash and the number of events.
- Triggers refuse UPDATE and DELETE (and TRUNCATE on PostgreSQL) on ``audit_events``, DELETE on
  the head and any update that moves the head's count backwards, for every role that is not
  a superuser disabling triggers on purpose.

Revision ID: 0003
Revises: 0002
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

from backend.audit_chain import GENESIS_HASH, ChainRow, row_hash

revision: str = "0003"
down_revision: str | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_PG_FUNCTION = """
CREATE FUNCTION helrr_audit_append_only() RETURNS trigger LANGUAGE plpgsql AS $$
BEGIN
    RAISE EXCEPTION 'the audit log is append-only: % on % refused', TG_OP, TG_TABLE_NAME
        USING ERRCODE = 'insufficient_privilege';
END
$$
"""
_PG_TRIGGERS = (
    "CREATE TRIGGER audit_events_append_only BEFORE UPDATE OR DELETE ON audit_events "
    "FOR EACH ROW EXECUTE FUNCTION helrr_audit_append_only()",
    "CREATE TRIGGER audit_events_no_truncate BEFORE TRUNCATE ON audit_events "
    "FOR EACH STATEMENT EXECUTE FUNCTION helrr_audit_append_only()",
    "CREATE TRIGGER audit_chain_head_no_delete BEFORE DELETE ON audit_chain_head "
    "FOR EACH ROW EXECUTE FUNCTION helrr_audit_append_only()",
    "CREATE TRIGGER audit_chain_head_no_truncate BEFORE TRUNCATE ON audit_chain_head "
    "FOR EACH STATEMENT EXECUTE FUNCTION helrr_audit_append_only()",
    "CREATE TRIGGER audit_chain_head_no_rewind BEFORE UPDATE ON audit_chain_head "
    "FOR EACH ROW WHEN (NEW.n_events < OLD.n_events) "
    "EXECUTE FUNCTION helrr_audit_append_only()",
)
_PG_DROP = (
    "DROP TRIGGER IF EXISTS audit_events_append_only ON audit_events",
    "DROP TRIGGER IF EXISTS audit_events_no_truncate ON audit_events",
    "DROP TRIGGER IF EXISTS audit_chain_head_no_delete ON audit_chain_head",
    "DROP TRIGGER IF EXISTS audit_chain_head_no_truncate ON audit_chain_head",
    "DROP TRIGGER IF EXISTS audit_chain_head_no_rewind ON audit_chain_head",
    "DROP FUNCTION IF EXISTS helrr_audit_append_only()",
)
_SQLITE_TRIGGERS = (
    "CREATE TRIGGER audit_events_no_update BEFORE UPDATE ON audit_events BEGIN "
    "SELECT RAISE(ABORT, 'the audit log is append-only: UPDATE on audit_events refused'); END",
    "CREATE TRIGGER audit_events_no_delete BEFORE DELETE ON audit_events BEGIN "
    "SELECT RAISE(ABORT, 'the audit log is append-only: DELETE on audit_events refused'); END",
    "CREATE TRIGGER audit_chain_head_no_delete BEFORE DELETE ON audit_chain_head BEGIN "
    "SELECT RAISE(ABORT, 'the audit log is append-only: DELETE on audit_chain_head refused'); "
    "END",
    "CREATE TRIGGER audit_chain_head_no_rewind BEFORE UPDATE ON audit_chain_head "
    "WHEN NEW.n_events < OLD.n_events BEGIN "
    "SELECT RAISE(ABORT, 'the audit log is append-only: UPDATE on audit_chain_head refused'); "
    "END",
)
_SQLITE_DROP = (
    "DROP TRIGGER IF EXISTS audit_events_no_update",
    "DROP TRIGGER IF EXISTS audit_events_no_delete",
    "DROP TRIGGER IF EXISTS audit_chain_head_no_delete",
    "DROP TRIGGER IF EXISTS audit_chain_head_no_rewind",
)

_events = sa.table(
    "audit_events",
    sa.column("id", sa.Integer),
    sa.column("at", sa.DateTime(timezone=True)),
    sa.column("actor_id", sa.Integer),
    sa.column("actor", sa.String),
    sa.column("action", sa.String),
    sa.column("object_type", sa.String),
    sa.column("object_id", sa.String),
    sa.column("subject_id", sa.Integer),
    sa.column("outcome", sa.String),
    sa.column("detail", sa.JSON),
    sa.column("prev_hash", sa.String),
    sa.column("row_hash", sa.String),
)


def _is_postgres() -> bool:
    return op.get_bind().dialect.name == "postgresql"


def upgrade() -> None:
    op.create_table(
        "care_team_members",
        sa.Column("subject_id", sa.Integer(), nullable=False),
        sa.Column("user_id", sa.Integer(), nullable=False),
        sa.Column("added_by_id", sa.Integer(), nullable=True),
        sa.Column("added_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["added_by_id"], ["users.id"],
            name=op.f("fk_care_team_members_added_by_id_users"), ondelete="SET NULL",
        ),
        sa.ForeignKeyConstraint(
            ["subject_id"], ["subjects.id"],
            name=op.f("fk_care_team_members_subject_id_subjects"), ondelete="CASCADE",
        ),
        sa.ForeignKeyConstraint(
            ["user_id"], ["users.id"],
            name=op.f("fk_care_team_members_user_id_users"), ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("subject_id", "user_id", name=op.f("pk_care_team_members")),
    )  # fmt: skip
    with op.batch_alter_table("care_team_members", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_care_team_members_user_id"), ["user_id"], unique=False)
    op.create_table(
        "audit_chain_head",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("last_event_id", sa.Integer(), nullable=True),
        sa.Column("last_hash", sa.String(length=64), nullable=False),
        sa.Column("n_events", sa.BigInteger(), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_audit_chain_head")),
    )
    with op.batch_alter_table("audit_events", schema=None) as batch_op:
        batch_op.drop_constraint("fk_audit_events_actor_id_users", type_="foreignkey")
        batch_op.add_column(sa.Column("subject_id", sa.Integer(), nullable=True))
        batch_op.add_column(sa.Column("prev_hash", sa.String(length=64), nullable=True))
        batch_op.add_column(sa.Column("row_hash", sa.String(length=64), nullable=True))
    _backfill_care_teams()
    _backfill_chain()
    with op.batch_alter_table("audit_events", schema=None) as batch_op:
        batch_op.alter_column("prev_hash", existing_type=sa.String(length=64), nullable=False)
        batch_op.alter_column("row_hash", existing_type=sa.String(length=64), nullable=False)
        batch_op.create_index("ix_audit_events_subject_id_at", ["subject_id", "at"], unique=False)
        batch_op.create_index("ix_audit_events_actor_id_at", ["actor_id", "at"], unique=False)
    if _is_postgres():
        op.execute(_PG_FUNCTION)
        for statement in _PG_TRIGGERS:
            op.execute(statement)
    else:
        for statement in _SQLITE_TRIGGERS:
            op.execute(statement)


def _backfill_care_teams() -> None:
    op.execute(
        """
        INSERT INTO care_team_members (subject_id, user_id, added_at)
        SELECT s.subject_id, u.id, CURRENT_TIMESTAMP
        FROM (
            SELECT subject_id, therapist_id AS user_id FROM training_sessions
            UNION
            SELECT CAST(object_id AS INTEGER), actor_id FROM audit_events
            WHERE action = 'subject.create' AND object_type = 'subject' AND actor_id IS NOT NULL
        ) AS s
        JOIN users u ON u.id = s.user_id AND u.role = 'therapist' AND u.active
        JOIN subjects sub ON sub.id = s.subject_id AND sub.erased_at IS NULL
        """
    )


def _backfill_chain() -> None:
    connection = op.get_bind()
    sessions = sa.table("training_sessions", sa.column("id", sa.Integer),
                        sa.column("subject_id", sa.Integer))  # fmt: skip
    session_subjects: dict[int, int] = {
        row.id: row.subject_id
        for row in connection.execute(sa.select(sessions.c.id, sessions.c.subject_id))
    }
    previous = GENESIS_HASH
    last_id: int | None = None
    count = 0
    rows = connection.execute(sa.select(_events).order_by(_events.c.id)).mappings().all()
    for row in rows:
        object_id = row["object_id"]
        subject_id: int | None = None
        if object_id is not None and str(object_id).isdigit():
            if row["object_type"] == "subject":
                subject_id = int(object_id)
            elif row["object_type"] == "session":
                subject_id = session_subjects.get(int(object_id))
        chained = ChainRow(
            id=row["id"], at=row["at"], actor_id=row["actor_id"], actor=row["actor"],
            action=row["action"], object_type=row["object_type"], object_id=object_id,
            subject_id=subject_id, outcome=row["outcome"], detail=row["detail"],
            prev_hash=previous,
        )  # fmt: skip
        digest = row_hash(chained)
        connection.execute(
            sa.update(_events)
            .where(_events.c.id == row["id"])
            .values(subject_id=subject_id, prev_hash=previous, row_hash=digest)
        )
        previous = digest
        last_id = row["id"]
        count += 1
    connection.execute(
        sa.text(
            "INSERT INTO audit_chain_head (id, last_event_id, last_hash, n_events) "
            "VALUES (1, :last_id, :last_hash, :count)"
        ),
        {"last_id": last_id, "last_hash": previous, "count": count},
    )


def downgrade() -> None:
    for statement in _PG_DROP if _is_postgres() else _SQLITE_DROP:
        op.execute(statement)
    with op.batch_alter_table("audit_events", schema=None) as batch_op:
        batch_op.drop_index("ix_audit_events_actor_id_at")
        batch_op.drop_index("ix_audit_events_subject_id_at")
        batch_op.drop_column("row_hash")
        batch_op.drop_column("prev_hash")
        batch_op.drop_column("subject_id")
    op.execute(
        "UPDATE audit_events SET actor_id = NULL "
        "WHERE actor_id IS NOT NULL AND actor_id NOT IN (SELECT id FROM users)"
    )
    with op.batch_alter_table("audit_events", schema=None) as batch_op:
        batch_op.create_foreign_key(
            "fk_audit_events_actor_id_users", "users", ["actor_id"], ["id"], ondelete="SET NULL"
        )
    op.drop_table("audit_chain_head")
    with op.batch_alter_table("care_team_members", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_care_team_members_user_id"))
    op.drop_table("care_team_members")
