"""The gateway service on the in-memory bus: routing, sharding, refusals published."""

from __future__ import annotations

import asyncio

import orjson

from gateway.service import GatewayService
from gateway.settings import GatewaySettings
from services.runtime.bus import MemoryBus, MemoryNetwork
from shared.contracts import Reject, RssiReport, decode
from shared.keys import SiteKeys, parse_meas, shard_of
from shared.site import Site

NOW = 1_765_533_600_000


def _rssi(station: str, vehicle: str, seq: int, sensor: str = "S01") -> bytes:
    return orjson.dumps(
        {
            "v": 1,
            "station": station,
            "vehicle": vehicle,
            "seq": seq,
            "ts_ms": NOW,
            "readings": [{"sensor": sensor, "rssi_dbm": -60.0}],
        }
    )


def test_routes_accepted_reports_and_publishes_refusals(site: Site) -> None:
    async def scenario() -> None:
        net = MemoryNetwork()
        field, gw_bus, watcher = MemoryBus(net), MemoryBus(net), MemoryBus(net)
        keys = SiteKeys(site.id)
        gw = GatewayService(site, gw_bus, GatewaySettings(shards=3), clock_ms=lambda: NOW)
        meas = watcher.subscribe(keys.measurements())
        rejects = watcher.subscribe(keys.rejects())
        task = asyncio.create_task(gw.run())
        await asyncio.sleep(0)
        good = [(f"obu-{i}", f"car-{i}") for i in range(12)]
        for station, vehicle in good:
            await field.publish(keys.rssi_report(station), _rssi(station, vehicle, 1))
        bad = [
            (keys.rssi_report("obu-0"), _rssi("obu-0", "car-0", 1)),  # duplicate
            (keys.rssi_report("obu-1"), b"{not json"),
            (keys.rssi_report("obu-2"), _rssi("obu-2", "car-2", 2, sensor="S99")),
            (keys.rssi_report("obu-3"), _rssi("obu-9", "car-3", 2)),  # key says obu-3
            (keys.occupancy_report("S01"), b'{"v": 1, "sensor": "S01"}'),
        ]
        for key, payload in bad:
            await field.publish(key, payload)
        got = [await asyncio.wait_for(meas.recv(), 2) for _ in good]
        refused = [decode(Reject, (await asyncio.wait_for(rejects.recv(), 2)).payload) for _ in bad]
        (summary,) = orjson.loads((await watcher.query(keys.state("rejects")))[0].unwrap())
        task.cancel()
        assert summary["accepted_rssi"] == 12 and summary["refused"] == 5
        assert {(r["kind"], r["reason"]): r["count"] for r in summary["by_reason"]} == {
            ("rssi", "duplicate"): 1,
            ("rssi", "malformed_json"): 1,
            ("rssi", "unknown_sensor"): 1,
            ("rssi", "source_mismatch"): 1,
            ("occupancy", "schema"): 1,
        }
        assert summary["recent"][0]["reason"] == "schema"  # newest first
        for sample in got:
            report = decode(RssiReport, sample.payload)
            _, shard, vehicle = parse_meas(sample.key)
            assert vehicle == report.vehicle and shard == shard_of(vehicle, 3)
        assert sorted(decode(RssiReport, s.payload).vehicle for s in got) == sorted(
            v for _, v in good
        )
        assert [r.reason for r in refused] == [
            "duplicate",
            "malformed_json",
            "unknown_sensor",
            "source_mismatch",
            "schema",
        ]
        assert refused[1].source == "obu-1" and refused[4].kind == "occupancy"
        assert gw.counters["accepted_rssi"] == 12 and gw.counters["refused_duplicate"] == 1

    asyncio.run(scenario())
