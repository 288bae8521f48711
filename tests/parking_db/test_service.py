"""The parking service on the in-memory bus and a real database (SQLite and PostgreSQL)."""

from __future__ import annotations

import asyncio
import contextlib
from pathlib import Path

import orjson
import pytest
from sqlalchemy import Engine, func, select
from sqlalchemy.orm import Session

from gateway.journal import Journal, entry_bytes
from services.parking.models import OccupancyEventRow, SpotRow
from services.parking.service import ParkingService
from services.parking.settings import ParkingSettings
from services.runtime.bus import MemoryBus, MemoryNetwork
from shared.contracts import (
    GuidanceAnswer,
    PanelState,
    SpotState,
    ZoneState,
    decode,
)
from shared.frames import track_frame_bytes
from shared.keys import SiteKeys, selector
from shared.replies import Refusal, RefusalCode
from shared.site import load_site

ROOT = Path(__file__).resolve().parents[2]
SITE = load_site(ROOT / "deploy" / "sites" / "uab-campus.geojson")
NOW = 1_765_533_600_000


class _Gateway:
    """Numbers occupancy reports the way the gateway does (its journal, one epoch)."""

    def __init__(self) -> None:
        self.journal = Journal(epoch=NOW)

    def occ(self, sensor: str, seq: int, occupied: bool, ts: int = NOW) -> bytes:
        report = orjson.dumps(
            {
                "v": 1,
                "sensor": sensor,
                "seq": seq,
                "ts_ms": ts,
                "occupied": occupied,
                "battery_v": 3.1,
            }
        )
        n = self.journal.append(sensor, report)
        return entry_bytes("0", self.journal.epoch, n, report)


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
        journal = _Gateway()
        first_entry = b""
        for s in SITE.sensors:
            entry = journal.occ(s.id, 1, s.id not in {"S03", "S07"})
            first_entry = first_entry or entry
            await gw.publish(keys.occupancy_change(s.id), entry)
        await gw.publish(keys.occupancy_change("S01"), first_entry)  # delivered twice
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
        (journal_state,) = orjson.loads((await client.query(keys.state("journal")))[0].unwrap())
        assert journal_state["duplicates"] == 1 and journal_state["applied"] == 20
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task

    asyncio.run(scenario())
    with Session(engine) as s:
        assert s.scalar(select(func.count()).select_from(OccupancyEventRow)) == 20


def _est(vehicle: str, ts: int, x: float) -> bytes:
    return orjson.dumps(
        {
            "v": 1,
            "vehicle": vehicle,
            "ts_ms": ts,
            "lat": 41.5,
            "lon": 2.11,
            "x_m": x,
            "y_m": x,
            "vx_mps": 2.0,
            "vy_mps": 2.0,
            "cov_xy_m2": [[4.0, 0.0], [0.0, 1.0]],
            "model_probs": {"cv": 0.9, "ct": 0.1},
            "status": "confirmed",
            "road": "R1",
            "along_m": x * 1.41,
            "speed_mps": 2.83,
            "heading_deg": 45.0,
            "fix_method": "ml",
        }
    )


