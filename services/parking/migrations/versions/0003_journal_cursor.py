"""What a restart needs to go on exactly: each sensor's last accepted report, and where
each gateway's occupancy journal has been applied up to.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-13
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

from services.parking.migrations.columns import ID

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("sensor") as batch:
        batch.add_column(sa.Column("last_occupied", sa.Boolean(), nullable=True))
        batch.add_column(sa.Column("via", ID, nullable=True))
        batch.add_column(
            sa.Column("doubtful", sa.Boolean(), nullable=False, server_default=sa.false())
        )
    op.create_table(
        "journal_cursor",
        sa.Column("site_id", ID, primary_key=True),
        sa.Column("gateway", ID, primary_key=True),
        sa.Column("epoch", sa.BigInteger(), nullable=False),
        sa.Column("applied", sa.BigInteger(), nullable=False),
        sa.Column("head_seen", sa.BigInteger(), nullable=False),
        sa.Column("updated_ms", sa.BigInteger(), nullable=False),
    )


def downgrade() -> None:
    op.drop_table("journal_cursor")
    with op.batch_alter_table("sensor") as batch:
        batch.drop_column("doubtful")
        batch.drop_column("via")
        batch.drop_column("last_occupied")
