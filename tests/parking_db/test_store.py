"""The parking database on SQLite and PostgreSQL: migrations, site loading, occupancy writes."""

from __future__ import annotations

from pathlib import Path

from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from sqlalchemy import Engine, func, inspect, select
from sqlalchemy.orm import Session

from services.parking.models import Base, OccupancyEventRow, SensorRow, SpotRow, ZoneRow
from services.parking.store import SpotEvent, apply_events, load_site, spot_states
from shared.site import load_site as read_site

ROOT = Path(__file__).resolve().parents[2]
UAB = read_site(ROOT / "deploy" / "sites" / "uab-campus.geojson")


def test_migrations_build_exactly_the_models(engine: Engine) -> None:
    names = set(inspect(engine).get_table_names())
    assert {"site", "zone", "spot", "sensor", "occupancy_event", "panel", "hold"} <= names
    with engine.connect() as conn:
        diff = compare_metadata(MigrationContext.configure(conn), Base.metadata)
    assert diff == []


def _count(session: Session, row: type) -> int:
    return int(session.scalar(select(func.count()).select_from(row)) or 0)


def test_loading_a_site_is_idempotent_and_keeps_status(engine: Engine) -> None:
    with Session(engine) as s, s.begin():
        load_site(s, UAB, now_ms=1)
    with Session(engine) as s, s.begin():
        apply_events(s, UAB.id, [SpotEvent("A01", "occupied", 1000, "sensor", 1)])
    with Session(engine) as s, s.begin():
        load_site(s, UAB, now_ms=2)
    with Session(engine) as s:
        assert _count(s, SpotRow) == 20 and _count(s, SensorRow) == 20 and _count(s, ZoneRow) == 2
        assert spot_states(s, UAB.id)["A01"] == ("occupied", 1000)
        assert spot_states(s, UAB.id)["A02"] == ("unknown", 0)


def test_applying_events_twice_changes_nothing(engine: Engine) -> None:
    with Session(engine) as s, s.begin():
        load_site(s, UAB)
    events = [
        SpotEvent("A01", "occupied", 1000, "sensor", 1),
        SpotEvent("A01", "free", 5000, "sensor", 2),
        SpotEvent("B03", "closed", 3000, "operator"),
        SpotEvent("A02", "unknown", 4000, "silent"),
    ]
    with Session(engine) as s, s.begin():
        assert apply_events(s, UAB.id, events) == 4
    with Session(engine) as s, s.begin():
        assert apply_events(s, UAB.id, events) == 0
        # an older event arriving late goes into the history but does not roll the spot back
        assert apply_events(s, UAB.id, [SpotEvent("A01", "occupied", 2000, "sensor", 9)]) == 1
    with Session(engine) as s:
        st = spot_states(s, UAB.id)
        assert st["A01"] == ("free", 5000)
        assert st["B03"] == ("closed", 3000) and st["A02"] == ("unknown", 4000)
        assert s.scalar(select(SpotRow.closed).where(SpotRow.id == "B03")) is True
        assert _count(s, OccupancyEventRow) == 5
