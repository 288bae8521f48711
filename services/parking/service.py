"""The parking service: occupancy changes in; spot, zone and panel state and guidance out.

It owns the database. Every accepted occupancy report goes through the occupancy book
(idempotent: a duplicate or stale report changes nothing); the changes it makes are
written to the history (``store.apply_events``, idempotent too) and applied to the zone
counts and the guidance engine, then published: ``SpotState`` on ``.../spot/<spot>``,
``ZoneState`` on ``.../zone/<zone>``, ``PanelState`` on ``.../panel/<panel>`` for the
panels that show a changed zone. Once a second, silent sensors turn their spots unknown
and expired holds end.

It keeps the latest track estimate of every vehicle, and answers on the bus:

- ``.../query/guidance?vehicle=V`` (or ``x=..;y=..;heading=..``): a ``GuidanceAnswer`` for the
  best free spot by driving distance, placing a hold; ``release=1`` ends the vehicle's hold;
- ``.../query/state/zones``, ``.../query/state/spots``, ``.../query/state/panels``: the
  current state as a JSON list of the same contracts.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections import Counter
from collections.abc import Callable, Sequence

import orjson
from sqlalchemy import Engine
from sqlalchemy.orm import Session

from services.bus import Bus, Query, QueryRefused, Sample
from services.parking.guidance import GuidanceEngine, PanelBoard
from services.parking.occupancy import OccupancyBook, SpotChange
from services.parking.store import SpotEvent, apply_events, load_site
from services.parking.zones import ZoneCounter
from shared.contracts import (
    ContractError,
    GuidanceAnswer,
    OccupancyReport,
    PanelState,
    SpotState,
    TrackEstimate,
    ZoneState,
    decode,
    encode,
)
from shared.keys import SiteKeys
from shared.site import Site

__all__ = ["ParkingService"]

log = logging.getLogger("parkwise.parking")


def _wall_ms() -> int:
    return time.time_ns() // 1_000_000


class ParkingService:
    """Occupancy, zone counts, panels and guidance of one site, persisted."""

    def __init__(
        self,
        site: Site,
        bus: Bus,
        engine: Engine,
        *,
        clock_ms: Callable[[], int] = _wall_ms,
    ) -> None:
        self.site = site
        self.bus = bus
        self.db = engine
        self.keys = SiteKeys(site.id)
        self.clock_ms = clock_ms
        self.book = OccupancyBook.from_site(site)
        self.zones = ZoneCounter.from_book(self.book, site_id=site.id)
        self.guidance = GuidanceEngine.from_site(site, states=self.book.states())
        self.panels = PanelBoard.from_site(site)
        self.vehicles: dict[str, TrackEstimate] = {}
        self.counters: Counter[str] = Counter()
        with Session(engine) as s, s.begin():
            load_site(s, site, clock_ms())

    # -- occupancy -------------------------------------------------------------------------

    async def on_report(self, payload: bytes) -> list[SpotChange]:
        """Apply one occupancy report; persist and publish what it changed."""
        try:
            report = decode(OccupancyReport, payload)
        except ContractError as exc:
            self.counters[f"bad_report_{exc.reason}"] += 1
            return []
        result = self.book.apply(report, self.clock_ms())
        if not result.accepted:
            self.counters[f"ignored_{result.reason}"] += 1
            return []
        await self._commit(list(result.changes))
        return list(result.changes)

    async def _commit(self, changes: Sequence[SpotChange]) -> None:
        if not changes:
            return
        events = [SpotEvent(c.spot, str(c.new), c.ts_ms, str(c.cause), c.seq) for c in changes]
        with Session(self.db) as s, s.begin():
            apply_events(s, self.site.id, events)
        self.guidance.apply_many(changes)
        touched = self.zones.apply_many(changes)
        now = self.clock_ms()
        for c in changes:
            state = SpotState.model_validate(
                {
                    "spot": c.spot,
                    "zone": c.zone,
                    "status": str(c.new),
                    "ts_ms": c.ts_ms,
                    "cause": str(c.cause),
                }
            )
            await self.bus.publish(self.keys.spot(c.spot), encode(state))
        for zone in touched:
            await self.bus.publish(self.keys.zone(zone), encode(self.zone_state(zone, now)))
        for panel in self.panels.affected(touched):
            await self.bus.publish(self.keys.panel(panel), encode(self.panel_state(panel, now)))
        self.counters["changes"] += len(changes)

    def zone_state(self, zone: str, now_ms: int) -> ZoneState:
        c = self.zones.counts(zone, now_ms)
        return ZoneState.model_validate(
            {
                "zone": zone,
                "total": c.total,
                "free": c.free,
                "occupied": c.occupied,
                "unknown": c.unknown,
                "closed": c.closed,
                "occupancy": c.occupancy,
                "status": str(c.status),
                "trend": str(c.trend),
                "ts_ms": now_ms,
            }
        )

    def panel_state(self, panel: str, now_ms: int) -> PanelState:
        d = self.panels.display(panel, self.zones)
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

    async def housekeeping(self) -> None:
        now = self.clock_ms()
        await self._commit(self.book.expire(now))
        self.guidance.expire(now)

    # -- guidance ----------------------------------------------------------------------------

    def on_track(self, payload: bytes) -> None:
        try:
            est = decode(TrackEstimate, payload)
        except ContractError:
            self.counters["bad_track"] += 1
            return
        self.vehicles[est.vehicle] = est

    async def on_guidance(self, query: Query) -> bytes:
        p = query.params
        now = self.clock_ms()
        vehicle = p.get("vehicle")
        if vehicle is None:
            raise QueryRefused(b'{"error": "vehicle is required"}')
        if p.get("release") in ("1", "true"):
            self.guidance.release(vehicle)
            return b'{"released": true}'
        if "x" in p and "y" in p:
            try:
                x, y = float(p["x"]), float(p["y"])
                heading = float(p["heading"]) if "heading" in p else None
            except ValueError as exc:
                raise QueryRefused(b'{"error": "x, y and heading must be numbers"}') from exc
            g = self.guidance.guide(vehicle, x, y, heading, now)
        elif vehicle in self.vehicles:
            g = self.guidance.guide_estimate(self.vehicles[vehicle], now)
        else:
            raise QueryRefused(b'{"error": "no track for this vehicle"}')
        if g is None:
            raise QueryRefused(b'{"error": "no free spot"}')
        frame = self.site.frame
        lat, lon = frame.to_wgs84(g.route_xy[:, 0], g.route_xy[:, 1])
        slat, slon = frame.to_wgs84(g.spot_x_m, g.spot_y_m)
        answer = GuidanceAnswer(
            vehicle=vehicle,
            spot=g.spot,
            zone=g.zone,
            spot_lat=float(slat),
            spot_lon=float(slon),
            distance_m=g.distance_m,
            eta_s=g.eta_s,
            route_latlon=tuple((float(a), float(b)) for a, b in zip(lat, lon, strict=True)),
            roads=g.roads,
            hold_expires_ms=None if g.hold is None else g.hold.expires_ms,
        )
        self.counters["guidance_answers"] += 1
        return encode(answer)

    async def on_state(self, query: Query) -> bytes:
        now = self.clock_ms()
        topic = query.key.rsplit("/", 1)[-1]
        if topic == "zones":
            items: list[object] = [
                self.zone_state(z, now).model_dump(mode="json") for z in self.zones.zone_ids
            ]
        elif topic == "panels":
            items = [
                self.panel_state(p, now).model_dump(mode="json") for p in self.panels.panel_ids
            ]
        elif topic == "spots":
            items = [
                {"spot": s, "zone": self.book.zone_of(s), "status": str(st)}
                for s, st in self.book.states().items()
            ]
        else:
            raise QueryRefused(b'{"error": "unknown state topic"}')
        return orjson.dumps(items)

    # -- serving -----------------------------------------------------------------------------

    async def run(self) -> None:
        """Serve until cancelled."""
        changes = self.bus.subscribe(self.keys.occupancy_changes())
        tracks = self.bus.subscribe(self.keys.tracks(), queue_size=65536)
        qs = [
            self.bus.declare_queryable(self.keys.guidance(), self.on_guidance),
            self.bus.declare_queryable(self.keys.state_queryable(), self.on_state),
        ]
        token = self.bus.declare_token(self.keys.alive("parking", "0"))

        async def consume_changes() -> None:
            async for sample in changes:
                try:
                    await self.on_report(bytes(sample.payload))
                except Exception:  # one bad change must not stop the service
                    self.counters["internal_errors"] += 1
                    log.exception("parking failed on a report")

        async def consume_tracks() -> None:
            sample: Sample
            async for sample in tracks:
                self.on_track(bytes(sample.payload))

        tasks = [asyncio.create_task(consume_changes()), asyncio.create_task(consume_tracks())]
        try:
            while True:
                await asyncio.sleep(1.0)
                await self.housekeeping()
        finally:
            log.info("final stats", extra=dict(self.counters))
            for t in tasks:
                t.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await t
            changes.close()
            tracks.close()
            for q in qs:
                q.close()
            token.close()
