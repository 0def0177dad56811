"""`capa adapt` runs: one row per run (where it is in its stream), one per observation it
handled, and the unfamiliar observations it keeps as open candidates.

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-12
"""

import sqlalchemy as sa
from alembic import op

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "adapt_runs",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("source", sa.Text, nullable=False),
        sa.Column("source_hash", sa.String(64), nullable=False, index=True),
        sa.Column("position", sa.Integer, nullable=False),  # observations handled so far
        sa.Column("total", sa.Integer),
        sa.Column("status", sa.String(16), nullable=False),  # running | done
        sa.Column("config", sa.JSON, nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
    )
    op.create_table(
        "adapt_steps",
        sa.Column("run_id", sa.Integer, sa.ForeignKey("adapt_runs.id", ondelete="CASCADE"), primary_key=True),
        sa.Column("seq", sa.Integer, primary_key=True),
        sa.Column("observation_id", sa.Integer, sa.ForeignKey("observations.id", ondelete="SET NULL")),
        sa.Column("label", sa.String(200)),
        sa.Column("kind", sa.String(16)),  # the stream's ground truth: known | similar | unfamiliar
        sa.Column("truth", sa.String(16)),  # against the AKB as it is then: known | similar | unfamiliar | novel
        sa.Column("truth_similar_to", sa.String(200)),
        sa.Column("decision", sa.String(16), nullable=False),
        sa.Column("similarity", sa.Float, nullable=False),
        sa.Column("nearest_task", sa.String(200)),
        sa.Column("action", sa.String(16), nullable=False),  # act | transfer | explore
        sa.Column("chosen_set", sa.String(200), nullable=False),
        sa.Column("response", sa.Text, nullable=False),
        sa.Column("counted_task", sa.String(200)),  # where its keywords went (after feedback)
        sa.Column("new_task", sa.String(200)),  # a task this observation created
        sa.Column("reward", sa.Float),
        sa.Column("detection_correct", sa.Boolean),
        sa.Column("adaptation_correct", sa.Boolean),
        sqlite_with_rowid=False,
    )
    op.create_table(
        "adapt_candidates",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("run_id", sa.Integer, sa.ForeignKey("adapt_runs.id", ondelete="CASCADE"), nullable=False),
        sa.Column("seq", sa.Integer, nullable=False),
        sa.Column("keywords", sa.JSON, nullable=False),  # normalised word -> count
        sa.Column("label", sa.String(200)),
        sa.Column("task_id", sa.Integer, sa.ForeignKey("tasks.id", ondelete="SET NULL")),  # once promoted
    )


def downgrade() -> None:
    op.drop_table("adapt_candidates")
    op.drop_table("adapt_steps")
    op.drop_table("adapt_runs")
