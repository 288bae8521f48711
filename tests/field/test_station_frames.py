"""Station frames on the field side: a station's reports of one window go out together."""

from __future__ import annotations

import asyncio
import time

import orjson

from field.frames import StationFrames
from services.runtime.bus import MemoryBus
from shared.contracts import RssiReport, decode
from shared.frames import StationFrame
from shared.keys import SiteKeys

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
