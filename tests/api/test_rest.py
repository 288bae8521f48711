"""REST through httpx against the ASGI app, with parking and gateway behind the bus."""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

import pytest

from tests.api.conftest import (
    KEYS,
    PASSWORD,
    SITE,
    TRACKS,
    estimate,
    frame_of,
    occupancy,
    stack,
)

pytestmark = pytest.mark.anyio


def _now() -> int:
    return time.time_ns() // 1_000_000


async def _occupy_all_but(s, free: set[str]) -> None:  # type: ignore[no-untyped-def]
    now = _now()
    for k, sensor in enumerate(SITE.sensors):
        battery = 2.4 if sensor.id == "S05" else 3.1
        await s.field.publish(
            KEYS.occupancy_report(sensor.id),
            occupancy(sensor.id, 1, sensor.id not in free, now - 1000 + k, battery),
        )
    for _ in range(50):
        await asyncio.sleep(0.01)
        if s.parking.counters["changes"] >= len(SITE.sensors):
            return


async def test_login_and_pairing(tmp_path: Path) -> None:
    async with stack(tmp_path) as s:
        c = s.client
        bad = await c.post("/api/v1/auth/token", data={"username": "alice", "password": "nope"})
        assert bad.status_code == 401
        who = await c.post("/api/v1/auth/token", data={"username": "bob", "password": PASSWORD})
        assert who.status_code == 401
        code = s.authority.pairing_code("car-17")
        paired = await c.post("/api/v1/auth/pair", json={"vehicle": "car-17", "code": code})
        assert paired.status_code == 200 and paired.json()["role"] == "driver"
        wrong = await c.post("/api/v1/auth/pair", json={"vehicle": "car-18", "code": code})
        assert wrong.status_code == 401
        lower = code.lower().replace("-", "")
        ok = await c.post("/api/v1/auth/pair", json={"vehicle": "car-17", "code": lower})
        assert ok.status_code == 200
        token = paired.json()["access_token"]
        mine = await c.get("/api/v1/vehicles/car-17", headers={"Authorization": f"Bearer {token}"})
        assert mine.status_code == 404  # allowed, but no track yet
        other = await c.get("/api/v1/vehicles/car-18", headers={"Authorization": f"Bearer {token}"})
        assert other.status_code == 403


async def test_site_zones_spots_sensors(tmp_path: Path) -> None:
    async with stack(tmp_path) as s:
        c, op = s.client, s.operator
        await _occupy_all_but(s, {"S03", "S07", "S12"})
        (site,) = (await c.get("/api/v1/sites", headers=op)).json()
        assert site["site"] == SITE.id and site["total"] == 20 and site["free"] == 3
        assert (await c.get(f"/api/v1/sites/{SITE.id}", headers=op)).json()["free"] == 3
        assert (await c.get("/api/v1/sites/elsewhere", headers=op)).status_code == 404
        plan = (await c.get(f"/api/v1/sites/{SITE.id}/plan", headers=op)).json()
        assert plan["type"] == "FeatureCollection" and len(plan["features"]) > 20
        zones = {z["zone"]: z for z in (await c.get("/api/v1/zones", headers=op)).json()}
        assert sum(z["free"] for z in zones.values()) == 3
        assert all(z["name"] for z in zones.values())
        z1 = (await c.get("/api/v1/zones/Z1", headers=op)).json()
        assert z1 == {**zones["Z1"], "ts_ms": z1["ts_ms"]}
        assert (await c.get("/api/v1/zones/Z9", headers=op)).status_code == 404
        free = (await c.get("/api/v1/spots", params={"status": "free"}, headers=op)).json()
        assert sorted(x["sensor"] for x in free) == ["S03", "S07", "S12"]
        in_z1 = (await c.get("/api/v1/spots", params={"zone": "Z1"}, headers=op)).json()
        assert {x["zone"] for x in in_z1} == {"Z1"} and len(in_z1) == zones["Z1"]["total"]
        one = free[0]
        box = f"{one['lon'] - 1e-6},{one['lat'] - 1e-6},{one['lon'] + 1e-6},{one['lat'] + 1e-6}"
        boxed = (await c.get("/api/v1/spots", params={"bbox": box}, headers=op)).json()
        assert [x["spot"] for x in boxed] == [one["spot"]]
        # a malformed box is refused by the schema; every well-formed one is answered
        assert (
            await c.get("/api/v1/spots", params={"bbox": "1,2,3"}, headers=op)
        ).status_code == 422
        wrapped = f"{one['lon'] - 1e-6},{one['lat'] - 1e-6},{one['lon'] - 2e-6},{one['lat'] + 1e-6}"
        across = (await c.get("/api/v1/spots", params={"bbox": wrapped}, headers=op)).json()
        assert one["spot"] in [x["spot"] for x in across]  # west > east: round the antimeridian
        flat = f"{one['lon'] - 1e-6},{one['lat'] + 1e-6},{one['lon'] + 1e-6},{one['lat'] - 1e-6}"
        assert (await c.get("/api/v1/spots", params={"bbox": flat}, headers=op)).json() == []
        assert (await c.get(f"/api/v1/spots/{one['spot']}", headers=op)).json() == one
        sensors = (await c.get("/api/v1/sensors", headers=op)).json()
        assert len(sensors) == 20 and not any(x["silent"] for x in sensors)
        low = (await c.get("/api/v1/sensors", params={"low_battery": True}, headers=op)).json()
        assert [x["sensor"] for x in low] == ["S05"]
        assert (await c.get("/api/v1/sensors/S05", headers=op)).json()["battery_v"] == 2.4


