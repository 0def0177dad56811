"""Who runs an ABA run, and how often its heartbeat beats.

A run `running` is taken over only once its heartbeat is stale - by the run's own interval
(`heartbeat_seconds`), not the resumer's: a resumer asking for 0.2 s took a run over whose
heartbeat beat every 4 s. `owner` is the process that claimed it: every block it stores
checks that it still owns the run, so a process whose run was taken over stops instead of
writing over the new owner's blocks (and setting a finished run back to `running`). Runs
stored before this revision have neither: their staleness falls back to the resumer's.

Revision ID: 0011
Revises: 0010
Create Date: 2026-12-18
"""

import sqlalchemy as sa
from alembic import op

revision = "0011"
down_revision = "0010"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.add_column("aba_runs", sa.Column("owner", sa.String(32)))
    op.add_column("aba_runs", sa.Column("heartbeat_seconds", sa.Float))


def downgrade() -> None:
    with op.batch_alter_table("aba_runs") as batch:
        batch.drop_column("heartbeat_seconds")
        batch.drop_column("owner")
