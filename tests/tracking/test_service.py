"""The tracking service on the in-memory bus: batches in, one estimate per update out."""

from __future__ import annotations

import asyncio

import numpy as np
import orjson

from bench.accuracy import field_data
from services.runtime.bus import MemoryBus, MemoryNetwork
from services.tracking.service import TrackingService
from services.tracking.settings import TrackingSettings
from services.tracking.tracker import TrackerConfig
from shared.contracts import TrackEstimate, TrackFrame, decode, encode
from shared.frames import meas_frame
from shared.keys import SiteKeys, shard_of
from shared.site import Site


def test_tracks_its_shard_only_and_publishes_estimates(site: Site) -> None:
    drives = field_data(site, 10.0, range(40, 46))

    async def scenario() -> None:
        net = MemoryNetwork()
        feeder, svc_bus, watcher = MemoryBus(net), MemoryBus(net), MemoryBus(net)
        keys = SiteKeys(site.id)
        svc = TrackingService(
            site,
            svc_bus,
            TrackingSettings(shard=[1], shards=2, tick_ms=20),
            config=TrackerConfig(self_calibrate=False),
        )
        tracks = watcher.subscribe(keys.tracks())
        alive = watcher.watch_liveliness(keys.alive_watch("tracking"))
        task = asyncio.create_task(svc.run())
        event = await asyncio.wait_for(alive.recv(), 2)
        assert event.alive and event.key.endswith("shard-1")
        steps = drives.reports(site, prefix="v")
        mine = {f"v-{r}" for r in range(6) if shard_of(f"v-{r}", 2) == 1}
        assert 0 < len(mine) < 6
        sent = 0
        for step in steps[:15]:
            for k in range(2):  # one measurement frame a shard a step
                items = [encode(r) for r in step if shard_of(r.vehicle, 2) == k]
                await feeder.publish(keys.measurement_frame(k), meas_frame("test", items))
            sent += sum(rep.vehicle in mine for rep in step)
            await asyncio.sleep(0.03)
        got = [
            decode(TrackEstimate, (await asyncio.wait_for(tracks.recv(), 2)).payload)
            for _ in range(sent)
        ]
        (stats,) = orjson.loads(
            (await watcher.query(keys.state("tracking", svc.instance)))[0].unwrap()
        )
        task.cancel()
        assert (
            stats["estimates"] == sent and stats["shards"] == [1] and stats["tracks"] == len(mine)
        )
        assert {e.vehicle for e in got} == mine
        last = {e.vehicle: e for e in got}
        for v, e in last.items():
            r = int(v.split("-")[1])
            k = int(np.flatnonzero(drives.t_ms + 1_765_533_600_000 == e.ts_ms)[0])
            assert np.hypot(e.x_m - drives.truth[r, k, 0], e.y_m - drives.truth[r, k, 1]) < 6.0
        assert svc.counters["estimates"] == sent

    asyncio.run(scenario())


def test_estimates_go_out_as_one_frame_a_shard_and_on_vehicle_keys_only_when_followed(
    site: Site,
) -> None:
    """The platform reads frames; a vehicle's own key is published while someone outside
    subscribes to vehicle keys, and not otherwise."""
    est = TrackEstimate.model_validate(TrackEstimate.model_json_schema()["examples"][0])
    batch = [est.model_copy(update={"vehicle": f"car-{i}", "x_m": float(i)}) for i in range(3)]

    async def scenario() -> None:
        net = MemoryNetwork()
        svc_bus, reader = MemoryBus(net), MemoryBus(net)
        keys = SiteKeys(site.id)
        svc = TrackingService(
            site,
            svc_bus,
            TrackingSettings(shard=[0], shards=1, tick_ms=20),
            config=TrackerConfig(self_calibrate=False),
        )
        frames = reader.subscribe(keys.track_frames())
        task = asyncio.create_task(svc.run())
        await asyncio.sleep(0.05)
        await svc._publish_estimates(0, batch)  # nobody follows vehicle keys
        sample = await asyncio.wait_for(frames.recv(), 2)
        assert sample.key == keys.track_frame(0)
        frame = decode(TrackFrame, sample.payload)
        assert [e.vehicle for e in frame.estimates] == ["car-0", "car-1", "car-2"]
        assert svc.counters["vehicle_key_estimates"] == 0
        follower = reader.subscribe(keys.track("car-1"))  # one vehicle's key is followed
        await svc._publish_estimates(0, batch)
        await asyncio.wait_for(frames.recv(), 2)
        got = decode(TrackEstimate, (await asyncio.wait_for(follower.recv(), 2)).payload)
        assert got == batch[1] and svc.counters["vehicle_key_estimates"] == 3
        follower.close()
        await svc._publish_estimates(0, batch)
        await asyncio.wait_for(frames.recv(), 2)
        assert svc.counters["vehicle_key_estimates"] == 3 and svc.counters["frames"] == 3
        task.cancel()

    asyncio.run(scenario())


def test_measurement_frames_decode_in_one_pass_and_bad_ones_are_counted(site: Site) -> None:
    from services.runtime.bus import Sample

    svc = TrackingService(
        site,
        MemoryBus(MemoryNetwork()),
        TrackingSettings(shard=[0], shards=1),
        config=TrackerConfig(self_calibrate=False),
    )
    drives = field_data(site, 4.0, range(40, 43))
    steps = drives.reports(site, prefix="v")
    key = SiteKeys(site.id).measurement_frame(0)
    frames = [Sample(key, meas_frame("0", [encode(r) for r in step])) for step in steps[:3]]
    frames.insert(1, Sample(key, b"{not a frame"))
    frames.insert(2, Sample(key, meas_frame("0", [encode(steps[3][0]), b'{"v": 1}'])))
    got = svc._decode(frames)
    want = [r for step in steps[:3] for r in step]
    want.insert(len(steps[0]), steps[3][0])
    assert [(r.vehicle, r.ts_ms, r.seq) for r in got] == [(r.vehicle, r.ts_ms, r.seq) for r in want]
    assert svc.counters["measurement_frames"] == 4
    assert svc.counters["bad_measurement_frames"] == 1 and svc.counters["bad_measurements"] == 1
