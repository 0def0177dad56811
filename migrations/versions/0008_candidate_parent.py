"""Provisional tasks: an adapt candidate may be derived from a known task.

`capa adapt` keeps a `similar` observation as a candidate of a new task derived from its
nearest known task (`parent_id`), as it keeps `unfamiliar` ones (parent NULL); enough alike
candidates become a task. A plain integer, not a foreign key: SQLite adds a column with a
REFERENCES clause only through a table rebuild, and a parent deleted later only means the
group has no parent to merge back into (the code checks).

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-16
"""

import sqlalchemy as sa
from alembic import op

revision = "0008"
down_revision = "0007"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.add_column("adapt_candidates", sa.Column("parent_id", sa.Integer))


def downgrade() -> None:
    with op.batch_alter_table("adapt_candidates") as batch:
        batch.drop_column("parent_id")
