"""The current-state topics parking answers (``.../query/state/<topic>[/<item>]``): one
small handler per topic, registered once in ``TOPICS``; the service declares a queryable
per entry. An item narrows a list to one entry; an unknown item is refused.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Awaitable, Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from pydantic import BaseModel

from services.parking.store import audit_records, track_history
from services.parking.views import panel_state, sensor_item, site_item, spot_item, zone_state
from services.runtime.bus import QueryRefused
from shared.keys import KeySpaceError, check_chunk
from shared.replies import RefusalCode, refusal

if TYPE_CHECKING:
    from services.parking.service import ParkingService

__all__ = ["TOPICS", "StateQuery", "StateTopic"]


@dataclass(frozen=True, slots=True)
class StateQuery:
    """A state query: the item it names (if any), its selector parameters, and the time."""

    item: str | None
    params: Mapping[str, str]
    now_ms: int

    def int_param(self, name: str, default: int) -> int:
        """An integer parameter (``default`` when absent); refused when not an integer."""
        text = self.params.get(name)
        if text is None:
            return default
        try:
            return int(text)
        except ValueError as exc:
            raise refused(RefusalCode.INVALID, f"{name} must be an integer") from exc


StateTopic = Callable[["ParkingService", StateQuery], Awaitable[Sequence[BaseModel]]]
TOPICS: dict[str, StateTopic] = {}


def refused(code: RefusalCode, detail: str) -> QueryRefused:
    """The refusal of a query (a ``Refusal`` reply)."""
    return QueryRefused(refusal(code, detail))


def topic(name: str) -> Callable[[StateTopic], StateTopic]:
    """Register the handler of a state topic (once)."""

    def register(handler: StateTopic) -> StateTopic:
        if name in TOPICS:
            raise ValueError(f"state topic {name!r} registered twice")
        TOPICS[name] = handler
        return handler

    return register


@topic("zones")
async def zones(svc: ParkingService, q: StateQuery) -> Sequence[BaseModel]:
    if q.item is not None and q.item not in svc.zones.zone_ids:
        raise refused(RefusalCode.NOT_FOUND, "unknown zone")
    ids = svc.zones.zone_ids if q.item is None else (q.item,)
    return [zone_state(svc.zones, z, q.now_ms) for z in ids]


@topic("spots")
async def spots(svc: ParkingService, q: StateQuery) -> Sequence[BaseModel]:
    states = svc.book.states()
    if q.item is not None and q.item not in states:
        raise refused(RefusalCode.NOT_FOUND, "unknown spot")
    pairs = states.items() if q.item is None else [(q.item, states[q.item])]
    return [spot_item(svc.book, s, str(st), svc.spot_ms.get(s)) for s, st in pairs]


@topic("panels")
async def panels(svc: ParkingService, q: StateQuery) -> Sequence[BaseModel]:
    if q.item is not None and q.item not in svc.panels.panel_ids:
        raise refused(RefusalCode.NOT_FOUND, "unknown panel")
    ids = svc.panels.panel_ids if q.item is None else (q.item,)
    return [panel_state(svc.panels, svc.zones, p, q.now_ms) for p in ids]


@topic("sensors")
async def sensors(svc: ParkingService, q: StateQuery) -> Sequence[BaseModel]:
    if q.item is not None and q.item not in svc.site.sensor_index:
        raise refused(RefusalCode.NOT_FOUND, "unknown sensor")
    ids = tuple(x.id for x in svc.site.sensors) if q.item is None else (q.item,)
    return [sensor_item(svc.book.health(x, q.now_ms), svc.settings.low_battery_v) for x in ids]


@topic("vehicles")
async def vehicles(svc: ParkingService, q: StateQuery) -> Sequence[BaseModel]:
    ids = svc.vehicles.ids if q.item is None else (q.item,)
    return [e for v in ids if (e := svc.vehicles.latest(v)) is not None]


@topic("history")
async def history(svc: ParkingService, q: StateQuery) -> Sequence[BaseModel]:
    vehicle = q.params.get("vehicle", q.item or "")
    try:
        check_chunk(vehicle, "vehicle")
    except KeySpaceError as exc:
        raise refused(RefusalCode.INVALID, "vehicle is required") from exc
    until = q.int_param("until_ms", q.now_ms)
    since = q.int_param("since_ms", until - 3_600_000)
    limit = max(1, min(q.int_param("limit", 10_000), 100_000))
    if (written := svc.flush_history(q.now_ms)) is not None:
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(asyncio.shield(written), 2.0)
    return await svc.read(lambda s: track_history(s, svc.site.id, vehicle, since, until, limit))


@topic("audit")
async def audit(svc: ParkingService, q: StateQuery) -> Sequence[BaseModel]:
    since = q.int_param("since_ms", 0)
    limit = max(1, min(q.int_param("limit", 500), 10_000))
    with contextlib.suppress(TimeoutError):  # the newest actions are still queued
        await asyncio.wait_for(svc.writer.flush(), 2.0)
    return await svc.read(lambda s: audit_records(s, svc.site.id, since_ms=since, limit=limit))


@topic("site")
async def site(svc: ParkingService, q: StateQuery) -> Sequence[BaseModel]:
    return [
        site_item(
            svc.zones,
            svc.site.id,
            svc.site.name,
            q.now_ms,
            vehicles=len(svc.vehicles),
            holds=len(svc.guidance.holds()),
        )
    ]


@topic("journal")
async def journal(svc: ParkingService, q: StateQuery) -> Sequence[BaseModel]:
    return [svc.journal_stats()]
