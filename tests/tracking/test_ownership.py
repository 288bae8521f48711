"""Shard ownership through liveliness, and resuming a shard, on the in-memory bus."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import orjson
import pytest

from bench.accuracy import FieldData, field_data
from services.runtime.bus import MemoryBus, MemoryNetwork
from services.tracking.ownership import Candidate, Claim
from services.tracking.service import TrackingService
from services.tracking.settings import TrackingSettings
from services.tracking.snapshot import snapshot_path
from services.tracking.tracker import TrackerConfig
from shared.contracts import TrackEstimate, decode, encode
from shared.frames import meas_frame
from shared.keys import SiteKeys
from shared.site import Site

CFG = TrackerConfig(self_calibrate=False)


@pytest.fixture(scope="module")
def drives(site: Site) -> FieldData:
    return field_data(site, 10.0, range(80, 84))


# -- the rules ----------------------------------------------------------------------------


def test_candidate_chunk_round_trips_and_ranks_by_start_then_name() -> None:
    a = Candidate(1000, "tracking-0", "ab12")
    assert Candidate.parse(a.chunk) == a and a.chunk == "1000-ab12-tracking-0"
    assert Candidate(999, "z") < Candidate(1000, "a") < Candidate(1000, "b")
    assert Candidate(5, "x", "aa") < Candidate(5, "x", "bb")
    for bad in ["nonce-x", "12", "-1-ab-x"]:
        with pytest.raises(ValueError):
            Candidate.parse(bad)


def test_claim_waits_to_settle_ranks_first_and_for_the_owner_to_go() -> None:
    me = Candidate(1000, "b")
    claim = Claim(me, declared_ms=1000, settle_ms=500)
    assert claim.decide(1200) is None  # not settled
    a = Candidate(900, "a")
    claim.candidate(a, alive=True)
    claim.owner(alive=True)
    assert claim.decide(2000) is None  # a ranks first and owns
    claim.candidate(a, alive=False)
    assert claim.decide(2000) is None  # a's owner token is still there
    claim.owner(alive=False)
    assert claim.decide(2000) == "claim"
    claim.claimed()
    assert claim.decide(2001) is None
    claim.candidate(Candidate(1200, "c"), alive=True)  # a later one never preempts
    assert claim.decide(2002) is None
    claim.candidate(Candidate(10, "skewed"), alive=True)  # a better-ranked one does
    assert claim.decide(2003) == "release"
    claim.released()
    assert claim.decide(2004) is None  # until its own token has gone, then the other's turn


# -- the service ----------------------------------------------------------------------------


def _service(
    site: Site,
    bus: MemoryBus,
    name: str,
    clock_ms: Callable[[], int] | None = None,
    **settings: Any,
) -> TrackingService:
    settings.setdefault("settle_ms", 100)
    settings.setdefault("snapshot_ms", 100)
    given = TrackingSettings(instance=name, **settings)
    if clock_ms is None:
        return TrackingService(site, bus, given, config=CFG)
    return TrackingService(site, bus, given, config=CFG, clock_ms=clock_ms)


async def _stats(bus: MemoryBus, name: str) -> dict[str, Any]:
    replies = await bus.query(SiteKeys("uab-campus").state("tracking", name))
    if not replies:  # not started yet
        return {}
    (reply,) = replies
    (stats,) = orjson.loads(reply.unwrap())
    assert isinstance(stats, dict)
    return stats


async def _until(predicate: Callable[[], Any], timeout_s: float = 3.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not await predicate():
        assert time.monotonic() < deadline, "timed out"
        await asyncio.sleep(0.02)


class _Field:
    """Feeds the drives' reports step by step and collects the estimates."""

    def __init__(self, site: Site, drives: FieldData, net: MemoryNetwork) -> None:
        self.steps = drives.reports(site, prefix="v")
        self.keys = SiteKeys(site.id)
        self.bus = MemoryBus(net)
        self.tracks = self.bus.subscribe(self.keys.tracks(), queue_size=100_000)
        self.owner = self.bus.watch_liveliness(self.keys.alive("tracking", "shard-0"))
        self.got: list[TrackEstimate] = []
        self.owner_log: list[bool] = []

    async def feed(self, first: int, stop: int, pause_s: float = 0.03) -> None:
        for step in self.steps[first:stop]:
            frame = meas_frame("test", [encode(rep) for rep in step])
            await self.bus.publish(self.keys.measurement_frame(0), frame)
            await asyncio.sleep(pause_s)

    def collect(self) -> list[TrackEstimate]:
        while (s := self.tracks.get_nowait()) is not None:
            self.got.append(decode(TrackEstimate, s.payload))
        return self.got

    async def estimated(self, step: int) -> bool:
        """Whether every report of ``step`` has an estimate."""
        self.collect()
        have = {(e.vehicle, e.ts_ms) for e in self.got}
        return all((r.vehicle, r.ts_ms) in have for r in self.steps[step])

    def owner_events(self) -> list[bool]:
        """Every change of the owner token so far (alive or not)."""
        while (e := self.owner.get_nowait()) is not None:
            self.owner_log.append(e.alive)
        return self.owner_log

    async def owned(self) -> bool:
        """Whether some instance owns the shard now."""
        return self.owner_events()[-1:] == [True]


