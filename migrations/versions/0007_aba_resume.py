"""Resumable ABA runs: a run's status and heartbeat, and its latest checkpoint. Counts as BIGINT
on PostgreSQL.

A run is stored as it goes: `running` while a process works on it (its `updated_at` is the
heartbeat), `interrupted` after Ctrl-C or SIGTERM, `done` at the end. Runs stored before this
revision were written whole at their end, so they are `done`.

Counts and frame numbers may reach 2**53 (capa.kb.records.MAX_COUNT); PostgreSQL's INTEGER
stops at 2**31 - 1, SQLite's INTEGER is 64 bits already (no rebuild there).

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-16
"""

import sqlalchemy as sa
from alembic import op

revision = "0007"
down_revision = "0006"
branch_labels = None
depends_on = None


WIDE = (("task_keywords", "count"), ("observation_keywords", "count"), ("observations", "frame_index"))


def upgrade() -> None:
    if op.get_bind().dialect.name == "postgresql":
        for table, column in WIDE:
            op.alter_column(table, column, type_=sa.BigInteger, existing_type=sa.Integer)
    # Plain ADD COLUMNs (no batch rebuild): a rebuild would cost a copy of every stored run.
    op.add_column("aba_runs", sa.Column("status", sa.String(16), nullable=False, server_default="done"))
    op.add_column("aba_runs", sa.Column("updated_at", sa.DateTime(timezone=True)))
    op.create_table(
        "aba_checkpoints",
        sa.Column("run_id", sa.Integer, sa.ForeignKey("aba_runs.id", ondelete="CASCADE"), primary_key=True),
        sa.Column("epochs", sa.BigInteger, nullable=False),  # epochs finished, all trials together
        sa.Column("state", sa.LargeBinary, nullable=False),  # the harness, env and learner, pickled
        sa.Column("saved_at", sa.DateTime(timezone=True), nullable=False),
    )


def downgrade() -> None:
    if op.get_bind().dialect.name == "postgresql":
        for table, column in WIDE:
            op.alter_column(table, column, type_=sa.Integer, existing_type=sa.BigInteger)
    op.drop_table("aba_checkpoints")
    with op.batch_alter_table("aba_runs") as batch:
        batch.drop_column("updated_at")
        batch.drop_column("status")
