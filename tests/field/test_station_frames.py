"""Station frames on the field side: a station's reports of one window go out together."""

from __future__ import annotations

import asyncio
import time
from collections import Counter

import orjson
import pytest

from field.feed import feed
from field.frames import Relays, StationFrames
from gateway.validation import FieldValidator, Refusal
from services.runtime.bus import MemoryBus
from services.runtime.clock import wall_ms
from services.runtime.sites import resolve_site_path
from shared.contracts import RssiReport, decode
from shared.frames import StationFrame
from shared.keys import SiteKeys
from shared.site import load_site

KEYS = SiteKeys("uab-campus")


def _report(station: str, seq: int) -> bytes:
    return orjson.dumps(
        {
            "v": 1,
            "station": station,
            "vehicle": f"car-{station}",
            "seq": seq,
            "ts_ms": 1_765_533_600_000,
            "readings": [{"sensor": "S01", "rssi_dbm": -60.0}],
        }
    )


def test_a_window_of_reports_goes_out_as_a_frame_a_station_and_a_lone_one_alone() -> None:
    async def scenario() -> None:
        bus = MemoryBus()
        sub = bus.subscribe(KEYS.field_reports(), queue_size=100)
        frames = StationFrames(bus, KEYS, window_ms=50)
        for seq in range(3):
            await frames.add("obu-1", _report("obu-1", seq))
        await frames.add("obu-2", _report("obu-2", 0))
        assert frames.held == 4 and sub.pending == 0
        t0 = time.monotonic()
        await frames.sleep_until(t0 + 0.2)  # the window ends first: what is held goes out
        assert time.monotonic() - t0 >= 0.15 and frames.held == 0
        got = {}
        while (s := sub.get_nowait()) is not None:
            got[s.key] = s.payload
        frame = decode(StationFrame, got[KEYS.rssi_frame("obu-1")])
        assert [r.seq for r in frame.reports] == [0, 1, 2]
        assert decode(RssiReport, got[KEYS.rssi_report("obu-2")]).station == "obu-2"
        assert (frames.frames, frames.singles) == (1, 1)

    asyncio.run(scenario())


def test_no_window_publishes_every_report_alone_at_once() -> None:
    async def scenario() -> None:
        bus = MemoryBus()
        sub = bus.subscribe(KEYS.rssi_reports(), queue_size=100)
        frames = StationFrames(bus, KEYS, window_ms=0)
        for seq in range(3):
            await frames.add("obu-1", _report("obu-1", seq))
        assert sub.pending == 3 and frames.held == 0 and frames.frames == 0

    asyncio.run(scenario())


def test_a_short_sleep_keeps_the_window_open() -> None:
    async def scenario() -> None:
        bus = MemoryBus()
        sub = bus.subscribe(KEYS.field_reports(), queue_size=100)
        frames = StationFrames(bus, KEYS, window_ms=500)
        await frames.add("obu-1", _report("obu-1", 0))
        await frames.sleep_until(time.monotonic() + 0.01)
        await frames.add("obu-1", _report("obu-1", 1))
        assert sub.pending == 0 and frames.held == 2
        await frames.flush()
        (s,) = [sub.get_nowait()]
        assert s is not None and s.key == KEYS.rssi_frame("obu-1")

    asyncio.run(scenario())


def test_relays_carry_each_vehicle_through_one_station_numbering_what_they_forward() -> None:
    relays = Relays(3)
    reports = [
        {"v": 1, "station": f"obu-{n}", "vehicle": f"car-{n}", "seq": k, "ts_ms": k}
        for k in range(4)
        for n in range(7)
    ]
    out = [relays.relay(r) for r in reports]
    by_vehicle: dict[str, set[str]] = {}
    for r in out:
        by_vehicle.setdefault(r["vehicle"], set()).add(r["station"])
    assert all(len(s) == 1 for s in by_vehicle.values())  # a vehicle keeps its station
    assert sorted(s for (s,) in by_vehicle.values()) == sorted(
        ["rsu-0", "rsu-1", "rsu-2"] * 2 + ["rsu-0"]
    )  # in turn
    for station in relays.stations:  # each station's own seq, from 0, in forwarding order
        seqs = [r["seq"] for r in out if r["station"] == station]
        assert seqs == list(range(len(seqs)))
    assert reports[0]["station"] == "obu-0"  # the unit's report itself is left as it was
    # what a station forwards is a valid report, and a window of them one frame
    assert decode(RssiReport, orjson.dumps({**out[0], "readings": []})).station == "rsu-0"
    with pytest.raises(ValueError):
        Relays(0)


def test_the_feed_through_relays_publishes_frames_the_gateway_accepts_item_by_item() -> None:
    site = load_site(resolve_site_path("uab-campus"))
    keys = SiteKeys(site.id)
    validator = FieldValidator(site)

    async def scenario() -> tuple[Counter[str], list[tuple[str, bytes]]]:
        bus = MemoryBus()
        sub = bus.subscribe(keys.rssi_frames(), queue_size=10_000)
        singles = bus.subscribe(keys.rssi_reports(), queue_size=10_000)
        sent = await feed(
            site,
            bus,
            vehicles=12,
            duration_s=6.0,
            speed=4.0,
            occupancy=False,
            start_within_s=0.5,
            relays=2,
            frame_ms=50.0,
        )
        got = []
        for s in (sub, singles):
            while (x := s.get_nowait()) is not None:
                got.append((x.key, x.payload))
        return sent, got

    sent, got = asyncio.run(scenario())
    frames = [(k, p) for k, p in got if "/rssi-frame/" in k]
    assert sent["rssi_frames"] == len(frames) > 0
    reports: list[RssiReport] = []
    for key, payload in got:
        station = key.rsplit("/", 1)[1]
        assert station in ("rsu-0", "rsu-1")
        items = validator.check_frame(payload, station) if key in dict(frames) else [payload]
        assert isinstance(items, list), items
        for raw in items:
            accepted = validator.check_rssi(bytes(raw), wall_ms(), station)
            assert not isinstance(accepted, Refusal), accepted
            reports.append(decode(RssiReport, bytes(raw)))
    assert len(reports) == sent["rssi"]  # every report, once, in a frame or alone
    assert max(len(decode(StationFrame, p).reports) for _, p in frames) > 2
    assert {r.vehicle for r in reports} == {f"car-{n}" for n in range(12)}
