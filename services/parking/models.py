"""The parking service's tables (SQLAlchemy 2, typed): the one place they are defined.

site -< zone -< spot -- sensor; site -< panel; spot -< occupancy_event (history); spot -- hold;
audit (operator actions); track_point (sampled vehicle positions, kept for a retention time);
journal_cursor (how far each gateway's occupancy journal has been applied).
Times are UTC epoch milliseconds (``*_ms``), as on the wire. The schema is created by the
Alembic migrations in ``services/parking/migrations``, never by ``create_all`` in production.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    Float,
    ForeignKey,
    ForeignKeyConstraint,
    Index,
    Integer,
    String,
    UniqueConstraint,
    false,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

__all__ = [
    "AuditRow",
    "Base",
    "HoldRow",
    "JournalCursorRow",
    "OccupancyEventRow",
    "PanelRow",
    "SensorRow",
    "SiteRow",
    "SpotRow",
    "TrackPointRow",
    "ZoneRow",
]

ID = String(64)


class Base(DeclarativeBase):
    """Declarative base of the parking tables."""


class _SiteItem:
    """The primary key of an item of a site: the site (its items go with it), then the id;
    the first columns of its table."""

    site_id: Mapped[str] = mapped_column(
        ID, ForeignKey("site.id", ondelete="CASCADE"), primary_key=True, sort_order=-2
    )
    id: Mapped[str] = mapped_column(ID, primary_key=True, sort_order=-1)


class SiteRow(Base):
    __tablename__ = "site"
    id: Mapped[str] = mapped_column(ID, primary_key=True)
    name: Mapped[str] = mapped_column(String(200))
    origin_lat: Mapped[float] = mapped_column(Float)
    origin_lon: Mapped[float] = mapped_column(Float)
    channel: Mapped[dict[str, Any]] = mapped_column(JSON)
    loaded_ms: Mapped[int] = mapped_column(BigInteger)


class ZoneRow(_SiteItem, Base):
    __tablename__ = "zone"
    name: Mapped[str] = mapped_column(String(200))
    polygon: Mapped[list[list[float]]] = mapped_column(JSON)


class SpotRow(_SiteItem, Base):
    __tablename__ = "spot"
    __table_args__ = (
        ForeignKeyConstraint(["site_id", "zone_id"], ["zone.site_id", "zone.id"]),
        Index("ix_spot_zone", "site_id", "zone_id"),
    )
    zone_id: Mapped[str] = mapped_column(ID)
    lat: Mapped[float] = mapped_column(Float)
    lon: Mapped[float] = mapped_column(Float)
    status: Mapped[str] = mapped_column(String(16), default="unknown")
    status_ms: Mapped[int] = mapped_column(BigInteger, default=0)
    closed: Mapped[bool] = mapped_column(Boolean, default=False)


class SensorRow(_SiteItem, Base):
    __tablename__ = "sensor"
    __table_args__ = (
        ForeignKeyConstraint(["site_id", "spot_id"], ["spot.site_id", "spot.id"]),
        UniqueConstraint("site_id", "spot_id", name="uq_sensor_spot"),
    )
    spot_id: Mapped[str] = mapped_column(ID)
    p0_dbm: Mapped[float | None] = mapped_column(Float, nullable=True)
    last_seen_ms: Mapped[int | None] = mapped_column(BigInteger, nullable=True)
    last_seq: Mapped[int | None] = mapped_column(BigInteger, nullable=True)
    battery_v: Mapped[float | None] = mapped_column(Float, nullable=True)
    last_occupied: Mapped[bool | None] = mapped_column(Boolean, nullable=True)
    via: Mapped[str | None] = mapped_column(ID, nullable=True)  # gateway of the last report
    doubtful: Mapped[bool] = mapped_column(Boolean, default=False, server_default=false())


class JournalCursorRow(Base):
    """Where a gateway's occupancy journal has been applied up to."""

    __tablename__ = "journal_cursor"
    site_id: Mapped[str] = mapped_column(ID, primary_key=True)
    gateway: Mapped[str] = mapped_column(ID, primary_key=True)
    epoch: Mapped[int] = mapped_column(BigInteger)
    applied: Mapped[int] = mapped_column(BigInteger)
    head_seen: Mapped[int] = mapped_column(BigInteger)
    updated_ms: Mapped[int] = mapped_column(BigInteger)


