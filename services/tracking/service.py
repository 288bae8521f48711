"""The tracking service: one tracker per shard, measurements in, track estimates out.

It subscribes to ``.../meas/<shard>/**`` for each shard it owns, gathers the measurements
that arrive within one tick (``tick_ms``, 20-50 ms, on a fixed grid of ticks) into one batch
for the batched engine, and publishes one ``TrackEstimate`` per update on
``.../track/<vehicle>``. Once a second it marks silent tracks coasting, publishes their
predicted estimates, and deletes tracks silent past the deletion time. It declares a
liveliness token per shard it owns, so that its ownership of a shard is visible to everyone
on the bus. A malformed measurement is counted and skipped (the gateway should never let one
through).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections import Counter
from collections.abc import Callable, Sequence

import orjson

from services.bus import Bus, Query, Sample, Subscription, Token
from services.tracking.tracker import Tracker, TrackerConfig
from shared.contracts import ContractError, RssiReport, decode, encode
from shared.keys import SiteKeys
from shared.site import Site

__all__ = ["TrackingService"]

log = logging.getLogger("parkwise.tracking")


def _wall_ms() -> int:
    return time.time_ns() // 1_000_000


class TrackingService:
    """Tracks the vehicles of the shards ``shards`` (of ``n_shards``) of one site."""

    def __init__(
        self,
        site: Site,
        bus: Bus,
        *,
        shards: Sequence[int] = (0,),
        n_shards: int = 1,
        config: TrackerConfig | None = None,
        tick_ms: int = 20,
        instance: str = "tracking",
        queue_size: int = 200_000,
        clock_ms: Callable[[], int] = _wall_ms,
    ) -> None:
        if n_shards < 1 or not shards or any(not 0 <= s < n_shards for s in shards):
            raise ValueError(f"shards {list(shards)} must be in [0, {n_shards})")
        if not 1 <= tick_ms <= 1000:
            raise ValueError("tick_ms must be in [1, 1000]")
        self.site = site
        self.bus = bus
        self.keys = SiteKeys(site.id)
        self.shards = tuple(sorted(set(shards)))
        self.n_shards = n_shards
        self.tick_ms = tick_ms
        self.instance = instance
        self.queue_size = queue_size
        self._subs: list[Subscription[Sample]] = []
        self.clock_ms = clock_ms
        self.tracker = Tracker(site, config)
        self.counters: Counter[str] = Counter()
        self._tokens: list[Token] = []
        self._last_stats_ms = 0

    async def step(self, samples: Sequence[Sample]) -> int:
        """Apply one tick's measurements; returns the number of estimates published."""
        reports: list[RssiReport] = []
        for s in samples:
            try:
                reports.append(decode(RssiReport, s.payload))
            except ContractError as exc:
                self.counters[f"bad_measurement_{exc.reason}"] += 1
        if not reports:
            return 0
        estimates = self.tracker.step(reports, self.clock_ms())
        for est in estimates:
            await self.bus.publish(self.keys.track(est.vehicle), encode(est))
        self.counters["measurements"] += len(reports)
        self.counters["estimates"] += len(estimates)
        return len(estimates)

    async def housekeeping(self, now_ms: int) -> None:
        """Coast and delete silent tracks; publish the coasting predictions."""
        self.tracker.tick(now_ms)
        if now_ms - self._last_stats_ms >= 10_000:
            self._last_stats_ms = now_ms
            log.info(
                "stats",
                extra={
                    "tracks": len(self.tracker.lifecycle.tracks),
                    **dict(self.counters),
                    **dict(self.tracker.counters),
                },
            )
        for est in self.tracker.coast(now_ms):
            await self.bus.publish(self.keys.track(est.vehicle), encode(est))
            self.counters["coasting_estimates"] += 1

    def stats(self) -> dict[str, object]:
        """What this instance did since it started: tracks, measurements, estimates, drops."""
        return {
            "instance": self.instance,
            "shards": list(self.shards),
            "tracks": len(self.tracker.lifecycle.tracks),
            "dropped_queue_full": sum(sub.dropped for sub in self._subs),
            **dict(self.counters),
            **dict(self.tracker.counters),
        }

    async def on_stats(self, query: Query) -> bytes:
        """``.../query/state/tracking/<instance>``: ``stats()`` as JSON."""
        return orjson.dumps([self.stats()])

    async def run(self) -> None:
        """Serve until cancelled."""
        # deep queues: a refit of the channel or a burst stalls a tick, never drops a report
        subs = [
            self.bus.subscribe(self.keys.shard_measurements(s), queue_size=self.queue_size)
            for s in self.shards
        ]
        self._subs = subs
        self._tokens = [
            self.bus.declare_token(self.keys.alive("tracking", f"shard-{s}")) for s in self.shards
        ]
        stats = self.bus.declare_queryable(
            self.keys.state("tracking", self.instance), self.on_stats
        )
        queue: asyncio.Queue[Sample] = asyncio.Queue()

        async def pump(sub: object) -> None:
            async for sample in sub:  # type: ignore[attr-defined]
                queue.put_nowait(sample)

        pumps = [asyncio.create_task(pump(s)) for s in subs]
        last_housekeeping = self.clock_ms()
        try:
            while True:
                batch: list[Sample] = []
                if queue.empty():
                    with contextlib.suppress(TimeoutError):  # wake once a second at least
                        batch.append(await asyncio.wait_for(queue.get(), 1.0))
                # ticks on a fixed grid: a report waits for the next tick boundary (on
                # average half a tick), not a whole tick after it arrived
                tick = self.tick_ms / 1000.0
                now_s = asyncio.get_running_loop().time()
                deadline = (math.floor(now_s / tick) + 1) * tick
                while True:
                    while not queue.empty():
                        batch.append(queue.get_nowait())
                    left = deadline - asyncio.get_running_loop().time()
                    if left <= 0:
                        break
                    try:
                        batch.append(await asyncio.wait_for(queue.get(), left))
                    except TimeoutError:
                        break
                try:
                    await self.step(batch)
                    now = self.clock_ms()
                    if now - last_housekeeping >= 1000:
                        last_housekeeping = now
                        await self.housekeeping(now)
                except Exception:  # one bad tick must not stop tracking
                    self.counters["internal_errors"] += 1
                    log.exception("tracking tick failed")
        finally:
            log.info("final stats", extra=self.stats())
            for t in pumps:
                t.cancel()
            for s in subs:
                s.close()
            for tok in self._tokens:
                tok.close()
            stats.close()
