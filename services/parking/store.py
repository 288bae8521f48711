"""The parking service's database: engine, migrations, the site loader and occupancy writes.

SQLite file by default, PostgreSQL by URL (``postgresql+psycopg://...``). Connections are
pre-pinged so that a restarted database is reconnected transparently. Every write is
idempotent: loading the same site again changes nothing but names and geometry; applying
the same occupancy event twice inserts one history row.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from alembic import command
from alembic.config import Config
from sqlalchemy import Engine, create_engine, delete, event, select
from sqlalchemy.dialects.postgresql import insert as pg_insert
from sqlalchemy.dialects.sqlite import insert as sqlite_insert
from sqlalchemy.orm import Session

from services.parking.journal import Cursor
from services.parking.models import (
    AuditRow,
    JournalCursorRow,
    OccupancyEventRow,
    PanelRow,
    SensorRow,
    SiteRow,
    SpotRow,
    TrackPointRow,
    ZoneRow,
)
from services.parking.occupancy import SpotRecord
from shared.replies import AuditEntry, HistoryPoint
from shared.site import Site

__all__ = [
    "OccupancyWrite",
    "SensorRecord",
    "SpotEvent",
    "apply_events",
    "audit_records",
    "load_site",
    "make_engine",
    "migrate",
    "prune_track_points",
    "read_cursors",
    "read_sensors",
    "record_audit",
    "spot_states",
    "track_history",
    "write_cursors",
    "write_sensors",
    "write_track_points",
]

MIGRATIONS = Path(__file__).parent / "migrations"


def make_engine(url: str, **kwargs: Any) -> Engine:
    """An engine with pre-ping; SQLite gets foreign keys on and a busy timeout."""
    if url.startswith("sqlite"):
        engine = create_engine(url, pool_pre_ping=True, connect_args={"timeout": 30}, **kwargs)

        @event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_conn: Any, _record: Any) -> None:
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA foreign_keys=ON")
            cur.execute("PRAGMA journal_mode=WAL")
            cur.close()

        return engine
    return create_engine(url, pool_pre_ping=True, **kwargs)


def migrate(engine: Engine, revision: str = "head") -> None:
    """Bring the schema to ``revision`` with the Alembic migrations."""
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    with engine.begin() as conn:
        cfg.attributes["connection"] = conn
        command.upgrade(cfg, revision)


def _upsert(
    session: Session,
    row_type: type[Any],
    rows: list[dict[str, Any]],
    keys: Sequence[str],
    update: Sequence[str],
) -> int:
    """Insert rows, updating ``update`` columns (or ignoring) on a key conflict; rows written.

    One Core statement on the table, compiled once (and cached), executed over all the rows
    on the session's connection: SQLAlchemy sends them in multi-row batches
    ("insertmanyvalues"), with RETURNING to count the rows written (a row skipped on
    conflict returns nothing; rowcount is not reliable for multi-row statements across
    drivers). Not the ORM's bulk insert, which costs two to four times as much a row for
    the same statement; the session is flushed first, as the ORM would.
    """
    if not rows:
        return 0
    dialect = session.get_bind().dialect.name
    insert = pg_insert if dialect == "postgresql" else sqlite_insert
    table = row_type.__table__
    stmt = insert(table)
    if update:
        stmt = stmt.on_conflict_do_update(
            index_elements=list(keys), set_={c: stmt.excluded[c] for c in update}
        )
    else:
        stmt = stmt.on_conflict_do_nothing(index_elements=list(keys))
    session.flush()
    return len(session.connection().execute(stmt.returning(table.c[keys[0]]), rows).all())


def load_site(session: Session, site: Site, now_ms: int | None = None) -> None:
    """Load or refresh a site; existing spots keep their status and history."""
    now_ms = int(time.time() * 1000) if now_ms is None else now_ms
    header = site.raw.get("site", {})
    _upsert(
        session,
        SiteRow,
        [
            {
                "id": site.id,
                "name": site.name,
                "origin_lat": site.frame.lat,
                "origin_lon": site.frame.lon,
                "channel": header.get("channel", {}),
                "loaded_ms": now_ms,
            }
        ],
        ["id"],
        ["name", "origin_lat", "origin_lon", "channel", "loaded_ms"],
    )
    lat_lon = {z.id: z for z in site.zones}
    _upsert(
        session,
        ZoneRow,
        [
            {
                "site_id": site.id,
                "id": z.id,
                "name": z.name,
                "polygon": [[float(x), float(y)] for x, y in z.xy],
            }
            for z in lat_lon.values()
        ],
        ["site_id", "id"],
        ["name", "polygon"],
    )
    _upsert(
        session,
        SpotRow,
        [
            {
                "site_id": site.id,
                "id": s.spot,
                "zone_id": s.zone,
                "lat": s.lat,
                "lon": s.lon,
                "status": "unknown",
                "status_ms": 0,
                "closed": False,
            }
            for s in site.sensors
        ],
        ["site_id", "id"],
        ["zone_id", "lat", "lon"],
    )
    _upsert(
        session,
        SensorRow,
        [
            {"site_id": site.id, "id": s.id, "spot_id": s.spot, "p0_dbm": s.p0_dbm}
            for s in site.sensors
        ],
        ["site_id", "id"],
        ["spot_id", "p0_dbm"],
    )
    _upsert(
        session,
        PanelRow,
        [
            {
                "site_id": site.id,
                "id": p.id,
                "name": p.name,
                "lat": float(site.frame.to_wgs84(p.x_m, p.y_m)[0]),
                "lon": float(site.frame.to_wgs84(p.x_m, p.y_m)[1]),
                "zones": [{"zone": z.zone, "arrow": z.arrow} for z in p.zones],
            }
            for p in site.panels
        ],
        ["site_id", "id"],
        ["name", "lat", "lon", "zones"],
    )


@dataclass(frozen=True)
class SpotEvent:
    """A change of a spot's status, as the occupancy core decides it."""

    spot: str
    status: str  # free | occupied | unknown | closed
    ts_ms: int
    cause: str
    seq: int | None = None


