"""Clips: one row per ingested file and pipeline, done or failed; observations point to theirs.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-12
"""

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "clips",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("path", sa.Text, nullable=False),
        sa.Column("content_hash", sa.String(64), nullable=False),
        sa.Column("pipeline", sa.String(64), nullable=False),
        sa.Column("label", sa.String(200)),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("error", sa.Text),
        sa.Column("frames", sa.Integer, nullable=False),
        sa.Column("vision", sa.String(200), nullable=False),
        sa.Column("text", sa.String(200), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        sa.UniqueConstraint("content_hash", "pipeline", name="uq_clips_content_pipeline"),
    )
    with op.batch_alter_table("observations") as batch:
        batch.add_column(sa.Column("clip_id", sa.Integer, nullable=True))
        batch.create_foreign_key("fk_observations_clip_id", "clips", ["clip_id"], ["id"], ondelete="CASCADE")
        batch.create_index("ix_observations_clip_id", ["clip_id"])


def downgrade() -> None:
    with op.batch_alter_table("observations") as batch:
        batch.drop_index("ix_observations_clip_id")
        batch.drop_constraint("fk_observations_clip_id", type_="foreignkey")
        batch.drop_column("clip_id")
    op.drop_table("clips")
