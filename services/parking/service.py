"""The parking service: occupancy changes in; spot, zone and panel state and guidance out.

It owns the database. Accepted occupancy reports come from the gateways' journals
(``OccupancyEntry``, numbered per gateway run): a ``JournalFollower`` keeps, per gateway, the
number up to which every entry has been applied, drops what was applied already, and asks
the gateway's journal for what a gap (a jump in the numbers, or a heartbeat head beyond
them) shows was missed; a gap that cannot be recovered turns the spots of the sensors last
heard through that gateway unknown until their next report. Each report then goes through
the occupancy book (idempotent: a duplicate or stale report changes nothing); the changes
it makes are applied to the zone counts and the guidance engine and published at once:
``SpotState`` on ``.../spot/<spot>``, ``ZoneState`` on ``.../zone/<zone>``, ``PanelState``
on ``.../panel/<panel>`` for the panels that show a changed zone.

Writes go through a write-behind queue (``DbWriter``): the history rows, the sensors' last
reports and the journal cursors of a batch are written in one transaction, so the database
never holds a cursor ahead of the changes it covers; when the database is unreachable the
writer keeps what it holds and retries with backoff until it is back. After a crash the
service restores the book from the database and recovers from the gateways' journals what
came after the stored cursors: every accepted change ends up in the history exactly once.
Once a second, silent sensors turn their spots unknown and expired holds end.

It keeps the latest track estimate of every vehicle and a sampled history of each (one
point per ``history_interval_ms``, kept ``history_retention_ms``), and answers on the bus:

- ``.../query/guidance?vehicle=V`` (or ``x=..;y=..;heading=..``): a ``GuidanceAnswer`` for the
  best free spot by driving distance, placing a hold; ``release=1`` ends the vehicle's hold;
- ``.../query/operator?action=close|reopen;spot=S;actor=A;reason=R``: an operator action,
  recorded in the audit trail whatever its outcome;
- ``.../query/state/<topic>[/<item>]``, the current state as JSON: ``zones``, ``spots``,
  ``panels`` (lists of the state contracts), ``sensors`` (health), ``vehicles`` (latest
  estimates), ``history?vehicle=V;since_ms=..;until_ms=..``, ``audit?since_ms=..;limit=..``,
  ``site`` (the site-wide counts) and ``journal`` (the cursors, recovery counters and the
  database writer's backlog). An item narrows a list to one entry.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections import Counter
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import replace
from typing import Literal, TypeVar

import orjson
from sqlalchemy import Engine
from sqlalchemy.orm import Session

from services.parking.guidance import GuidanceEngine
from services.parking.journal import Cursor, Decision, JournalFollower
from services.parking.occupancy import OccupancyBook, SpotChange, SpotState
from services.parking.panels import PanelBoard
from services.parking.settings import ParkingSettings
from services.parking.state import TOPICS, StateQuery, StateTopic, refused
from services.parking.store import (
    OccupancyWrite,
    SensorRecord,
    SpotEvent,
    load_site,
    prune_track_points,
    read_cursors,
    read_sensors,
    record_audit,
    spot_states,
    write_track_points,
)
from services.parking.vehicles import VehicleBook
from services.parking.views import panel_state, spot_state, zone_state
from services.parking.writer import DbWriter
from services.parking.zones import ZoneCounter
from services.runtime.bus import Bus, BusError, Query, Sample
from services.runtime.clock import monotonic_ms, wall_ms
from shared.contracts import (
    ContractError,
    GuidanceAnswer,
    JournalHead,
    JournalPage,
    OccupancyEntry,
    TrackEstimate,
    decode,
    encode,
)
from shared.frames import frame_items
from shared.keys import KeySpaceError, SiteKeys, parse_alive, parse_state_query, selector
from shared.replies import (
    AuditEntry,
    HoldReleased,
    JournalStats,
    RefusalCode,
    SpotAction,
    encode_items,
)
from shared.site import Site

__all__ = ["STATE_TOPICS", "ParkingService"]

R = TypeVar("R")

STATE_TOPICS = tuple(TOPICS)

log = logging.getLogger("parkwise.parking")


class ParkingService:
    """Occupancy, zone counts, panels and guidance of one site, persisted.

    Built without touching the database; ``start()`` loads the site into it and restores
    what it holds (``run()`` starts it first if that was not done)."""

    def __init__(
        self,
        site: Site,
        bus: Bus,
        engine: Engine,
        settings: ParkingSettings | None = None,
        *,
        clock_ms: Callable[[], int] = wall_ms,
    ) -> None:
        self.settings = settings = settings or ParkingSettings()
        self.site = site
        self.bus = bus
        self.db = engine
        self.keys = SiteKeys(site.id)
        self.clock_ms = clock_ms
        self.counters: Counter[str] = Counter()
        self.book = OccupancyBook.from_site(site)
        self.via: dict[str, str] = {}  # sensor -> the gateway of its last accepted report
        self.spot_ms: dict[str, int] = {}  # spot -> the time of its last change
        self._written: dict[str, Cursor] = {}  # the cursors last queued for the database
        self.follower = JournalFollower([], grace_ms=settings.journal_grace_ms)
        self.live_gateways: set[str] = set()
        self._asked_ms: dict[str, int] = {}
        self._failing_since: dict[str, int] = {}
        self._gap = asyncio.Event()
        self.writer = DbWriter(engine, name="parking")
        self.zones = ZoneCounter.from_book(self.book, site_id=site.id)
        self.guidance = GuidanceEngine.from_site(site, states=self.book.states())
        self.panels = PanelBoard.from_site(site)
        self.vehicles = VehicleBook(
            self.counters,
            interval_ms=settings.history_interval_ms,
            max_age_ms=settings.vehicle_max_age_ms,
        )
        self._pruned_ms = 0
        self.started = False

    async def start(self) -> None:
        """Load the site into the database and restore the book, the sensors' gateways, the
        spots' change times and the journal cursors from it. It runs before anything is
        served, on the event loop on purpose: nothing may be answered until it is done."""
        if self.started:
            return
        with Session(self.db) as s, s.begin():
            load_site(s, self.site, self.clock_ms())
        with Session(self.db) as s:
            sensors = [
                r
                for r in read_sensors(s, self.site.id)
                if r.record.sensor in self.site.sensor_index
            ]
            cursors = read_cursors(s, self.site.id)
            stored = spot_states(s, self.site.id)
        self.book.restore((r.record for r in sensors), self.clock_ms())
        self.via = {r.record.sensor: r.via for r in sensors if r.via is not None}
        self.spot_ms = {spot: ms for spot, (_, ms) in stored.items() if ms > 0}
        self._written = {c.gateway: replace(c) for c in cursors}
        self.follower = JournalFollower(cursors, grace_ms=self.settings.journal_grace_ms)
        self.zones = ZoneCounter.from_book(self.book, site_id=self.site.id)
        for spot, state in self.book.states().items():
            self.guidance.set_free(spot, state == SpotState.FREE)
        self.started = True

    # -- occupancy -------------------------------------------------------------------------

    async def on_entries(self, payloads: Sequence[bytes]) -> list[SpotChange]:
        """Apply a batch of journal entries from the bus; persist and publish the changes."""
        now, tick = self.clock_ms(), monotonic_ms()
        decision = Decision()
        for payload in payloads:
            try:
                entry = decode(OccupancyEntry, payload)
            except ContractError as exc:
                self.counters[f"bad_entry_{exc.reason}"] += 1
                continue
            d = self.follower.on_entry(entry, tick)
            decision.apply.extend(d.apply)
            decision.doubt_gateways.extend(d.doubt_gateways)
        if self.follower.recovery(tick):
            self._gap.set()
        return await self.act(decision, now)

    async def on_head(self, payload: bytes) -> None:
        """A gateway's journal heartbeat: a gap at the tail shows here."""
        try:
            head = decode(JournalHead, payload)
        except ContractError as exc:
            self.counters[f"bad_head_{exc.reason}"] += 1
            return
        tick = monotonic_ms()
        await self.act(self.follower.on_head(head, tick), self.clock_ms())
        if self.follower.recovery(tick):
            self._gap.set()

    async def act(self, decision: Decision, now: int) -> list[SpotChange]:
        """Apply a follower's decision to the book; persist and publish what it changed."""
        changes: list[SpotChange] = []
        touched: set[str] = set()
        for gateway in decision.doubt_gateways:
            sensors = [s for s, g in self.via.items() if g == gateway]
            changes.extend(self.book.doubt(sensors, now))
            touched.update(sensors)
            self.counters["journal_gaps_unrecoverable"] += 1
            log.warning(
                "occupancy reports through a gateway may have been lost: its spots are unknown",
                extra={"gateway": gateway, "sensors": len(sensors)},
            )
        for entry in decision.apply:
            result = self.book.apply(entry.report, now)
            if not result.accepted:
                self.counters[f"ignored_{result.reason}"] += 1
                continue
            self.via[entry.report.sensor] = entry.gateway
            touched.add(entry.report.sensor)
            changes.extend(result.changes)
        self.counters["entries_applied"] += len(decision.apply)
        records = [SensorRecord(self.book.record(s), self.via.get(s)) for s in sorted(touched)]
        # the cursors that moved since they were last queued for the database, as they are
        # now (copies: the follower moves on while the write waits)
        cursors = [replace(c) for c in self.follower.cursors() if self._written.get(c.gateway) != c]
        self._written.update((c.gateway, c) for c in cursors)
        await self._commit(changes, records, cursors)
        return changes

    def stats(self) -> dict[str, object]:
        """The counters and the journal's figures (logged by the service runner)."""
        return {**self.counters, **self.journal_stats().model_dump(mode="json")}

    def journal_stats(self) -> JournalStats:
        """The journal cursors, what recovery did, and the database writer's state."""
        f = self.follower
        return JournalStats.model_validate(
            {
                "cursors": [vars(c) for c in f.cursors()],
                "recovered": f.recovered,
                "unrecoverable": f.unrecoverable,
                "duplicates": f.duplicates,
                "epoch_changes": f.epoch_changes,
                "applied": self.counters["entries_applied"],
                "live_gateways": sorted(self.live_gateways),
                "writer": self.writer.stats(),
            }
        )

    async def recover(self) -> None:
        """Ask the gateways' journals for every gap that is due (until none is)."""
        tick = monotonic_ms()
        for gateway, epoch, after in self.follower.recovery(tick):
            if tick - self._asked_ms.get(gateway, -1000) < 200:
                continue  # at most 5 questions a second per gateway
            self._asked_ms[gateway] = tick
            await self._recover_from(gateway, epoch, after)

    async def _recover_from(self, gateway: str, epoch: int, after: int) -> None:
        key = self.keys.journal_query(gateway)
        while True:
            sel = selector(
                key, {"after": after, "epoch": epoch, "limit": self.settings.journal_page}
            )
            page: JournalPage | None = None
            try:
                for reply in await self.bus.query(sel):
                    if not reply.error:
                        page = decode(JournalPage, reply.payload)
                        break
            except (BusError, ContractError) as exc:
                self.counters["journal_query_failed"] += 1
                log.warning("journal query failed", extra={"gateway": gateway, "error": str(exc)})
            now, tick = self.clock_ms(), monotonic_ms()
            if page is None:
                since = self._failing_since.setdefault(gateway, tick)
                gone = gateway not in self.live_gateways
                if gone and tick - since >= self.settings.unreachable_after_ms:
                    await self.act(self.follower.unreachable(gateway), now)
                return
            self._failing_since.pop(gateway, None)
            self.counters["journal_pages"] += 1
            await self.act(self.follower.on_page(page, epoch, tick), now)
            c = self.follower.cursor(gateway)
            if not page.more or c is None or c.epoch != page.epoch:
                return
            epoch, after = c.epoch, c.applied

    async def _commit(
        self,
        changes: Sequence[SpotChange],
        sensors: Sequence[SensorRecord] = (),
        cursors: Sequence[Cursor] = (),
    ) -> None:
        if not changes and not sensors and not cursors:
            return
        events = [SpotEvent(c.spot, str(c.new), c.ts_ms, str(c.cause), c.seq) for c in changes]
        self.writer.submit(
            OccupancyWrite(
                self.site.id,
                events,
                {r.record.sensor: r for r in sensors},
                {c.gateway: c for c in cursors},
                self.clock_ms(),
            )
        )
        if changes:
            await self._publish(changes)

    async def read(self, fn: Callable[[Session], R]) -> R:
        """Run a read off the event loop."""

        def work() -> R:
            with Session(self.db) as s:
                return fn(s)

        return await asyncio.to_thread(work)

    async def _publish(self, changes: Sequence[SpotChange]) -> None:
        self.guidance.apply_many(changes)
        touched = self.zones.apply_many(changes)
        now = self.clock_ms()
        for c in changes:
            self.spot_ms[c.spot] = c.ts_ms
            await self.bus.publish(self.keys.spot(c.spot), encode(spot_state(c)))
        for zone in touched:
            state = zone_state(self.zones, zone, now)
            await self.bus.publish(self.keys.zone(zone), encode(state))
        for panel in self.panels.affected(touched):
            shown = panel_state(self.panels, self.zones, panel, now)
            await self.bus.publish(self.keys.panel(panel), encode(shown))
        self.counters["changes"] += len(changes)

    async def housekeeping(self) -> None:
        now = self.clock_ms()
        await self._commit(self.book.expire(now))
        self.guidance.expire(now)
        self.flush_history(now)
        self.vehicles.expire(now)

    def flush_history(self, now_ms: int) -> asyncio.Future[bool] | None:
        """Write the sampled track points; once an hour, drop those past the retention.
        The future is done once they are in the database."""
        points = self.vehicles.take_history()
        prune = now_ms - self._pruned_ms >= 3_600_000
        if not points and not prune:
            return None
        if prune:
            self._pruned_ms = now_ms

        def write(s: Session) -> None:
            if points:
                self.counters["history_points"] += write_track_points(s, self.site.id, points)
            if prune:
                cut = now_ms - self.settings.history_retention_ms
                self.counters["history_pruned"] += prune_track_points(s, self.site.id, cut)

        return self.writer.submit(write)

    # -- guidance ----------------------------------------------------------------------------

    def on_track_frame(self, payload: bytes) -> None:
        """Keep each vehicle's latest estimate of a tracking shard's frame (each parsed in
        full only when it is used; a bad one is counted and skipped alone)."""
        try:
            items = frame_items(payload, "estimates")
        except ContractError as exc:
            self.counters[f"bad_track_frame_{exc.reason}"] += 1
            return
        for item in items:
            self.vehicles.offer(item)

    def latest(self, vehicle: str) -> TrackEstimate | None:
        """A vehicle's latest estimate, validated; None if none (or it does not validate)."""
        return self.vehicles.latest(vehicle)

    async def on_guidance(self, query: Query) -> bytes:
        p = query.params
        now = self.clock_ms()
        vehicle = p.get("vehicle")
        if vehicle is None:
            raise refused(RefusalCode.INVALID, "vehicle is required")
        if p.get("release") in ("1", "true"):
            released = self.guidance.release(vehicle) is not None
            return encode(HoldReleased(vehicle=vehicle, released=released))
        if "x" in p and "y" in p:
            try:
                x, y = float(p["x"]), float(p["y"])
                heading = float(p["heading"]) if "heading" in p else None
            except ValueError as exc:
                detail = "x, y and heading must be numbers"
                raise refused(RefusalCode.INVALID, detail) from exc
            g = self.guidance.guide(vehicle, x, y, heading, now)
        elif (est := self.latest(vehicle)) is not None:
            g = self.guidance.guide_estimate(est, now)
        else:
            raise refused(RefusalCode.NOT_FOUND, "no track for this vehicle")
        if g is None:
            raise refused(RefusalCode.CONFLICT, "no free spot")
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

    # -- operator actions --------------------------------------------------------------

    async def on_operator(self, query: Query) -> bytes:
        """Close or reopen a spot for an operator; every attempt goes to the audit trail."""
        p: dict[str, object] = dict(query.params)
        if query.payload:  # the API sends free text (a reason) in the payload, as JSON
            try:
                body = orjson.loads(query.payload)
            except orjson.JSONDecodeError as exc:
                raise refused(RefusalCode.INVALID, "payload must be a JSON object") from exc
            if not isinstance(body, dict):
                raise refused(RefusalCode.INVALID, "payload must be a JSON object")
            p.update(body)
        action, spot = p.get("action"), str(p.get("spot", ""))
        actor, reason = str(p.get("actor", "")), str(p.get("reason", ""))[:500]
        if action not in ("close", "reopen"):
            raise refused(RefusalCode.INVALID, "action must be close or reopen")
        if not actor:
            raise refused(RefusalCode.INVALID, "actor is required")
        now = self.clock_ms()
        result: Literal["changed", "unchanged", "unknown_spot"]
        if spot not in self.book.spot_zones():
            result = "unknown_spot"
            changes: list[SpotChange] = []
        else:
            changes = (
                self.book.close(spot, now) if action == "close" else self.book.reopen(spot, now)
            )
            result = "changed" if changes else "unchanged"
        record = AuditEntry(
            ts_ms=now, actor=actor, action=action, target=spot, reason=reason, result=result
        )
        self.writer.submit(lambda s: record_audit(s, self.site.id, record))
        self.counters[f"operator_{action}_{result}"] += 1
        if result == "unknown_spot":
            raise refused(RefusalCode.NOT_FOUND, "unknown spot")
        await self._commit(changes)
        return encode(
            SpotAction.model_validate(
                {
                    "spot": spot,
                    "status": str(self.book.state(spot)),
                    "result": result,
                    "ts_ms": now,
                    "actor": actor,
                    "action": action,
                    "reason": reason,
                }
            )
        )

    # -- current state ------------------------------------------------------------------

    def state_handler(self, topic: str, handler: StateTopic) -> Callable[[Query], Awaitable[bytes]]:
        """The queryable of one state topic: its handler, given the item and parameters."""

        async def answer(query: Query) -> bytes:
            try:
                _, asked, item = parse_state_query(query.key)
            except KeySpaceError as exc:
                raise refused(RefusalCode.INVALID, "not a state query key") from exc
            if asked != topic:
                raise refused(RefusalCode.NOT_FOUND, "unknown state topic")
            items = await handler(self, StateQuery(item, query.params, self.clock_ms()))
            return encode_items(items)

        return answer

    # -- serving -----------------------------------------------------------------------------

    async def run(self) -> None:
        """Serve until cancelled."""
        await self.start()
        changes = self.bus.subscribe(self.keys.occupancy_changes(), queue_size=100_000)
        heads = self.bus.subscribe(self.keys.journal_heads(), queue_size=10_000)
        gateways = self.bus.watch_liveliness(self.keys.alive_watch("gateway"))
        tracks = self.bus.subscribe(self.keys.track_frames(), queue_size=4096)
        qs = [
            self.bus.declare_queryable(self.keys.guidance(), self.on_guidance),
            self.bus.declare_queryable(self.keys.operator(), self.on_operator),
            *(
                self.bus.declare_queryable(
                    self.keys.state_queryable(topic), self.state_handler(topic, handler)
                )
                for topic, handler in TOPICS.items()
            ),
        ]

        async def consume_changes() -> None:
            async for sample in changes:
                batch = [bytes(sample.payload)]  # and whatever else is waiting: one commit
                while len(batch) < 2000 and (more := changes.get_nowait()) is not None:
                    batch.append(bytes(more.payload))
                try:
                    await self.on_entries(batch)
                except Exception:  # one bad change must not stop the service
                    self.counters["internal_errors"] += 1
                    log.exception("parking failed on a report")

        async def consume_heads() -> None:
            async for sample in heads:
                try:
                    await self.on_head(bytes(sample.payload))
                except Exception:
                    self.counters["internal_errors"] += 1
                    log.exception("parking failed on a journal head")

        async def follow_gateways() -> None:
            async for event in gateways:
                try:
                    instance = parse_alive(event.key).instance
                except KeySpaceError:
                    continue
                if event.alive:
                    self.live_gateways.add(instance)
                else:
                    self.live_gateways.discard(instance)

        async def recover() -> None:
            while True:
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self._gap.wait(), 0.5)
                self._gap.clear()
                try:
                    await self.recover()
                except Exception:
                    self.counters["internal_errors"] += 1
                    log.exception("journal recovery failed")

        async def consume_tracks() -> None:
            sample: Sample
            async for sample in tracks:
                self.on_track_frame(bytes(sample.payload))

        tasks = [
            asyncio.create_task(job())
            for job in (consume_changes, consume_heads, follow_gateways, recover, consume_tracks)
        ]
        try:
            while True:
                await asyncio.sleep(1.0)
                await self.housekeeping()
        finally:
            for t in tasks:
                t.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await t
            for sub in (changes, heads, gateways, tracks):
                sub.close()
            for q in qs:
                q.close()
            await self.writer.close()
