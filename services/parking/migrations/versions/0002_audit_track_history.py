"""Operator audit records and sampled vehicle track history.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-13
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

from services.parking.migrations.columns import ID

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "audit",
        sa.Column("id", sa.Integer(), primary_key=True, autoincrement=True),
        sa.Column("site_id", ID, nullable=False),
        sa.Column("ts_ms", sa.BigInteger(), nullable=False),
        sa.Column("actor", sa.String(128), nullable=False),
        sa.Column("action", sa.String(32), nullable=False),
        sa.Column("target", ID, nullable=False),
        sa.Column("reason", sa.String(500), nullable=False),
        sa.Column("result", sa.String(32), nullable=False),
    )
    op.create_index("ix_audit_site_time", "audit", ["site_id", "ts_ms"])
    op.create_table(
        "track_point",
        sa.Column("id", sa.Integer(), primary_key=True, autoincrement=True),
        sa.Column("site_id", ID, nullable=False),
        sa.Column("vehicle", ID, nullable=False),
        sa.Column("ts_ms", sa.BigInteger(), nullable=False),
        sa.Column("lat", sa.Float(), nullable=False),
        sa.Column("lon", sa.Float(), nullable=False),
        sa.Column("x_m", sa.Float(), nullable=False),
        sa.Column("y_m", sa.Float(), nullable=False),
        sa.Column("speed_mps", sa.Float(), nullable=False),
        sa.Column("heading_deg", sa.Float(), nullable=False),
        sa.Column("radius_m", sa.Float(), nullable=False),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("road", ID, nullable=True),
        sa.UniqueConstraint("site_id", "vehicle", "ts_ms", name="uq_track_point"),
    )
    op.create_index("ix_track_point_vehicle_time", "track_point", ["site_id", "vehicle", "ts_ms"])
    op.create_index("ix_track_point_time", "track_point", ["site_id", "ts_ms"])


def downgrade() -> None:
    op.drop_index("ix_track_point_time", table_name="track_point")
    op.drop_index("ix_track_point_vehicle_time", table_name="track_point")
    op.drop_table("track_point")
    op.drop_index("ix_audit_site_time", table_name="audit")
    op.drop_table("audit")
