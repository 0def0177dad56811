"""ABA runs: one row per run, per trial and phase, and per epoch.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-12
"""

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "aba_runs",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("learner", sa.String(32), nullable=False),
        sa.Column("condition", sa.String(16), nullable=False),
        sa.Column("trials", sa.Integer, nullable=False),
        sa.Column("seed", sa.Integer, nullable=False),
        sa.Column("config", sa.JSON, nullable=False),
        sa.Column("learner_config", sa.JSON, nullable=False),
        sa.Column("versions", sa.JSON, nullable=False),
        sa.Column("seconds", sa.Float, nullable=False),
        sa.Column("steps", sa.BigInteger, nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
    )
    op.create_table(
        "aba_phases",
        sa.Column("run_id", sa.Integer, sa.ForeignKey("aba_runs.id", ondelete="CASCADE"), primary_key=True),
        sa.Column("trial", sa.Integer, primary_key=True),
        sa.Column("phase", sa.String(4), primary_key=True),
        sa.Column("epochs", sa.Integer, nullable=False),
        sa.Column("epochs_to_success", sa.Integer),
        sqlite_with_rowid=False,
    )
    op.create_table(
        "aba_epochs",
        sa.Column("run_id", sa.Integer, sa.ForeignKey("aba_runs.id", ondelete="CASCADE"), primary_key=True),
        sa.Column("trial", sa.Integer, primary_key=True),
        sa.Column("phase", sa.String(4), primary_key=True),
        sa.Column("epoch", sa.Integer, primary_key=True),
        sa.Column("steps", sa.Integer, nullable=False),
        sa.Column("return", sa.Float, nullable=False),
        sqlite_with_rowid=False,
    )


def downgrade() -> None:
    op.drop_table("aba_epochs")
    op.drop_table("aba_phases")
    op.drop_table("aba_runs")