async def test_vehicles_history_guidance_and_release(tmp_path: Path) -> None:
    async with stack(tmp_path) as s:
        c, op = s.client, s.operator
        await _occupy_all_but(s, {"S03", "S07"})
        now = _now()
        for k in range(6):
            await s.field.publish(
                TRACKS, frame_of(estimate("car-1", now - 6000 + 1000 * k, 1.0 + k, 1.0 + k))
            )
        await asyncio.sleep(0.05)
        v = (await c.get("/api/v1/vehicles/car-1", headers=op)).json()
        assert v["ts_ms"] == now - 1000 and v["status"] == "confirmed"
        assert v["confidence_radius_m"] == pytest.approx(5.991464547107979**0.5)
        assert len(v["trail"]) == 6
        assert [x["vehicle"] for x in (await c.get("/api/v1/vehicles", headers=op)).json()] == [
            "car-1"
        ]
        hist = (
            await c.get(
                "/api/v1/vehicles/car-1/history",
                params={"since_ms": now - 60_000, "until_ms": now},
                headers=op,
            )
        ).json()
        assert [p["ts_ms"] for p in hist["points"]] == [now - 6000, now - 4000, now - 2000]
        # since after until: an empty range (schema-valid, so not refused)
        empty = await c.get(
            "/api/v1/vehicles/car-1/history", params={"since_ms": now, "until_ms": 1}, headers=op
        )
        assert empty.status_code == 200 and empty.json()["points"] == []
        driver = s.driver("car-1")
        g = await c.post("/api/v1/vehicles/car-1/guidance", headers=driver)
        assert g.status_code == 200, g.text
        g1 = g.json()
        assert g1["spot"] in {"A03", "A07"} and g1["hold_expires_ms"] > now
        assert g1["distance_m"] > 0 and len(g1["route"]) >= 2
        # a second vehicle is sent elsewhere: the first spot is held
        await s.field.publish(TRACKS, frame_of(estimate("car-2", now, 2.0, 2.0)))
        await asyncio.sleep(0.02)
        g2 = (await c.post("/api/v1/vehicles/car-2/guidance", headers=op)).json()
        assert g2["spot"] != g1["spot"]
        await s.field.publish(TRACKS, frame_of(estimate("car-3", now, 2.0, 2.0)))
        await asyncio.sleep(0.02)
        none = await c.post("/api/v1/vehicles/car-3/guidance", headers=op)
        assert none.status_code == 409 and none.json()["detail"] == "no free spot"
        rel = await c.delete("/api/v1/vehicles/car-1/guidance", headers=driver)
        assert rel.json() == {"vehicle": "car-1", "released": True}
        g3 = (await c.post("/api/v1/vehicles/car-3/guidance", headers=op)).json()
        assert g3["spot"] == g1["spot"]
        nobody = await c.post("/api/v1/vehicles/car-404/guidance", headers=op)
        assert nobody.status_code == 404


