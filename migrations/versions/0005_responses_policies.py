"""Response sets (what the robot says for each task) and the stored task-set policies.

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-12
"""

import sqlalchemy as sa
from alembic import op

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "response_sets",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("name", sa.String(200), nullable=False, unique=True),  # the task's name, or "explore"
        sa.Column("task_id", sa.Integer, sa.ForeignKey("tasks.id", ondelete="SET NULL"), unique=True),
        sa.Column("parent_id", sa.Integer, sa.ForeignKey("response_sets.id", ondelete="SET NULL")),
        sa.Column("origin", sa.String(16), nullable=False),  # package | import | template | transfer
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
    )
    op.create_table(
        "responses",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("set_id", sa.Integer, sa.ForeignKey("response_sets.id", ondelete="CASCADE"), nullable=False),
        sa.Column("text", sa.Text, nullable=False),
        sa.UniqueConstraint("set_id", "text", name="uq_responses_set_text"),
    )
    op.create_table(
        "policies",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("kind", sa.String(32), nullable=False),  # taskset
        sa.Column("kb_revision", sa.Integer, nullable=False),
        sa.Column("slots", sa.JSON, nullable=False),  # action i -> task id (None: free)
        sa.Column("config", sa.JSON, nullable=False),
        sa.Column("curve", sa.JSON, nullable=False),  # per training episode: return, accuracy
        sa.Column("state", sa.LargeBinary, nullable=False),  # torch state_dict
        sa.Column("updates", sa.Integer, nullable=False),  # online updates since training
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
    )


def downgrade() -> None:
    op.drop_table("policies")
    op.drop_table("responses")
    op.drop_table("response_sets")
