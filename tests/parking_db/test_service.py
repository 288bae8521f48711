"""The parking service on the in-memory bus and a real database (SQLite and PostgreSQL)."""

from __future__ import annotations

import asyncio
from pathlib import Path

import orjson
from sqlalchemy import Engine, func, select
from sqlalchemy.orm import Session

from services.bus import MemoryBus, MemoryNetwork
from services.parking.models import OccupancyEventRow
from services.parking.service import ParkingService
from shared.contracts import GuidanceAnswer, PanelState, SpotState, ZoneState, decode
from shared.keys import SiteKeys, selector
from shared.site import load_site

ROOT = Path(__file__).resolve().parents[2]
SITE = load_site(ROOT / "deploy" / "sites" / "uab-campus.geojson")
NOW = 1_765_533_600_000


def _occ(sensor: str, seq: int, occupied: bool, ts: int = NOW) -> bytes:
    return orjson.dumps(
        {"v": 1, "sensor": sensor, "seq": seq, "ts_ms": ts, "occupied": occupied, "battery_v": 3.1}
    )


def test_occupancy_in_states_out_and_guidance_with_holds(engine: Engine) -> None:
    async def scenario() -> None:
        net = MemoryNetwork()
        gw, svc_bus, client = MemoryBus(net), MemoryBus(net), MemoryBus(net)
        keys = SiteKeys(SITE.id)
        svc = ParkingService(SITE, svc_bus, engine, clock_ms=lambda: NOW)
        spots = client.subscribe(keys.spots())
        zones = client.subscribe(keys.zones())
        panels = client.subscribe(keys.panels())
        task = asyncio.create_task(svc.run())
        await asyncio.sleep(0)
        # every spot occupied but two in zone Z1 (sensors S03, S07: spots A03, A07)
        for s in SITE.sensors:
            await gw.publish(keys.occupancy_change(s.id), _occ(s.id, 1, s.id not in {"S03", "S07"}))
        await gw.publish(keys.occupancy_change("S01"), _occ("S01", 1, True))  # duplicate
        got = [
            decode(SpotState, (await asyncio.wait_for(spots.recv(), 2)).payload)
            for _ in SITE.sensors
        ]
        assert {g.spot for g in got if g.status == "free"} == {"A03", "A07"}
        last_zone: dict[str, ZoneState] = {}
        while (z := zones.get_nowait()) is not None:
            zs = decode(ZoneState, z.payload)
            last_zone[zs.zone] = zs
        assert last_zone["Z1"].free == 2 and last_zone["Z2"].free == 0
        assert last_zone["Z2"].status == "full"
        last_panel = None
        while (p := panels.get_nowait()) is not None:
            last_panel = decode(PanelState, p.payload)
        assert last_panel is not None
        assert {ln.zone: ln.free for ln in last_panel.lines} == {"Z1": 2, "Z2": 0}
        # guidance: a vehicle at the start of R1 heading up the road gets the nearer free spot
        q = selector(keys.guidance(), {"vehicle": "car-1", "x": 1.0, "y": 1.0, "heading": 49.0})
        first = decode(GuidanceAnswer, (await client.query(q))[0].unwrap())
        assert first.spot == "A03" and first.hold_expires_ms is not None
        q2 = selector(keys.guidance(), {"vehicle": "car-2", "x": 1.0, "y": 1.0, "heading": 49.0})
        second = decode(GuidanceAnswer, (await client.query(q2))[0].unwrap())
        assert second.spot == "A07"  # A03 is held for car-1
        again = decode(GuidanceAnswer, (await client.query(q))[0].unwrap())
        assert again.spot == "A03"  # car-1 keeps its hold
        none_left = await client.query(
            selector(keys.guidance(), {"vehicle": "car-3", "x": 1.0, "y": 1.0})
        )
        assert none_left[0].error
        released = await client.query(selector(keys.guidance(), {"vehicle": "car-1", "release": 1}))
        assert not released[0].error
        third = decode(
            GuidanceAnswer,
            (
                await client.query(
                    selector(keys.guidance(), {"vehicle": "car-3", "x": 1.0, "y": 1.0})
                )
            )[0].unwrap(),
        )
        assert third.spot == "A03"
        state = orjson.loads((await client.query(keys.state("zones")))[0].unwrap())
        assert {z["zone"]: z["free"] for z in state} == {"Z1": 2, "Z2": 0}
        task.cancel()

    asyncio.run(scenario())
    with Session(engine) as s:
        assert s.scalar(select(func.count()).select_from(OccupancyEventRow)) == 20
