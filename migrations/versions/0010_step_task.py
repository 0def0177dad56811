"""Which task an adapt step's observation was counted into, by id.

`adapt_steps.counted_task` keeps the name the step showed; a made task may be renamed by
feedback or merged back into a known one later, so `kb tasks` counts what adapt assigned by
`counted_task_id` (moved on a merge, cleared on a delete) and, for pooled observations, by
their candidate's task. A plain integer, for the reason migration 0008 gives.

Revision ID: 0010
Revises: 0009
Create Date: 2026-12-18
"""

import sqlalchemy as sa
from alembic import op

revision = "0010"
down_revision = "0009"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.add_column("adapt_steps", sa.Column("counted_task_id", sa.Integer))
    # Steps stored before this revision: their task by the name they showed, where it still exists.
    op.execute(
        "UPDATE adapt_steps SET counted_task_id = "
        "(SELECT tasks.id FROM tasks WHERE tasks.name = adapt_steps.counted_task)"
    )


def downgrade() -> None:
    with op.batch_alter_table("adapt_steps") as batch:
        batch.drop_column("counted_task_id")
