"""The parking tables: site, zone, spot, sensor, occupancy_event, panel, hold.

Revision ID: 0001
Revises:
Create Date: 2026-12-12
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

from services.parking.migrations.columns import ID, site_item_key

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "site",
        sa.Column("id", ID, primary_key=True),
        sa.Column("name", sa.String(200), nullable=False),
        sa.Column("origin_lat", sa.Float(), nullable=False),
        sa.Column("origin_lon", sa.Float(), nullable=False),
        sa.Column("channel", sa.JSON(), nullable=False),
        sa.Column("loaded_ms", sa.BigInteger(), nullable=False),
    )
    op.create_table(
        "zone",
        *site_item_key(),
        sa.Column("name", sa.String(200), nullable=False),
        sa.Column("polygon", sa.JSON(), nullable=False),
    )
    op.create_table(
        "spot",
        *site_item_key(),
        sa.Column("zone_id", ID, nullable=False),
        sa.Column("lat", sa.Float(), nullable=False),
        sa.Column("lon", sa.Float(), nullable=False),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("status_ms", sa.BigInteger(), nullable=False),
        sa.Column("closed", sa.Boolean(), nullable=False),
        sa.ForeignKeyConstraint(["site_id", "zone_id"], ["zone.site_id", "zone.id"]),
    )
    op.create_index("ix_spot_zone", "spot", ["site_id", "zone_id"])
    op.create_table(
        "sensor",
        *site_item_key(),
        sa.Column("spot_id", ID, nullable=False),
        sa.Column("p0_dbm", sa.Float(), nullable=True),
        sa.Column("last_seen_ms", sa.BigInteger(), nullable=True),
        sa.Column("last_seq", sa.BigInteger(), nullable=True),
        sa.Column("battery_v", sa.Float(), nullable=True),
        sa.ForeignKeyConstraint(["site_id", "spot_id"], ["spot.site_id", "spot.id"]),
        sa.UniqueConstraint("site_id", "spot_id", name="uq_sensor_spot"),
    )
    op.create_table(
        "occupancy_event",
        sa.Column("id", sa.Integer(), primary_key=True, autoincrement=True),
        sa.Column("site_id", ID, nullable=False),
        sa.Column("spot_id", ID, nullable=False),
        sa.Column("ts_ms", sa.BigInteger(), nullable=False),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("cause", sa.String(32), nullable=False),
        sa.Column("seq", sa.BigInteger(), nullable=True),
        sa.ForeignKeyConstraint(["site_id", "spot_id"], ["spot.site_id", "spot.id"]),
        sa.UniqueConstraint("site_id", "spot_id", "ts_ms", "status", name="uq_event"),
    )
    op.create_index("ix_event_spot_time", "occupancy_event", ["site_id", "spot_id", "ts_ms"])
    op.create_table(
        "panel",
        *site_item_key(),
        sa.Column("name", sa.String(200), nullable=False),
        sa.Column("lat", sa.Float(), nullable=False),
        sa.Column("lon", sa.Float(), nullable=False),
        sa.Column("zones", sa.JSON(), nullable=False),
    )
    op.create_table(
        "hold",
        sa.Column("site_id", ID, primary_key=True),
        sa.Column("spot_id", ID, primary_key=True),
        sa.Column("vehicle", ID, nullable=False),
        sa.Column("expires_ms", sa.BigInteger(), nullable=False),
        sa.ForeignKeyConstraint(["site_id", "spot_id"], ["spot.site_id", "spot.id"]),
    )
    op.create_index("ix_hold_vehicle", "hold", ["vehicle"])


def downgrade() -> None:
    op.drop_index("ix_hold_vehicle", "hold")
    op.drop_table("hold")
    op.drop_table("panel")
    op.drop_index("ix_event_spot_time", "occupancy_event")
    op.drop_table("occupancy_event")
    op.drop_table("sensor")
    op.drop_index("ix_spot_zone", "spot")
    op.drop_table("spot")
    op.drop_table("zone")
    op.drop_table("site")