def test_standby_takes_over_a_crashed_owner_and_continues_its_tracks(
    site: Site, drives: FieldData
) -> None:
    async def scenario() -> None:
        net = MemoryNetwork()
        field = _Field(site, drives, net)
        bus_a, bus_b = MemoryBus(net), MemoryBus(net)
        a = asyncio.create_task(_service(site, bus_a, "a").run())
        await _until(field.owned)
        b = asyncio.create_task(_service(site, bus_b, "b").run())
        await asyncio.sleep(0.3)
        await field.feed(0, 12)
        await _until(lambda: field.estimated(11))
        await asyncio.sleep(0.25)  # the standby has a snapshot with every report
        sa, sb = await _stats(field.bus, "a"), await _stats(field.bus, "b")
        assert (sa["role"], sa["owned"], sa["tracks"]) == ("owner", [0], 4)
        assert (sb["role"], sb["owned"], sb["standing_by"]) == ("standby", [], [0])
        assert sb.get("estimates", 0) == 0 and sb["snapshot_age_ms"]["0"] < 300
        before = {e.vehicle: e for e in field.collect()}
        await bus_a.close()  # what a crash looks like: its tokens go with it
        a.cancel()
        await field.feed(12, 14)
        await _until(lambda: field.estimated(13))
        sb = await _stats(field.bus, "b")
        assert (sb["role"], sb["owned"], sb["takeovers"], sb["tracks"]) == ("owner", [0], 1, 4)
        after = [e for e in field.collect() if e.ts_ms == field.steps[12][0].ts_ms]
        assert {e.vehicle for e in after} == set(before)
        for e in after:
            assert e.status == "confirmed"
            prev = before[e.vehicle]
            assert np.hypot(e.x_m - prev.x_m, e.y_m - prev.y_m) < 5.0
        assert field.owner_events() == [True, False, True]  # handed over, never shared
        b.cancel()
        await asyncio.gather(a, b, return_exceptions=True)

    asyncio.run(scenario())


def test_standby_replays_the_reports_after_the_last_snapshot_exactly(
    site: Site, drives: FieldData
) -> None:
    """The owner publishes no snapshot after the standby joins: the standby rebuilds every
    track from its buffered reports, and ends exactly where the owner was."""

    async def scenario() -> None:
        net = MemoryNetwork()
        field = _Field(site, drives, net)
        bus_a, bus_b = MemoryBus(net), MemoryBus(net)
        a = asyncio.create_task(_service(site, bus_a, "a", snapshot_ms=60_000).run())
        await _until(field.owned)
        b = asyncio.create_task(_service(site, bus_b, "b", snapshot_ms=60_000).run())
        await asyncio.sleep(0.3)
        await field.feed(0, 10)
        await _until(lambda: field.estimated(9))
        owner_last = {e.vehicle: e for e in field.collect() if e.ts_ms == field.steps[9][0].ts_ms}
        field.got.clear()
        await bus_a.close()
        a.cancel()
        await _until(lambda: field.estimated(9))  # replayed by the standby
        sb = await _stats(field.bus, "b")
        assert (sb["replayed"], sb["claims"], sb["takeovers"]) == (40, 1, 0)
        replayed = {e.vehicle: e for e in field.collect() if e.ts_ms == field.steps[9][0].ts_ms}
        assert replayed.keys() == owner_last.keys()
        for v, e in replayed.items():
            o = owner_last[v]
            assert (e.status, e.road) == (o.status, o.road)
            assert abs(e.x_m - o.x_m) < 1e-9 and abs(e.y_m - o.y_m) < 1e-9
        b.cancel()
        await asyncio.gather(a, b, return_exceptions=True)

    asyncio.run(scenario())