def apply_events(session: Session, site_id: str, events: Iterable[SpotEvent]) -> int:
    """Record events in the history and move each spot to its newest status; idempotent.

    Returns the number of history rows inserted (0 when every event was already there).
    """
    evs = list(events)
    if not evs:
        return 0
    inserted = _upsert(
        session,
        OccupancyEventRow,
        [
            {
                "site_id": site_id,
                "spot_id": e.spot,
                "ts_ms": e.ts_ms,
                "status": e.status,
                "cause": e.cause,
                "seq": e.seq,
            }
            for e in evs
        ],
        ["site_id", "spot_id", "ts_ms", "status"],
        [],
    )
    newest: dict[str, SpotEvent] = {}
    for e in evs:
        if e.spot not in newest or e.ts_ms >= newest[e.spot].ts_ms:
            newest[e.spot] = e
    rows = session.scalars(
        select(SpotRow).where(SpotRow.site_id == site_id, SpotRow.id.in_(list(newest)))
    ).all()
    for row in rows:
        e = newest[row.id]
        if e.ts_ms >= row.status_ms:
            row.status = e.status
            row.status_ms = e.ts_ms
            row.closed = e.status == "closed"
    return inserted


@dataclass(frozen=True)
class SensorRecord:
    """What a restart needs of a sensor: its spot's book record, and the gateway its last
    report came through."""

    record: SpotRecord
    via: str | None = None


def write_sensors(session: Session, site_id: str, records: Sequence[SensorRecord]) -> None:
    """Store the sensors' last reports (``closed`` lives on the spot, written by events)."""
    columns = ["last_seen_ms", "last_seq", "last_occupied", "battery_v", "via", "doubtful"]
    _upsert(
        session,
        SensorRow,
        [
            {
                "site_id": site_id,
                "id": s.record.sensor,
                "spot_id": s.record.spot,
                "last_seen_ms": s.record.last_ts_ms,
                "last_seq": s.record.last_seq,
                "last_occupied": s.record.occupied,
                "battery_v": s.record.battery_v,
                "via": s.via,
                "doubtful": s.record.doubtful,
            }
            for s in records
        ],
        ["site_id", "id"],
        columns,
    )


def read_sensors(session: Session, site_id: str) -> list[SensorRecord]:
    """Every sensor's stored record, with its spot's operator flag."""
    rows = session.execute(select(SpotRow.id, SpotRow.closed).where(SpotRow.site_id == site_id))
    closed = {spot: is_closed for spot, is_closed in rows.tuples()}
    return [
        SensorRecord(
            SpotRecord(
                spot=r.spot_id,
                sensor=r.id,
                closed=bool(closed.get(r.spot_id, False)),
                occupied=r.last_occupied,
                last_seq=r.last_seq,
                last_ts_ms=r.last_seen_ms,
                battery_v=r.battery_v,
                doubtful=r.doubtful,
            ),
            r.via,
        )
        for r in session.scalars(select(SensorRow).where(SensorRow.site_id == site_id))
    ]


