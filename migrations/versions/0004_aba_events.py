"""ABA runs: the step each trial's phase began, and the learner's events (alarms, decisions),
so the report can measure detection delays and false alarms.

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-12
"""

import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    # Plain ADD COLUMN, never a batch rebuild: rebuilding aba_runs drops it, and with foreign
    # keys on that cascades to every stored phase and epoch.
    op.add_column("aba_runs", sa.Column("reports_events", sa.Boolean, nullable=False, server_default=sa.false()))
    op.add_column("aba_phases", sa.Column("start_step", sa.BigInteger))  # None: the phase never began
    op.create_table(
        "aba_events",
        sa.Column("run_id", sa.Integer, sa.ForeignKey("aba_runs.id", ondelete="CASCADE"), primary_key=True),
        sa.Column("trial", sa.Integer, primary_key=True),
        sa.Column("seq", sa.Integer, primary_key=True),
        sa.Column("step", sa.BigInteger, nullable=False),
        sa.Column("kind", sa.String(16), nullable=False),
        sa.Column("detail", sa.JSON, nullable=False),
        sqlite_with_rowid=False,
    )


def downgrade() -> None:
    op.drop_table("aba_events")
    with op.batch_alter_table("aba_phases") as batch:
        batch.drop_column("start_step")
    with op.batch_alter_table("aba_runs") as batch:
        batch.drop_column("reports_events")
