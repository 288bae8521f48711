"""The gateway service: field reports in from the bus, accepted ones out, refusals published.

For every message under ``parkwise/<site>/field/**``:

- an RSSI report comes alone (``field/rssi/<station>``) or in a station frame
  (``field/rssi-frame/<station>``, ``shared.frames.StationFrame``): a frame is checked
  whole, then each of its reports on its own, exactly as a single one, so that a bad
  report is refused alone and the rest of its frame goes on;
- an accepted RSSI report is buffered, its bytes unchanged, for its vehicle's tracking
  shard (``shard_of(vehicle, shards)``); every ``frame_ms``, and as soon as a shard holds
  ``frame_max_reports``, each shard's buffer goes out as one ``MeasurementFrame`` on
  ``.../meas/<shard>`` (the accepted bytes joined, not encoded again); what is buffered
  goes out too when the service stops;
- an accepted occupancy report is numbered in the gateway's journal (``gateway.journal``)
  and published as an ``OccupancyEntry`` on the occupancy-change key of its sensor; once a
  second the journal head goes out on ``.../journal/<instance>`` and
  ``.../query/journal/<instance>`` answers with the entries after a given number, so that
  the parking service recovers whatever a restart or a lost link made it miss;
- a refused message is published as a ``Reject`` on ``.../reject/<kind>/<reason>`` and
  counted by reason. Nothing a field device sends can stop the loop: every message is
  handled on its own and an unexpected error is logged, counted and survived.

It runs on the service runner (``services.runtime.service``), which holds its token
``.../alive/gateway/<instance>``. It answers ``.../query/state/rejects`` with its counts
since start (accepted, refused by kind and reason, and the messages on keys outside the
key space: ``bad_keys``, a malformed field key, and ``ignored_keys``, a key of no field
kind) and the most recent refusals.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections import Counter, deque
from collections.abc import Callable
from typing import Any, TypeVar

from gateway.journal import Journal, entry_bytes, page_bytes
from gateway.settings import GatewaySettings
from gateway.validation import FieldValidator, Refusal
from services.runtime.bus import Bus, BusError, Query, QueryRefused
from services.runtime.clock import wall_ms
from shared.contracts import JournalHead, Reject, encode
from shared.frames import join_frame, meas_frame_head
from shared.ids import is_identifier
from shared.keys import (
    KeySpaceError,
    SiteKeys,
    parse_occupancy_report,
    parse_rssi_frame,
    parse_rssi_report,
    shard_of,
)
from shared.site import Site

__all__ = ["GatewayService"]

log = logging.getLogger("parkwise.gateway")

R = TypeVar("R")

# shared.contracts.Identifier: what a Reject may name as its source


def _reject_source(*candidates: str | None) -> str | None:
    """The first candidate that is an identifier (a Reject's source must be one), else None."""
    return next((c for c in candidates if c and is_identifier(c)), None)


class GatewayService:
    """Validates field reports of one site and routes them on."""

    def __init__(
        self,
        site: Site,
        bus: Bus,
        settings: GatewaySettings | None = None,
        *,
        clock_ms: Callable[[], int] = wall_ms,
    ) -> None:
        self.settings = settings = settings or GatewaySettings()
        self.site = site
        self.bus = bus
        self.keys = SiteKeys(site.id)
        self.shards = settings.shards
        self.validator = FieldValidator(site, settings.limits)
        self.clock_ms = clock_ms
        self.counters: Counter[str] = self.validator.counters
        self.instance = settings.instance
        self._sources: dict[str, str] = {}
        self._shard_of: dict[str, int] = {}
        self._meas_keys = [self.keys.measurement_frame(k) for k in range(self.shards)]
        self._pending: list[list[bytes]] = [[] for _ in range(self.shards)]
        self._frame_head = meas_frame_head(self.instance)
        self._held = asyncio.Event()  # set once a report waits for its frame
        self._subscription: Any = None
        self.started_ms = clock_ms()
        self.recent: deque[Reject] = deque(maxlen=100)
        self.refused: Counter[tuple[str, str]] = Counter()
        self.journal = Journal(self.started_ms, settings.journal_capacity)

    async def handle(self, key: str, payload: bytes) -> bool:
        """Handle one field message; whether it was accepted."""
        now = self.clock_ms()
        try:
            if "/field/rssi/" in key:
                rssi = await self._checked(
                    key, payload, now, parse_rssi_report, self.validator.check_rssi
                )
                if rssi is None:
                    return False
                await self._route(rssi.vehicle, payload)
                return True
            if "/field/rssi-frame/" in key:
                return await self._frame(key, payload, now) > 0
            if "/field/occupancy/" in key:
                occupancy = await self._checked(
                    key, payload, now, parse_occupancy_report, self.validator.check_occupancy
                )
                if occupancy is None:
                    return False
                n = self.journal.append(occupancy.sensor, payload)
                entry = entry_bytes(self.instance, self.journal.epoch, n, payload)
                await self.bus.publish(self.keys.occupancy_change(occupancy.sensor), entry)
                return True
            self.counters["ignored_keys"] += 1
            return False
        except KeySpaceError as exc:
            self.counters["bad_keys"] += 1
            log.warning(
                "field message on a key outside the key space",
                extra={"key": key, "error": str(exc)},
            )
            return False

    async def _frame(self, key: str, payload: bytes, now: int) -> int:
        """Split a station frame: each report checked and routed on its own; how many went on."""
        station = self._source_of(key, parse_rssi_frame)
        items = self.validator.check_frame(payload, station)
        if isinstance(items, Refusal):
            await self._reject(items, key, payload, station, now)
            return 0
        accepted = 0
        check = self.validator.check_rssi
        for raw in items:
            item = bytes(raw)
            rssi = check(item, now, station)
            if isinstance(rssi, Refusal):
                await self._reject(rssi, key, item, station, now)
                continue
            await self._route(rssi.vehicle, item)
            accepted += 1
        return accepted

    async def _route(self, vehicle: str, item: bytes) -> None:
        """Buffer an accepted report for its shard; a full buffer goes out at once."""
        shard = self._shard_of.get(vehicle)
        if shard is None:
            if len(self._shard_of) >= 100_000:  # bounded, as the other caches
                self._shard_of.clear()
            shard = self._shard_of[vehicle] = shard_of(vehicle, self.shards)
        pending = self._pending[shard]
        pending.append(item)
        self._held.set()
        if len(pending) >= self.settings.frame_max_reports:
            await self._flush_shard(shard)

    async def _flush_shard(self, shard: int) -> None:
        items = self._pending[shard]
        if not items:
            return
        self._pending[shard] = []
        self.counters["meas_frames"] += 1
        await self.bus.publish(self._meas_keys[shard], join_frame(self._frame_head, items))

    async def flush(self) -> None:
        """Publish every shard's buffered reports now, one frame a shard."""
        for shard in range(self.shards):
            await self._flush_shard(shard)

    def pending(self) -> int:
        """Accepted reports buffered and not yet published."""
        return sum(len(p) for p in self._pending)

    async def _frames(self) -> None:
        """Publish the frames ``frame_ms`` after a report came to wait (idle: no wake-ups)."""
        period = self.settings.frame_ms / 1000
        while True:
            await self._held.wait()
            await asyncio.sleep(period)
            self._held.clear()  # before the flush: what comes meanwhile sets it again
            try:
                await self.flush()
            except BusError as exc:
                self.counters["frame_errors"] += 1
                log.warning("measurement frame not sent", extra={"error": str(exc)})

    async def _checked(
        self,
        key: str,
        payload: bytes,
        now: int,
        parse: Callable[[str], Any],
        check: Callable[[bytes, int, str], R | Refusal],
    ) -> R | None:
        """What ``check`` accepts of a message from the source its key names (``parse``), or
        None once its refusal is published."""
        source = self._source_of(key, parse)
        out = check(payload, now, source)
        if isinstance(out, Refusal):
            await self._reject(out, key, payload, source, now)
            return None
        return out

    def _source_of(self, key: str, parse: Callable[[str], Any]) -> str:
        """The station or sensor a field key names (parsed once per key)."""
        source = self._sources.get(key)
        if source is None:
            parsed = parse(key)
            source = self._remember(self._sources, key, parsed[-1])
        return source

    @staticmethod
    def _remember(cache: dict[str, str], key: str, value: str) -> str:
        if len(cache) >= 100_000:  # bounded: a flood of new ids cannot grow it forever
            cache.clear()
        cache[key] = value
        return value

    async def _reject(
        self, refusal: Refusal, key: str, payload: bytes, key_source: str, now: int
    ) -> None:
        reject = Reject(
            kind="rssi" if refusal.kind == "rssi" else "occupancy",
            reason=str(refusal.reason),
            detail=refusal.detail[:500],
            source=_reject_source(refusal.source, key_source),
            key=key[:500],
            size_bytes=len(payload),
            gateway_ms=now,
        )
        self.recent.append(reject)
        self.refused[(reject.kind, reject.reason)] += 1
        await self.bus.publish(self.keys.reject(reject.kind, reject.reason), encode(reject))

    async def on_rejects(self, query: Query) -> bytes:
        """The counts since start and the newest refusals, newest first (``RejectStats``)."""
        from shared.replies import ReasonCount, RejectStats, encode_items

        stats = RejectStats(
            since_ms=self.started_ms,
            ts_ms=self.clock_ms(),
            accepted_rssi=self.counters["accepted_rssi"],
            accepted_occupancy=self.counters["accepted_occupancy"],
            refused=sum(self.refused.values()),
            # messages on keys outside the key space: no source to refuse to
            bad_keys=self.counters["bad_keys"],
            ignored_keys=self.counters["ignored_keys"],
            by_reason=tuple(
                ReasonCount.model_validate({"kind": kind, "reason": reason, "count": n})
                for (kind, reason), n in sorted(self.refused.items())
            ),
            recent=tuple(reversed(self.recent)),
        )
        return encode_items([stats])

    def head(self) -> bytes:
        """The journal head as a ``JournalHead`` heartbeat."""
        return encode(
            JournalHead(
                gateway=self.instance,
                epoch=self.journal.epoch,
                head=self.journal.head,
                ts_ms=self.clock_ms(),
            )
        )

    async def on_journal(self, query: Query) -> bytes:
        """``.../query/journal/<instance>?after=N;epoch=E;limit=L``: a ``JournalPage``."""
        try:
            after = int(query.params.get("after", "0"))
            epoch = int(query.params["epoch"]) if "epoch" in query.params else None
            limit = min(int(query.params.get("limit", "5000")), 50_000)
        except ValueError as exc:
            from shared.replies import RefusalCode, refusal

            detail = "after, epoch and limit must be integers"
            raise QueryRefused(refusal(RefusalCode.INVALID, detail)) from exc
        self.counters["journal_queries"] += 1
        return page_bytes(self.instance, self.journal.after(after, epoch, limit))

    async def _heartbeats(self) -> None:
        key = self.keys.journal_head(self.instance)
        while True:
            try:
                await self.bus.publish(key, self.head())
            except BusError as exc:  # the next one goes out anyway: they are what shows a gap
                self.counters["heartbeat_errors"] += 1
                log.warning("journal heartbeat not sent", extra={"error": str(exc)})
            await asyncio.sleep(self.settings.heartbeat_ms / 1000)

    def stats(self) -> dict[str, int]:
        """The counters since start (the messages a full queue dropped among them)."""
        if self._subscription is not None:
            self.counters["dropped_queue_full"] = self._subscription.dropped
        return dict(self.counters)

    async def start(self) -> None:
        """Nothing to restore before serving (the service runner's start step)."""

    async def run(self) -> None:
        """Consume the site's field reports until the subscription ends."""
        # a deep queue absorbs bursts of field traffic; what overflows it is counted
        with (
            self.bus.declare_queryable(self.keys.state_queryable("rejects"), self.on_rejects),
            self.bus.declare_queryable(self.keys.journal_query(self.instance), self.on_journal),
            self.bus.subscribe(
                self.keys.field_reports(), local=False, queue_size=self.settings.queue_size
            ) as samples,
        ):
            self._subscription = samples
            heartbeats = asyncio.create_task(self._heartbeats())
            frames = asyncio.create_task(self._frames())
            try:
                await self._consume(samples)
            finally:
                for task in (heartbeats, frames):
                    task.cancel()
                    with contextlib.suppress(asyncio.CancelledError):
                        await task
                # nothing accepted is lost at a stop: the last frames go out first
                try:
                    await self.flush()
                except BusError as exc:
                    log.warning("last measurement frames not sent", extra={"error": str(exc)})

    async def _consume(self, samples: Any) -> None:
        async for sample in samples:
            try:
                await self.handle(sample.key, bytes(sample.payload))
            except Exception:  # a bug must not stop the door for field data
                self.counters["internal_errors"] += 1
                log.exception("gateway failed on a message", extra={"key": sample.key})