def write_cursors(session: Session, site_id: str, cursors: Sequence[Cursor], now_ms: int) -> None:
    """Store the journal cursors (upsert)."""
    _upsert(
        session,
        JournalCursorRow,
        [
            {
                "site_id": site_id,
                "gateway": c.gateway,
                "epoch": c.epoch,
                "applied": c.applied,
                "head_seen": c.head_seen,
                "updated_ms": now_ms,
            }
            for c in cursors
        ],
        ["site_id", "gateway"],
        ["epoch", "applied", "head_seen", "updated_ms"],
    )


def read_cursors(session: Session, site_id: str) -> list[Cursor]:
    """Every stored journal cursor of the site."""
    rows = session.scalars(select(JournalCursorRow).where(JournalCursorRow.site_id == site_id))
    return [Cursor(r.gateway, r.epoch, r.applied, r.head_seen) for r in rows]


def spot_states(session: Session, site_id: str) -> dict[str, tuple[str, int]]:
    """Every spot's ``(status, status_ms)``."""
    return {
        r.id: (r.status, r.status_ms)
        for r in session.scalars(select(SpotRow).where(SpotRow.site_id == site_id))
    }


def record_audit(session: Session, site_id: str, record: AuditEntry) -> None:
    """Append an operator action to the audit trail."""
    session.add(AuditRow(site_id=site_id, **record.model_dump(exclude={"v"})))


def audit_records(
    session: Session, site_id: str, *, since_ms: int = 0, limit: int = 500
) -> list[AuditEntry]:
    """The newest operator actions since ``since_ms``, newest first."""
    rows = session.scalars(
        select(AuditRow)
        .where(AuditRow.site_id == site_id, AuditRow.ts_ms >= since_ms)
        .order_by(AuditRow.ts_ms.desc(), AuditRow.id.desc())
        .limit(limit)
    )
    return [AuditEntry.model_validate(r, from_attributes=True) for r in rows]


def write_track_points(session: Session, site_id: str, points: Sequence[HistoryPoint]) -> int:
    """Insert history points (a point already there is skipped); rows written."""
    return _upsert(
        session,
        TrackPointRow,
        [{"site_id": site_id, **p.model_dump(exclude={"v"})} for p in points],
        ["site_id", "vehicle", "ts_ms"],
        [],
    )


def track_history(
    session: Session,
    site_id: str,
    vehicle: str,
    since_ms: int,
    until_ms: int,
    limit: int = 10_000,
) -> list[HistoryPoint]:
    """A vehicle's points in ``[since_ms, until_ms]``, oldest first (at most ``limit``)."""
    rows = session.scalars(
        select(TrackPointRow)
        .where(
            TrackPointRow.site_id == site_id,
            TrackPointRow.vehicle == vehicle,
            TrackPointRow.ts_ms >= since_ms,
            TrackPointRow.ts_ms <= until_ms,
        )
        .order_by(TrackPointRow.ts_ms)
        .limit(limit)
    )
    return [HistoryPoint.model_validate(r, from_attributes=True) for r in rows]


def prune_track_points(session: Session, site_id: str, before_ms: int) -> int:
    """Delete history points older than ``before_ms``; rows deleted."""
    result = session.execute(
        delete(TrackPointRow).where(
            TrackPointRow.site_id == site_id, TrackPointRow.ts_ms < before_ms
        )
    )
    return int(getattr(result, "rowcount", 0) or 0)


@dataclass
class OccupancyWrite:
    """What a batch of journal entries leaves to write: the history rows, the sensors' last
    reports and the cursors, in one transaction; later batches merge into it while it waits
    (events appended, the newest record of each sensor and cursor kept)."""

    site_id: str
    events: list[SpotEvent]
    sensors: dict[str, SensorRecord]
    cursors: dict[str, Cursor]  # copies, as they were when the batch was applied
    now_ms: int

    def merge(self, later: object) -> bool:
        if not isinstance(later, OccupancyWrite) or later.site_id != self.site_id:
            return False
        self.events.extend(later.events)
        self.sensors.update(later.sensors)
        self.cursors.update(later.cursors)
        self.now_ms = later.now_ms
        return True

    def __call__(self, session: Session) -> None:
        apply_events(session, self.site_id, self.events)
        write_sensors(session, self.site_id, list(self.sensors.values()))
        write_cursors(session, self.site_id, list(self.cursors.values()), self.now_ms)