async def test_panels_rejects_operator_actions_and_audit(tmp_path: Path) -> None:
    async with stack(tmp_path) as s:
        c, op = s.client, s.operator
        await _occupy_all_but(s, {"S03"})
        await s.field.publish(KEYS.rssi_report("obu-1"), b"{broken")
        await s.field.publish("parkwise/uab-campus/field/rssi/obu é", b"{}")  # no identifier
        await asyncio.sleep(0.02)
        panels = (await c.get("/api/v1/panels", headers=op)).json()
        assert [p["panel"] for p in panels] == ["P1"]
        mine = (await c.get("/api/v1/panels/P1", headers=s.panel)).json()
        assert sum(line["free"] for line in mine["lines"]) >= 1
        rej = (await c.get("/api/v1/rejects", headers=op)).json()
        assert rej["refused"] == 1 and rej["by_reason"][0]["reason"] == "malformed_json"
        assert rej["accepted_occupancy"] == 20
        assert (rej["bad_keys"], rej["ignored_keys"]) == (1, 0)
        closed = await c.post(
            "/api/v1/spots/A03/close", json={"reason": "works; lane 2"}, headers=op
        )
        assert closed.status_code == 200, closed.text
        assert closed.json()["status"] == "closed" and closed.json()["actor"] == "alice"
        assert (await c.get("/api/v1/spots/A03", headers=op)).json()["status"] == "closed"
        again = (await c.post("/api/v1/spots/A03/close", headers=op)).json()
        assert again["result"] == "unchanged"
        assert (await c.post("/api/v1/spots/NOPE/close", headers=op)).status_code == 404
        reopened = (await c.post("/api/v1/spots/A03/reopen", headers=op)).json()
        assert reopened["status"] == "free"
        trail = (await c.get("/api/v1/audit", headers=op)).json()
        assert [(a["action"], a["target"], a["result"]) for a in trail] == [
            ("reopen", "A03", "changed"),
            ("close", "NOPE", "unknown_spot"),
            ("close", "A03", "unchanged"),
            ("close", "A03", "changed"),
        ]
        assert trail[-1]["reason"] == "works; lane 2"
        big = await c.post(
            "/api/v1/spots/A03/close",
            content=b"x" * 70_000,
            headers={**op, "content-type": "application/json"},
        )
        assert big.status_code == 413


async def test_operations(tmp_path: Path) -> None:
    async with stack(tmp_path) as s:
        c = s.client
        assert (await c.get("/healthz")).json() == {"status": "ok"}
        ready = await c.get("/readyz")
        assert ready.status_code == 200 and ready.json()["parking"] and ready.json()["gateway"]
        await c.get("/api/v1/zones", headers=s.operator)
        await s.parking.writer.flush()  # what parking wrote at start is committed
        text = (await c.get("/metrics")).text
        zones = 'route="/api/v1/zones",status="200"'
        assert f'parkwise_api_request_seconds_count{{method="GET",{zones}}} 1.0' in text
        assert "parkwise_api_ws_clients" in text and "parkwise_api_bus_queries_total" in text
        # the parking service's recovery state, asked of it at the scrape
        assert "parkwise_parking_up 1.0" in text and "parkwise_parking_db_down 0.0" in text
        assert "parkwise_parking_db_backlog 0.0" in text
        assert 'parkwise_parking_journal_entries{outcome="unrecoverable"} 0.0' in text


async def test_not_ready_without_parking(tmp_path: Path) -> None:
    async with stack(tmp_path) as s:
        s.parking.bus.closed  # noqa: B018 (touch)
        await s.parking.bus.close()
        await asyncio.sleep(0.01)
        s.app.state.ready_cache = (0.0, None)
        r = await s.client.get("/readyz")
        assert r.status_code == 503 and r.json()["parking"] is False
        z = await s.client.get("/api/v1/zones", headers=s.operator)
        assert z.status_code == 503
        assert "parkwise_parking_up 0.0" in (await s.client.get("/metrics")).text