def test_two_started_together_one_owns_and_a_better_ranked_newcomer_is_handed_over(
    site: Site, drives: FieldData
) -> None:
    async def scenario() -> None:
        net = MemoryNetwork()
        field = _Field(site, drives, net)
        buses = [MemoryBus(net) for _ in range(3)]
        tasks = [
            asyncio.create_task(
                _service(site, buses[i], name, clock_ms=lambda: int(time.time() * 1000)).run()
            )
            for i, name in enumerate(["y", "x"])
        ]
        await asyncio.sleep(0.4)
        roles = {n: (await _stats(field.bus, n))["role"] for n in ["x", "y"]}
        # same start (to the millisecond, or within it): x ranks first by name, or y by time
        assert sorted(roles.values()) == ["owner", "standby"]
        owner = next(n for n, r in roles.items() if r == "owner")
        await field.feed(0, 6)
        await _until(lambda: field.estimated(5))
        # a newcomer whose clock runs a minute behind ranks first: the owner hands over
        skewed = asyncio.create_task(
            _service(site, buses[2], "z", clock_ms=lambda: int(time.time() * 1000) - 60_000).run()
        )
        tasks.append(skewed)
        await _until(lambda: _role(field, "z", "owner"))
        assert (await _stats(field.bus, owner))["role"] == "standby"
        sz = await _stats(field.bus, "z")
        assert sz["takeovers"] == 1 and sz["tracks"] == 4
        # the owner token went away before the newcomer declared it: never two owners
        assert field.owner_events() == [True, False, True]
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)

    asyncio.run(scenario())


async def _role(field: _Field, name: str, role: str) -> bool:
    return bool((await _stats(field.bus, name)).get("role") == role)


def test_restart_resumes_from_the_state_file_unless_it_is_too_old(
    site: Site, drives: FieldData, tmp_path: Path
) -> None:
    async def scenario() -> None:
        net = MemoryNetwork()
        field = _Field(site, drives, net)
        bus = MemoryBus(net)
        first = asyncio.create_task(_service(site, bus, "a", state_dir=tmp_path).run())
        await field.feed(0, 8)
        await _until(lambda: field.estimated(7))
        await asyncio.sleep(0.25)
        await bus.close()
        first.cancel()
        assert snapshot_path(tmp_path, site.id, "shard-0-of-1").exists()
        again = MemoryBus(net)
        second = asyncio.create_task(_service(site, again, "a", state_dir=tmp_path).run())
        await _until(lambda: _role(field, "a", "owner"))
        stats = await _stats(field.bus, "a")
        assert (stats["takeovers"], stats["tracks"]) == (1, 4)
        field.got.clear()
        await field.feed(8, 9)
        await _until(lambda: field.estimated(8))
        assert all(e.status == "confirmed" for e in field.collect())
        await again.close()
        second.cancel()
        # a minute later every track would have been deleted: the file is ignored
        late = MemoryBus(net)
        third = asyncio.create_task(
            _service(
                site,
                late,
                "a",
                state_dir=tmp_path,
                clock_ms=lambda: int(time.time() * 1000) + 61_000,
            ).run()
        )
        await _until(lambda: _role(field, "a", "owner"))
        stats = await _stats(field.bus, "a")
        assert (stats["takeovers"], stats["tracks"]) == (0, 0)
        third.cancel()
        await asyncio.gather(first, second, third, return_exceptions=True)

    asyncio.run(scenario())
