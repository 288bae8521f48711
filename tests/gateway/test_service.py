"""The gateway service on the in-memory bus: routing, sharding, refusals published."""

from __future__ import annotations

import asyncio
import contextlib
from typing import Any

import orjson

from gateway.service import GatewayService
from gateway.settings import GatewaySettings
from gateway.validation import GatewayLimits
from services.runtime.bus import MemoryBus, MemoryNetwork
from shared.contracts import Reject, RssiReport, decode
from shared.frames import MeasurementFrame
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


async def _reports(meas: Any, n: int) -> list[tuple[int, RssiReport]]:
    """The first ``n`` reports of the measurement frames received, with their shard."""
    out: list[tuple[int, RssiReport]] = []
    while len(out) < n:
        sample = await asyncio.wait_for(meas.recv(), 2)
        frame = decode(MeasurementFrame, sample.payload)
        assert frame.gateway == "0" and frame.reports
        out += [(parse_meas(sample.key).shard, r) for r in frame.reports]
    return out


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
        got = await _reports(meas, len(good))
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
        for shard, report in got:
            assert shard == shard_of(report.vehicle, 3)
        assert sorted(r.vehicle for _, r in got) == sorted(v for _, v in good)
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


def _frame(station: str, items: list[bytes]) -> bytes:
    return (
        b'{"v": 1, "station": "' + station.encode() + b'", "reports": [' + b", ".join(items) + b"]}"
    )


def _run_gateway(
    site: Site, settings: GatewaySettings
) -> tuple[MemoryBus, MemoryBus, GatewayService, SiteKeys]:
    net = MemoryNetwork()
    field, gw_bus, watcher = MemoryBus(net), MemoryBus(net), MemoryBus(net)
    gw = GatewayService(site, gw_bus, settings, clock_ms=lambda: NOW)
    return field, watcher, gw, SiteKeys(site.id)


def test_a_station_frame_is_split_and_each_bad_report_refused_alone(site: Site) -> None:
    async def scenario() -> None:
        field, watcher, gw, keys = _run_gateway(site, GatewaySettings(shards=2))
        meas = watcher.subscribe(keys.measurements())
        rejects = watcher.subscribe(keys.rejects())
        task = asyncio.create_task(gw.run())
        await asyncio.sleep(0)
        good = [_rssi("obu-7", f"car-{i}", i) for i in range(6)]
        bad = {
            "unknown_sensor": _rssi("obu-7", "car-1", 20, sensor="S99"),
            "source_mismatch": _rssi("obu-8", "car-1", 21),  # the frame is obu-7's
            "duplicate": good[0],
            "not_an_object": b"[1, 2]",
            "schema": b'{"v": 1, "station": "obu-7"}',
        }
        items = [*good[:3], *bad.values(), *good[3:]]
        await field.publish(keys.rssi_frame("obu-7"), _frame("obu-7", items))
        got = await _reports(meas, len(good))
        refused = [decode(Reject, (await asyncio.wait_for(rejects.recv(), 2)).payload) for _ in bad]
        await asyncio.sleep(0.05)
        task.cancel()
        assert sorted(r.seq for _, r in got) == list(range(6))  # every good one, once
        assert meas.get_nowait() is None and rejects.get_nowait() is None
        assert [r.reason for r in refused] == list(bad)
        for r, payload in zip(refused, bad.values(), strict=True):
            assert r.kind == "rssi" and r.key == keys.rssi_frame("obu-7")
            assert r.size_bytes == len(payload) and r.source in ("obu-7", "obu-8")
        assert gw.counters["accepted_rssi"] == 6 and gw.counters["accepted_frames"] == 1
        for reason in bad:
            assert gw.counters[f"refused_{reason}"] == 1
        assert sum(gw.refused.values()) == len(bad)

    asyncio.run(scenario())