def test_operator_actions_state_topics_and_history(engine: Engine) -> None:
    now = [NOW]

    async def scenario() -> None:
        net = MemoryNetwork()
        gw, svc_bus, client = MemoryBus(net), MemoryBus(net), MemoryBus(net)
        keys = SiteKeys(SITE.id)
        svc = ParkingService(
            SITE,
            svc_bus,
            engine,
            ParkingSettings(history_interval_ms=2_000),
            clock_ms=lambda: now[0],
        )
        spots = client.subscribe(keys.spots())
        task = asyncio.create_task(svc.run())
        await asyncio.sleep(0)

        async def state(topic: str, item: str | None = None, **params: str | int) -> list:
            replies = await client.query(selector(keys.state(topic, item), params))
            return orjson.loads(replies[0].unwrap())

        await gw.publish(keys.occupancy_change("S01"), _Gateway().occ("S01", 1, False))
        await asyncio.wait_for(spots.recv(), 2)
        # an operator closes A01: the spot turns closed, is published, and the act audited
        q = selector(
            keys.operator(),
            {"action": "close", "spot": "A01", "actor": "alice", "reason": "roadworks"},
        )
        closed = orjson.loads((await client.query(q))[0].unwrap())
        assert closed["status"] == "closed" and closed["result"] == "changed"
        assert decode(SpotState, (await asyncio.wait_for(spots.recv(), 2)).payload).status == (
            "closed"
        )
        again = orjson.loads((await client.query(q))[0].unwrap())
        assert again["result"] == "unchanged"
        bad = await client.query(
            selector(keys.operator(), {"action": "close", "spot": "NOPE", "actor": "alice"})
        )
        assert bad[0].error
        now[0] += 1000
        reopened = orjson.loads(
            (
                await client.query(
                    selector(keys.operator(), {"action": "reopen", "spot": "A01", "actor": "bob"})
                )
            )[0].unwrap()
        )
        assert reopened["status"] == "free"  # its sensor said free
        audit = await state("audit")
        assert [(a["actor"], a["action"], a["target"], a["result"]) for a in audit] == [
            ("bob", "reopen", "A01", "changed"),
            ("alice", "close", "NOPE", "unknown_spot"),
            ("alice", "close", "A01", "unchanged"),
            ("alice", "close", "A01", "changed"),
        ]
        # state topics, and one item of each
        (spot,) = await state("spots", "A01")
        assert spot == {"v": 1, "spot": "A01", "zone": "Z1", "status": "free", "ts_ms": now[0]}
        (sensor,) = await state("sensors", "S01")
        assert sensor["battery_v"] == 3.1 and not sensor["silent"] and sensor["reports"] == 1
        assert len(await state("sensors")) == len(SITE.sensors)
        assert sum(s["silent"] for s in await state("sensors")) == len(SITE.sensors) - 1
        (site,) = await state("site")
        assert site["total"] == len(SITE.sensors) and site["free"] == 1
        assert (await client.query(keys.state("zones", "Z9")))[0].error
        # tracks: the latest kept per vehicle, a point every 2 s kept in the history
        for k in range(10):
            await gw.publish(
                keys.track_frame(0),
                track_frame_bytes(0, NOW, [_est("car-1", NOW + 1000 * k, float(k))]),
            )
        await asyncio.sleep(0.05)
        (latest,) = await state("vehicles", "car-1")
        assert latest["ts_ms"] == NOW + 9000
        hist = await state("history", vehicle="car-1", since_ms=NOW, until_ms=NOW + 60_000)
        assert [p["ts_ms"] for p in hist] == [NOW + 1000 * k for k in (0, 2, 4, 6, 8)]
        assert hist[0]["radius_m"] == pytest.approx((5.991464547107979 * 4.0) ** 0.5)
        window = await state("history", vehicle="car-1", since_ms=NOW + 3000, until_ms=NOW + 6000)
        assert [p["ts_ms"] for p in window] == [NOW + 4000, NOW + 6000]
        assert await state("vehicles", "car-404") == []
        # a frame's bad estimate is counted and skipped alone; a frame that is no frame too
        mixed = [_est("car-2", NOW, 1.0), b'{"vehicle": 7}', _est("car-3", NOW, 2.0)]
        await gw.publish(keys.track_frame(1), track_frame_bytes(1, NOW, mixed))
        await gw.publish(keys.track_frame(1), b'{"v": 1, "estimates": 5}')
        await asyncio.sleep(0.05)
        assert [v["vehicle"] for v in await state("vehicles", "car-2")] == ["car-2"]
        assert [v["vehicle"] for v in await state("vehicles", "car-3")] == ["car-3"]
        assert svc.counters["bad_track"] == 1 and svc.counters["bad_track_frame_schema"] == 1
        task.cancel()

    asyncio.run(scenario())


def test_building_the_service_leaves_the_database_alone_until_it_starts(engine: Engine) -> None:
    async def scenario() -> None:
        svc = ParkingService(SITE, MemoryBus(MemoryNetwork()), engine, clock_ms=lambda: NOW)
        with Session(engine) as s:
            assert s.scalar(select(func.count()).select_from(SpotRow)) == 0
        await svc.start()
        with Session(engine) as s:
            assert s.scalar(select(func.count()).select_from(SpotRow)) == len(SITE.sensors)
        await svc.writer.close()

    asyncio.run(scenario())


def test_refusals_carry_a_code_not_text(engine: Engine) -> None:
    """What a caller acts on is the code: unknown items are not_found, bad parameters
    invalid, a guidance with no free spot a conflict."""

    async def scenario() -> None:
        net = MemoryNetwork()
        client = MemoryBus(net)
        keys = SiteKeys(SITE.id)
        svc = ParkingService(SITE, MemoryBus(net), engine, clock_ms=lambda: NOW)
        task = asyncio.create_task(svc.run())
        await asyncio.sleep(0)

        async def refusal(sel: str) -> Refusal:
            (reply,) = await client.query(sel)
            assert reply.error
            return decode(Refusal, reply.payload)

        cases = {
            keys.state("zones", "Z9"): RefusalCode.NOT_FOUND,
            keys.state("spots", "NOPE"): RefusalCode.NOT_FOUND,
            keys.state("panels", "P9"): RefusalCode.NOT_FOUND,
            keys.state("sensors", "S99"): RefusalCode.NOT_FOUND,
            selector(keys.state("audit"), {"limit": "many"}): RefusalCode.INVALID,
            keys.state("history"): RefusalCode.INVALID,
            keys.guidance(): RefusalCode.INVALID,
            selector(keys.guidance(), {"vehicle": "car-404"}): RefusalCode.NOT_FOUND,
            selector(keys.guidance(), {"vehicle": "car-1", "x": 1, "y": 2}): (
                RefusalCode.CONFLICT  # no spot is known free yet
            ),
            selector(keys.operator(), {"action": "paint", "spot": "A01", "actor": "a"}): (
                RefusalCode.INVALID
            ),
            selector(keys.operator(), {"action": "close", "spot": "NOPE", "actor": "a"}): (
                RefusalCode.NOT_FOUND
            ),
        }
        for sel, code in cases.items():
            got = await refusal(sel)
            assert (got.code, bool(got.detail)) == (code, True), sel
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task

    asyncio.run(scenario())
