"""Parking restarts and lost links: nothing accepted by the gateway is missing afterwards.

A real ``GatewayService`` and ``ParkingService`` on the in-memory bus and a real database
(SQLite and PostgreSQL): the parking service is stopped while the gateway goes on accepting
reports, or the link drops entries; the restarted (or still running) service recovers them
from the gateway's journal.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Awaitable, Callable
from pathlib import Path

import orjson
from sqlalchemy import Engine, select
from sqlalchemy.orm import Session

from gateway.service import GatewayService
from gateway.settings import GatewaySettings
from services.parking.models import OccupancyEventRow, SpotRow
from services.parking.occupancy import OccupancyBook
from services.parking.service import ParkingService
from services.parking.settings import ParkingSettings
from services.runtime.bus import MemoryBus, MemoryNetwork
from shared.contracts import OccupancyReport, decode
from shared.keys import SiteKeys
from shared.site import load_site

ROOT = Path(__file__).resolve().parents[2]
SITE = load_site(ROOT / "deploy" / "sites" / "uab-campus.geojson")
KEYS = SiteKeys(SITE.id)
NOW = 1_765_533_600_000


def _report(k: int) -> bytes:
    sensor = SITE.sensors[k % len(SITE.sensors)].id
    return orjson.dumps(
        {"v": 1, "sensor": sensor, "seq": k, "ts_ms": NOW + k, "occupied": (k // 20) % 2 == 0}
    )


def _expected(reports: list[bytes]) -> set[tuple[str, int, str]]:
    book = OccupancyBook.from_site(SITE)
    changes = book.apply_many((decode(OccupancyReport, r) for r in reports), NOW + 10**6)
    return {(c.spot, c.ts_ms, str(c.new)) for c in changes}


def _stored(engine: Engine) -> set[tuple[str, int, str]]:
    with Session(engine) as s:
        rows = s.execute(
            select(OccupancyEventRow.spot_id, OccupancyEventRow.ts_ms, OccupancyEventRow.status)
        )
        return {(a, b, c) for a, b, c in rows.tuples()}


async def _until(check: Callable[[], Awaitable[bool] | bool], timeout_s: float = 5.0) -> None:
    deadline = asyncio.get_running_loop().time() + timeout_s
    while True:
        got = check()
        if isinstance(got, Awaitable):
            got = await got
        if got:
            return
        assert asyncio.get_running_loop().time() < deadline, "timed out"
        await asyncio.sleep(0.02)


async def _stop(task: asyncio.Task[None]) -> None:
    task.cancel()
    with contextlib.suppress(asyncio.CancelledError):
        await task


def test_a_restarted_parking_service_recovers_what_it_missed(engine: Engine) -> None:
    sent: list[bytes] = []

    async def scenario() -> None:
        net = MemoryNetwork()
        field, gw_bus, park_bus = MemoryBus(net), MemoryBus(net), MemoryBus(net)
        gateway = GatewayService(
            SITE, gw_bus, GatewaySettings(heartbeat_ms=50), clock_ms=lambda: NOW + 500
        )
        gw_task = asyncio.create_task(gateway.run())
        parking = ParkingService(SITE, park_bus, engine, clock_ms=lambda: NOW + 10**6)
        p_task = asyncio.create_task(parking.run())
        await asyncio.sleep(0.05)

        async def send(k: int) -> None:
            payload = _report(k)
            sent.append(payload)
            sensor = decode(OccupancyReport, payload).sensor
            await field.publish(KEYS.occupancy_report(sensor), payload)

        for k in range(100):
            await send(k)
        await _until(lambda: parking.counters["entries_applied"] == 100)
        await _stop(p_task)  # the parking service goes away; the gateway goes on
        for k in range(100, 260):
            await send(k)
        await _until(lambda: gateway.journal.head == 260)
        restarted = ParkingService(SITE, MemoryBus(net), engine, clock_ms=lambda: NOW + 10**6)
        await restarted.start()
        assert restarted.follower.cursor("0") is not None  # restored from the database
        assert restarted.book.sensed("A01") is not None
        r_task = asyncio.create_task(restarted.run())
        await _until(lambda: (c := restarted.follower.cursor("0")) is not None and c.applied == 260)
        await restarted.writer.flush()
        assert restarted.follower.recovered == 160 and restarted.follower.unrecoverable == 0
        await _stop(r_task)
        await _stop(gw_task)

    asyncio.run(scenario())
    assert _stored(engine) == _expected(sent)
    final = OccupancyBook.from_site(SITE)
    final.apply_many((decode(OccupancyReport, r) for r in sent), NOW + 10**6)
    with Session(engine) as s:
        status = {r.id: r.status for r in s.scalars(select(SpotRow))}
    assert status == {k: str(v) for k, v in final.states().items()}


def test_entries_lost_on_the_link_are_recovered_by_the_running_service(engine: Engine) -> None:
    sent: list[bytes] = []

    async def scenario() -> None:
        net = MemoryNetwork()
        field, gw_bus, park_bus = MemoryBus(net), MemoryBus(net), MemoryBus(net)
        gateway = GatewayService(
            SITE, gw_bus, GatewaySettings(heartbeat_ms=50), clock_ms=lambda: NOW + 500
        )
        real_publish = gw_bus.publish
        dropped = 0

        async def lossy(key: str, payload: bytes, *, reliable: bool = True) -> None:
            nonlocal dropped
            if "/occupancy/" in key and gateway.journal.head % 7 in (2, 3):
                dropped += 1  # the link loses it
                return
            await real_publish(key, payload, reliable=reliable)

        gw_bus.publish = lossy  # type: ignore[method-assign]
        gw_task = asyncio.create_task(gateway.run())
        parking = ParkingService(
            SITE,
            park_bus,
            engine,
            ParkingSettings(journal_grace_ms=100),
            clock_ms=lambda: NOW + 10**6,
        )
        p_task = asyncio.create_task(parking.run())
        await asyncio.sleep(0.05)
        for k in range(140):
            payload = _report(k)
            sent.append(payload)
            await field.publish(
                KEYS.occupancy_report(decode(OccupancyReport, payload).sensor), payload
            )
        await _until(lambda: (c := parking.follower.cursor("0")) is not None and c.applied == 140)
        await parking.writer.flush()
        assert dropped == 40 and parking.follower.recovered >= dropped
        # heartbeats that move nothing write nothing
        writes = parking.writer.written + parking.writer.merged + parking.writer.backlog
        await asyncio.sleep(0.3)  # six heartbeats
        assert parking.writer.written + parking.writer.merged + parking.writer.backlog == writes
        await _stop(p_task)
        await _stop(gw_task)

    asyncio.run(scenario())
    assert _stored(engine) == _expected(sent)