def test_a_bad_frame_is_refused_whole(site: Site) -> None:
    limits = GatewayLimits(max_frame_bytes=32 * 1024, max_frame_reports=4)
    one = _rssi("obu-7", "car-1", 1)
    cases = {
        "oversized": _frame("obu-7", [one] * 400),
        "malformed_json": _frame("obu-7", [one])[:-1],
        "not_an_object": b"[" + one + b"]",
        "not_a_frame": b'{"v": 1, "station": "obu-7", "items": []}',
        "too_many_reports": _frame("obu-7", [_rssi("obu-7", "car-1", i) for i in range(5)]),
        "source_mismatch": _frame("obu-8", [one]),  # on obu-7's key
    }
    frames_of_v2 = b'{"v": 2, "station": "obu-7", "reports": [' + one + b"]}"
    empty = _frame("obu-7", [])

    async def scenario() -> None:
        field, watcher, gw, keys = _run_gateway(site, GatewaySettings(limits=limits))
        meas = watcher.subscribe(keys.measurements())
        rejects = watcher.subscribe(keys.rejects())
        task = asyncio.create_task(gw.run())
        await asyncio.sleep(0)
        for payload in [*cases.values(), frames_of_v2, empty]:
            await field.publish(keys.rssi_frame("obu-7"), payload)
        n = len(cases) + 2
        refused = [
            decode(Reject, (await asyncio.wait_for(rejects.recv(), 2)).payload) for _ in range(n)
        ]
        await asyncio.sleep(0.05)
        task.cancel()
        assert [r.reason for r in refused] == [*cases, "not_a_frame", "not_a_frame"]
        assert all(r.source == "obu-7" and r.key == keys.rssi_frame("obu-7") for r in refused)
        assert refused[0].size_bytes == len(cases["oversized"])
        assert meas.get_nowait() is None and gw.counters["accepted_rssi"] == 0
        assert sum(gw.refused.values()) == n

    asyncio.run(scenario())


def test_measurement_frames_go_out_each_tick_when_full_and_at_stop(site: Site) -> None:
    async def scenario() -> None:
        settings = GatewaySettings(shards=1, frame_ms=1000, frame_max_reports=3)
        field, watcher, gw, keys = _run_gateway(site, settings)
        meas = watcher.subscribe(keys.measurements())
        for i in range(7):  # two full frames at once, one report left waiting
            assert await gw.handle(keys.rssi_report("obu-1"), _rssi("obu-1", "car-1", i))
        first = [decode(MeasurementFrame, meas.get_nowait().payload) for _ in range(2)]
        assert [len(f.reports) for f in first] == [3, 3] and meas.get_nowait() is None
        assert gw.pending() == 1
        await gw.flush()
        last = decode(MeasurementFrame, (await asyncio.wait_for(meas.recv(), 1)).payload)
        assert [r.seq for f in [*first, last] for r in f.reports] == list(range(7))
        assert gw.pending() == 0 and gw.counters["meas_frames"] == 3

        # on the tick: nothing waits longer than frame_ms
        ticking = GatewaySettings(shards=1, frame_ms=10)
        field, watcher, gw, keys = _run_gateway(site, ticking)
        meas = watcher.subscribe(keys.measurements())
        task = asyncio.create_task(gw.run())
        await asyncio.sleep(0)
        await field.publish(keys.rssi_report("obu-1"), _rssi("obu-1", "car-1", 1))
        frame = decode(MeasurementFrame, (await asyncio.wait_for(meas.recv(), 0.5)).payload)
        assert [r.seq for r in frame.reports] == [1]

        # at a stop: what is buffered goes out before the service ends
        settings = GatewaySettings(shards=2, frame_ms=1000)
        field, watcher, gw, keys = _run_gateway(site, settings)
        meas = watcher.subscribe(keys.measurements())
        task.cancel()
        task = asyncio.create_task(gw.run())
        await asyncio.sleep(0)
        for i in range(5):
            await field.publish(keys.rssi_report(f"obu-{i}"), _rssi(f"obu-{i}", f"car-{i}", 1))
        while gw.pending() < 5:
            await asyncio.sleep(0.01)
        assert meas.get_nowait() is None
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        got = await _reports(meas, 5)
        assert sorted(r.vehicle for _, r in got) == [f"car-{i}" for i in range(5)]

    asyncio.run(scenario())
