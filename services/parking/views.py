"""What parking publishes and answers, mapped from its core: the state contracts of spots,
zones and panels, and the items of the state topics. Pure: no bus, no database."""

from __future__ import annotations

from services.parking.occupancy import OccupancyBook, SensorHealth, SpotChange
from services.parking.panels import PanelBoard
from services.parking.zones import ZoneCounter, ZoneCounts
from shared.contracts import PanelState, SpotState, ZoneState
from shared.replies import SensorItem, SiteSummary, SpotItem

__all__ = ["panel_state", "sensor_item", "site_item", "spot_item", "spot_state", "zone_state"]


def spot_state(change: SpotChange) -> SpotState:
    """The ``SpotState`` a spot change publishes."""
    return SpotState.model_validate(
        {
            "spot": change.spot,
            "zone": change.zone,
            "status": str(change.new),
            "ts_ms": change.ts_ms,
            "cause": str(change.cause),
        }
    )


def _counts(c: ZoneCounts) -> dict[str, object]:
    """The counts, status and trend of a zone or of the site, as the contracts name them."""
    return {
        "total": c.total,
        "free": c.free,
        "occupied": c.occupied,
        "unknown": c.unknown,
        "closed": c.closed,
        "occupancy": c.occupancy,
        "status": str(c.status),
        "trend": str(c.trend),
    }


def zone_state(zones: ZoneCounter, zone: str, now_ms: int) -> ZoneState:
    """A zone's counts, status and trend now."""
    c = zones.counts(zone, now_ms)
    return ZoneState.model_validate(
        {
            "zone": zone,
            **_counts(c),
            "ts_ms": now_ms,
        }
    )


def panel_state(panels: PanelBoard, zones: ZoneCounter, panel: str, now_ms: int) -> PanelState:
    """What a panel shows now."""
    d = panels.display(panel, zones)
    return PanelState.model_validate(
        {
            "panel": d.panel,
            "name": d.name,
            "ts_ms": now_ms,
            "lines": [
                {"zone": ln.zone, "arrow": ln.arrow, "free": ln.free, "status": str(ln.status)}
                for ln in d.lines
            ],
        }
    )


def spot_item(book: OccupancyBook, spot: str, status: str, ts_ms: int | None) -> SpotItem:
    """A spot as the ``spots`` topic lists it."""
    return SpotItem.model_validate(
        {"spot": spot, "zone": book.zone_of(spot), "status": status, "ts_ms": ts_ms}
    )


def sensor_item(h: SensorHealth, low_battery_v: float) -> SensorItem:
    """A sensor's health as the ``sensors`` topic lists it."""
    low = h.battery_v is not None and h.battery_v < low_battery_v
    return SensorItem(
        sensor=h.sensor,
        spot=h.spot,
        last_seq=h.last_seq,
        last_seen_ms=h.last_ts_ms,
        battery_v=h.battery_v,
        low_battery=low,
        silent=h.silent,
        reports=h.reports,
        duplicates=h.duplicates,
        stale=h.stale,
        missed=h.missed,
        restarts=h.restarts,
    )


def site_item(
    zones: ZoneCounter, site: str, name: str, now_ms: int, *, vehicles: int, holds: int
) -> SiteSummary:
    """The site-wide counts as the ``site`` topic gives them."""
    c = zones.site(now_ms)
    return SiteSummary.model_validate(
        {
            "site": site,
            "name": name,
            **_counts(c),
            "ts_ms": now_ms,
            "vehicles": vehicles,
            "holds": holds,
        }
    )
