"""The tracking service: one tracker per shard it owns, measurements in, estimates out.

It wants the shards ``shards`` (of ``n_shards``) and owns each one it wins through
liveliness (``services.tracking.ownership``): at most one instance tracks a shard, and the
others stand by. An owner subscribes to ``.../meas/<shard>``, where the gateway publishes
measurement frames (``shared.frames.MeasurementFrame``, each decoded in one pass with
msgspec), gathers the reports of the frames that arrive within one tick (``tick_ms``,
20-50 ms, on a fixed grid of ticks) into one batch for the batched engine, and publishes
the tick's estimates as one ``TrackFrame`` on ``.../tracks/shard-<k>``; while a subscriber
outside the platform follows ``.../track/<vehicle>`` keys (the bus's subscriber watch
tells), each estimate also goes on its vehicle's key. Once a second it marks silent tracks
coasting, publishes their predicted estimates, and deletes tracks silent past the deletion
time. It declares the owner token ``.../alive/tracking/shard-<k>`` of each shard it owns,
so that its ownership is visible to everyone on the bus. A malformed frame, or a malformed
report in a frame, is counted and skipped (the gateway should never let one through).
Self-calibration refits run off the loop (the ``refit`` setting; ``calibration.worker``):
one worker (a process by default) for the instance's shards, started at the first refit and
stopped with the service, so no tick waits for a refit.

Surviving a crash: every ``snapshot_ms`` an owner publishes each shard's tracker snapshot
(``Tracker.snapshot``) on ``.../snapshot/tracking/shard-<k>`` and, given a ``state_dir``,
writes it to a file there (atomically). A hot standby (``standby=True``) keeps the latest
snapshot it received and the measurement frames of the shard of the last ``buffer_ms``. When it
claims the shard it restores the newest snapshot it has (received, or from the file) and
replays the buffered reports that the snapshot does not hold (per vehicle, those
stamped after the track's last applied report), so a crash loses no report that reached
the standby. Without a standby, a restarted instance resumes from the file, unless the file
is older than the track deletion time (its tracks would all be gone). A cold standby
(``standby=False``) only waits for the shard and resumes from the file.

The stats queryable ``.../query/state/tracking/<instance>`` answers what the instance
does: its role, the shards it owns and stands by for, the age of the last snapshot of each
(published by an owner, received by a standby), its takeovers, and its counters.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from collections import Counter, deque
from collections.abc import AsyncIterator, Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import msgspec

from services.runtime.bus import (
    Bus,
    LivelinessEvent,
    Query,
    Sample,
    SubscriberWatch,
    Subscription,
    Token,
)
from services.runtime.clock import wall_ms
from services.tracking.calibration.worker import make_refitter
from services.tracking.localization.road_constraint import warm_up
from services.tracking.ownership import Candidate, Claim
from services.tracking.settings import TrackingSettings
from services.tracking.snapshot import (
    SnapshotError,
    peek,
    read_snapshot,
    snapshot_path,
    write_snapshot,
)
from services.tracking.tracker import Tracker, TrackerConfig
from shared.contracts import TrackEstimate, encode
from shared.frames import RssiLike, meas_reports, track_frame_bytes
from shared.keys import KeySpaceError, SiteKeys, parse_candidate
from shared.site import Site

__all__ = ["TrackingService"]

log = logging.getLogger("parkwise.tracking")

EventKind = Literal["meas", "snapshot", "candidate", "owner"]


@dataclass
class _Shard:
    """What the service holds for one shard it wants."""

    index: int
    scope: str  # shard-<k>-of-<n>: what its snapshots belong to
    group: str  # shard-<k>: its key chunk
    claim: Claim
    tracker: Tracker | None = None  # while it owns the shard
    owner_token: Token | None = None
    meas: Subscription[Sample] | None = None
    batch: list[Sample] = field(default_factory=list)
    buffer: deque[tuple[int, Sample]] = field(default_factory=deque)  # (arrival ms, sample)
    received: bytes | None = None  # the latest snapshot received while standing by
    received_ms: int | None = None  # its taken_ms
    published_ms: int | None = None  # taken_ms of the last snapshot published as owner
    dropped_buffer: int = 0


class TrackingService:
    """Tracks the vehicles of the shards ``shards`` (of ``n_shards``) of one site."""

    def __init__(
        self,
        site: Site,
        bus: Bus,
        settings: TrackingSettings | None = None,
        *,
        config: TrackerConfig | None = None,
        clock_ms: Callable[[], int] = wall_ms,
        buffer_ms: int | None = None,
    ) -> None:
        self.settings = settings = settings or TrackingSettings()
        self.site = site
        self.bus = bus
        self.keys = SiteKeys(site.id)
        self.shards = tuple(sorted(set(settings.shard)))
        self.n_shards = settings.shards
        self.config = config or TrackerConfig(self_calibrate=settings.self_calibrate)
        # self-calibration refits off the loop, one worker for the shards (started lazily)
        self.refitter = make_refitter(settings.refit) if self.config.self_calibrate else None
        self.tick_ms = settings.tick_ms
        self.instance = instance = settings.instance
        self.queue_size = settings.queue_size
        self.clock_ms = clock_ms
        self.standby = settings.standby
        self.state_dir = settings.state_dir
        self.snapshot_ms = snapshot_ms = settings.snapshot_ms
        self.settle_ms = settings.settle_ms
        # a standby's buffer must reach back past the last snapshot it may resume from
        self.buffer_ms = max(3000, 4 * snapshot_ms) if buffer_ms is None else buffer_ms
        self.candidate = Candidate(clock_ms(), instance)
        self.counters: Counter[str] = Counter()
        self._shards: dict[int, _Shard] = {}
        self._events: asyncio.Queue[tuple[EventKind, int, Any]] = asyncio.Queue()
        self._tasks: list[asyncio.Task[None]] = []
        self._vehicle_watch: SubscriberWatch | None = None
        self._closing: list[Subscription[Any] | Token] = []

    # -- tracking ------------------------------------------------------------------------

    def _decode(self, samples: Sequence[Sample]) -> list[RssiLike]:
        """The reports of measurement frames, in order; unusable frames and items counted."""
        reports: list[RssiLike] = []
        for s in samples:
            try:
                got, bad = meas_reports(s.payload)
            except msgspec.DecodeError:
                self.counters["bad_measurement_frames"] += 1
                continue
            if bad:
                self.counters["bad_measurements"] += bad
            reports.extend(got)
            self.counters["measurement_frames"] += 1
        return reports

    async def _apply(self, shard: int, tracker: Tracker, reports: Sequence[RssiLike]) -> int:
        if not reports:
            return 0
        estimates = tracker.step(reports, self.clock_ms())
        await self._publish_estimates(shard, estimates)
        self.counters["measurements"] += len(reports)
        self.counters["estimates"] += len(estimates)
        return len(estimates)

    async def _publish_estimates(self, shard: int, estimates: Sequence[TrackEstimate]) -> None:
        """One frame of the estimates on the shard's key; each on its vehicle's key too
        while a subscriber outside the platform follows vehicles there."""
        if not estimates:
            return
        encoded = [encode(est) for est in estimates]
        frame = track_frame_bytes(shard, self.clock_ms(), encoded)
        await self.bus.publish(self.keys.track_frame(shard), frame)
        self.counters["frames"] += 1
        if self._vehicle_watch is not None and self._vehicle_watch.matching:
            for est, payload in zip(estimates, encoded, strict=True):
                await self.bus.publish(self.keys.track(est.vehicle), payload)
            self.counters["vehicle_key_estimates"] += len(estimates)

    async def step(self, shard: int, samples: Sequence[Sample]) -> int:
        """Apply one tick's measurement frames of an owned shard; the estimates published."""
        tracker = self._shards[shard].tracker
        if tracker is None:
            raise RuntimeError(f"shard {shard} is not owned")
        return await self._apply(shard, tracker, self._decode(samples))

    async def housekeeping(self, now_ms: int) -> None:
        """Coast and delete silent tracks; publish the coasting predictions."""
        for k, sh in self._shards.items():
            if sh.tracker is None:
                continue
            sh.tracker.tick(now_ms)
            coasting = sh.tracker.coast(now_ms)
            await self._publish_estimates(k, coasting)
            self.counters["coasting_estimates"] += len(coasting)

    # -- snapshots -----------------------------------------------------------------------

    def _file(self, sh: _Shard) -> Path | None:
        return (
            None
            if self.state_dir is None
            else snapshot_path(self.state_dir, self.site.id, sh.scope)
        )

    async def publish_snapshot(self, sh: _Shard, now_ms: int) -> None:
        """Publish the snapshot of an owned shard, and write it to the state directory."""
        assert sh.tracker is not None
        data = sh.tracker.snapshot(sh.scope, taken_ms=now_ms)
        await self.bus.publish(self.keys.snapshot("tracking", sh.group), data, reliable=False)
        sh.published_ms = now_ms
        self.counters["snapshots_published"] += 1
        path = self._file(sh)
        if path is not None:
            try:
                await asyncio.to_thread(write_snapshot, path, data)
            except OSError as exc:
                self.counters["snapshot_write_errors"] += 1
                log.warning("cannot write snapshot", extra={"path": str(path), "error": str(exc)})

    def _received(self, sh: _Shard, payload: bytes) -> None:
        if sh.tracker is not None:
            self.counters["snapshots_ignored_owner"] += 1  # crossing claims (ownership doc)
            return
        try:
            taken = peek(payload).get("taken_ms")
        except SnapshotError as exc:
            self.counters["bad_snapshots"] += 1
            log.warning("bad snapshot", extra={"shard": sh.index, "error": str(exc)})
            return
        if isinstance(taken, int) and (sh.received_ms is None or taken >= sh.received_ms):
            sh.received, sh.received_ms = payload, taken
            self.counters["snapshots_received"] += 1

    def _resume_from(self, sh: _Shard, now_ms: int) -> tuple[bytes | None, str]:
        """The newest snapshot this instance has for a shard: received, or the file's."""
        best, source = sh.received, "standby"
        best_ms = sh.received_ms or 0
        path = self._file(sh)
        if path is not None:
            max_age = int(self.config.lifecycle.delete_after_s * 1000)
            try:
                data = read_snapshot(path, now_ms, max_age)
            except (SnapshotError, OSError) as exc:
                self.counters["bad_snapshot_files"] += 1
                log.warning("unusable snapshot file", extra={"path": str(path), "error": str(exc)})
                data = None
            if data is not None:
                taken = peek(data).get("taken_ms")
                if best is None or (isinstance(taken, int) and taken > best_ms):
                    best, source = data, "file"
        return best, source

    # -- ownership -----------------------------------------------------------------------

    async def _take_over(self, sh: _Shard) -> None:
        """Claim a shard: restore its newest snapshot, replay what the snapshot lacks."""
        now = self.clock_ms()
        data, source = self._resume_from(sh, now)
        tracker: Tracker | None = None
        if data is not None:
            try:
                tracker = Tracker.restore(
                    self.site, data, self.config, sh.scope, refitter=self.refitter
                )
            except SnapshotError as exc:
                self.counters["bad_snapshots"] += 1
                log.warning("cannot resume", extra={"shard": sh.index, "error": str(exc)})
        if tracker is None:
            tracker = Tracker(self.site, self.config, refitter=self.refitter)
            source = "empty"
        else:
            self.counters["takeovers"] += 1
        if sh.meas is None:
            sh.meas = self._subscribe_measurements(sh)
        sh.owner_token = self.bus.declare_token(self.keys.alive("tracking", sh.group))
        sh.claim.claimed()
        sh.tracker = tracker
        sh.received = sh.received_ms = None
        self.counters["claims"] += 1
        # the buffered reports each track has not applied yet, oldest first
        buffered = self._decode([s for _, s in sh.buffer])
        sh.buffer.clear()
        tracks = tracker.lifecycle.tracks
        replay = [
            r for r in buffered if (t := tracks.get(r.vehicle)) is None or r.ts_ms > t.last_ms
        ]
        self.counters["replayed"] += len(replay)
        log.info(
            "shard claimed",
            extra={
                "shard": sh.index,
                "resumed_from": source,
                "tracks": len(tracks),
                "replayed": len(replay),
                "took_ms": self.clock_ms() - now,
            },
        )
        await self._apply(sh.index, tracker, replay)
        await self.publish_snapshot(sh, self.clock_ms())

    async def _step_down(self, sh: _Shard) -> None:
        """Let a shard go to a better-ranked candidate, handing over a last snapshot."""
        await self.publish_snapshot(sh, self.clock_ms())
        if sh.owner_token is not None:
            sh.owner_token.close()
            sh.owner_token = None
        sh.tracker = None
        sh.claim.released()
        self.counters["step_downs"] += 1
        if not self.standby and sh.meas is not None:
            sh.meas.close()
            sh.meas = None
        log.info("shard released", extra={"shard": sh.index})

    # -- wiring --------------------------------------------------------------------------

    def _pump(self, kind: EventKind, shard: int, sub: AsyncIterator[Any]) -> None:
        async def pump() -> None:
            async for item in sub:
                self._events.put_nowait((kind, shard, item))

        self._tasks.append(asyncio.create_task(pump()))

    def _subscribe_measurements(self, sh: _Shard) -> Subscription[Sample]:
        # deep queues: a refit of the channel or a burst stalls a tick, never drops a report
        sub = self.bus.subscribe(self.keys.shard_measurements(sh.index), queue_size=self.queue_size)
        self._closing.append(sub)
        self._pump("meas", sh.index, sub)
        return sub

    def _declare(self, k: int) -> _Shard:
        group = f"shard-{k}"
        claim = Claim(self.candidate, self.clock_ms(), self.settle_ms)
        sh = _Shard(k, f"{group}-of-{self.n_shards}", group, claim)
        keys = self.keys
        watches: list[tuple[EventKind, Subscription[Any]]] = [
            ("owner", self.bus.watch_liveliness(keys.alive("tracking", group))),
            ("candidate", self.bus.watch_liveliness(keys.candidates("tracking", group))),
        ]
        if self.standby:
            snap = self.bus.subscribe(keys.snapshot("tracking", group), queue_size=4, local=False)
            watches.append(("snapshot", snap))
            sh.meas = self._subscribe_measurements(sh)
        for kind, sub in watches:
            self._closing.append(sub)
            self._pump(kind, k, sub)
        self._closing.append(
            self.bus.declare_token(keys.candidate("tracking", group, self.candidate.chunk))
        )
        return sh

    def _dispatch(self, kind: EventKind, k: int, item: Any, now_ms: int) -> None:
        sh = self._shards[k]
        if kind == "meas":
            if sh.tracker is not None:
                sh.batch.append(item)
            else:
                sh.buffer.append((now_ms, item))
        elif kind == "snapshot":
            self._received(sh, item.payload)
        elif kind == "owner":
            assert isinstance(item, LivelinessEvent)
            sh.claim.owner(item.alive)
        else:
            assert isinstance(item, LivelinessEvent)
            try:
                who = Candidate.parse(parse_candidate(item.key).candidate)
            except (KeySpaceError, ValueError):
                self.counters["bad_candidates"] += 1
                return
            sh.claim.candidate(who, item.alive)

    def _trim(self, sh: _Shard, now_ms: int) -> None:
        horizon = now_ms - self.buffer_ms
        while sh.buffer and sh.buffer[0][0] < horizon:
            sh.buffer.popleft()
            sh.dropped_buffer += 1

    # -- stats ---------------------------------------------------------------------------

    def stats(self) -> dict[str, object]:
        """What this instance does and did since it started (module doc)."""
        now = self.clock_ms()
        owned = [k for k, sh in self._shards.items() if sh.tracker is not None]
        trackers = [sh.tracker for sh in self._shards.values() if sh.tracker is not None]
        tracker_counters: Counter[str] = Counter()
        for t in trackers:
            tracker_counters.update(t.counters)
        ages: dict[str, int | None] = {}
        for k, sh in self._shards.items():
            taken = sh.published_ms if sh.tracker is not None else sh.received_ms
            ages[str(k)] = None if taken is None else now - taken
        return {
            "instance": self.instance,
            "candidate": self.candidate.chunk,
            "role": "owner" if owned else "standby",
            "shards": list(self.shards),
            "owned": owned,
            "standing_by": [k for k in self._shards if k not in owned],
            "snapshot_age_ms": ages,
            "takeovers": self.counters["takeovers"],
            "tracks": sum(len(t.lifecycle.tracks) for t in trackers),
            "buffered": sum(len(sh.buffer) for sh in self._shards.values()),
            "dropped_queue_full": sum(
                sh.meas.dropped for sh in self._shards.values() if sh.meas is not None
            ),
            **dict(self.counters),
            **dict(tracker_counters),
            **(dict(self.refitter.counters) if self.refitter is not None else {}),
        }

    async def on_stats(self, query: Query) -> bytes:
        """``.../query/state/tracking/<instance>``: ``stats()`` as a ``TrackingStats``."""
        from shared.replies import TrackingStats, encode_items

        return encode_items([TrackingStats.model_validate(self.stats())])

    # -- the loop ------------------------------------------------------------------------

    async def _gather(self) -> list[tuple[EventKind, int, Any]]:
        """The events of one tick: waits for one (a second at most), then to the tick's end."""
        events = self._events
        batch: list[tuple[EventKind, int, Any]] = []
        if events.empty():
            wait = 1.0
            now = self.clock_ms()
            left: float
            for sh in self._shards.values():  # wake for a claim or a snapshot due
                if sh.tracker is not None and sh.published_ms is not None:
                    left = sh.published_ms + self.snapshot_ms - now
                elif not sh.claim.owning and not sh.claim.settled(now):
                    left = sh.claim.declared_ms + sh.claim.settle_ms - now
                else:
                    continue
                wait = min(wait, max(left, 1) / 1000.0)
            with contextlib.suppress(TimeoutError):
                batch.append(await asyncio.wait_for(events.get(), wait))
        # ticks on a fixed grid: a report waits for the next tick boundary (on average
        # half a tick), not a whole tick after it arrived; what comes meanwhile queues up
        # and is taken at the boundary (no wake-up per report)
        loop = asyncio.get_running_loop()
        tick = self.tick_ms / 1000.0
        rest = (math.floor(loop.time() / tick) + 1) * tick - loop.time()
        if rest > 0:
            await asyncio.sleep(rest)
        while not events.empty():
            batch.append(events.get_nowait())
        return batch

    async def _tick(self, batch: Sequence[tuple[EventKind, int, Any]]) -> None:
        now = self.clock_ms()
        for kind, k, item in batch:
            self._dispatch(kind, k, item, now)
        for sh in self._shards.values():
            decision = sh.claim.decide(now)
            if decision == "claim":
                await self._take_over(sh)
            elif decision == "release":
                await self._step_down(sh)
            if sh.tracker is not None:
                samples, sh.batch = sh.batch, []
                await self._apply(sh.index, sh.tracker, self._decode(samples))
                if sh.published_ms is None or now - sh.published_ms >= self.snapshot_ms:
                    await self.publish_snapshot(sh, now)
            else:
                sh.batch.clear()
                self._trim(sh, now)

    async def start(self) -> None:
        """Load the locators' compiled kernels before serving (the service runner's start
        step; the first start after an install compiles them, which takes seconds): the
        first tick of a shard then costs what any other does."""
        began = asyncio.get_running_loop().time()
        await asyncio.to_thread(warm_up)
        took_ms = round((asyncio.get_running_loop().time() - began) * 1000)
        log.info("kernels ready", extra={"took_ms": took_ms})

    async def run(self) -> None:
        """Serve until cancelled."""
        self._shards = {k: self._declare(k) for k in self.shards}
        self._vehicle_watch = self.bus.watch_subscribers(self.keys.tracks())
        stats = self.bus.declare_queryable(
            self.keys.state("tracking", self.instance), self.on_stats
        )
        last_housekeeping = self.clock_ms()
        try:
            while True:
                batch = await self._gather()
                try:
                    await self._tick(batch)
                    now = self.clock_ms()
                    if now - last_housekeeping >= 1000:
                        last_housekeeping = now
                        await self.housekeeping(now)
                except Exception:  # one bad tick must not stop tracking
                    self.counters["internal_errors"] += 1
                    log.exception("tracking tick failed")
        finally:
            for t in self._tasks:
                t.cancel()
            for sh in self._shards.values():
                if sh.owner_token is not None:
                    sh.owner_token.close()
            for handle in self._closing:
                handle.close()
            self._vehicle_watch.close()
            stats.close()
            if self.refitter is not None:
                self.refitter.close()