class OccupancyEventRow(Base):
    """One change of a spot's status; (site, spot, ts_ms, status) makes re-applying a no-op."""

    __tablename__ = "occupancy_event"
    __table_args__ = (
        ForeignKeyConstraint(["site_id", "spot_id"], ["spot.site_id", "spot.id"]),
        UniqueConstraint("site_id", "spot_id", "ts_ms", "status", name="uq_event"),
        Index("ix_event_spot_time", "site_id", "spot_id", "ts_ms"),
    )
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    site_id: Mapped[str] = mapped_column(ID)
    spot_id: Mapped[str] = mapped_column(ID)
    ts_ms: Mapped[int] = mapped_column(BigInteger)
    status: Mapped[str] = mapped_column(String(16))
    cause: Mapped[str] = mapped_column(String(32))
    seq: Mapped[int | None] = mapped_column(BigInteger, nullable=True)


class PanelRow(_SiteItem, Base):
    __tablename__ = "panel"
    name: Mapped[str] = mapped_column(String(200))
    lat: Mapped[float] = mapped_column(Float)
    lon: Mapped[float] = mapped_column(Float)
    zones: Mapped[list[dict[str, str]]] = mapped_column(JSON)


class HoldRow(Base):
    """A spot held for a guided vehicle until ``expires_ms``."""

    __tablename__ = "hold"
    __table_args__ = (ForeignKeyConstraint(["site_id", "spot_id"], ["spot.site_id", "spot.id"]),)
    site_id: Mapped[str] = mapped_column(ID, primary_key=True)
    spot_id: Mapped[str] = mapped_column(ID, primary_key=True)
    vehicle: Mapped[str] = mapped_column(ID, index=True)
    expires_ms: Mapped[int] = mapped_column(BigInteger)


class AuditRow(Base):
    """One operator action (close or reopen a spot): who, when, what, why, and the outcome."""

    __tablename__ = "audit"
    __table_args__ = (Index("ix_audit_site_time", "site_id", "ts_ms"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    site_id: Mapped[str] = mapped_column(ID)
    ts_ms: Mapped[int] = mapped_column(BigInteger)
    actor: Mapped[str] = mapped_column(String(128))
    action: Mapped[str] = mapped_column(String(32))
    target: Mapped[str] = mapped_column(ID)
    reason: Mapped[str] = mapped_column(String(500))
    result: Mapped[str] = mapped_column(String(32))


class TrackPointRow(Base):
    """A vehicle's estimated position at one time (sampled from its track estimates)."""

    __tablename__ = "track_point"
    __table_args__ = (
        UniqueConstraint("site_id", "vehicle", "ts_ms", name="uq_track_point"),
        Index("ix_track_point_vehicle_time", "site_id", "vehicle", "ts_ms"),
        Index("ix_track_point_time", "site_id", "ts_ms"),
    )
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    site_id: Mapped[str] = mapped_column(ID)
    vehicle: Mapped[str] = mapped_column(ID)
    ts_ms: Mapped[int] = mapped_column(BigInteger)
    lat: Mapped[float] = mapped_column(Float)
    lon: Mapped[float] = mapped_column(Float)
    x_m: Mapped[float] = mapped_column(Float)
    y_m: Mapped[float] = mapped_column(Float)
    speed_mps: Mapped[float] = mapped_column(Float)
    heading_deg: Mapped[float] = mapped_column(Float)
    radius_m: Mapped[float] = mapped_column(Float)
    status: Mapped[str] = mapped_column(String(16))
    road: Mapped[str | None] = mapped_column(ID, nullable=True)
