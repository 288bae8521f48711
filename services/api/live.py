"""What the API follows on the bus: estimates, spot, zone and panel changes, refusals.

Every publication becomes one WebSocket frame, built once (``{"type": .., "data": ..}``
around the payload as it came, which is already the wire contract's JSON) and offered to
the hub's topics. The latest estimate of each vehicle, with a short trail, is kept for the
REST reads and for the snapshot a new subscriber gets; everything else is asked of its
owner (parking, gateway) when needed. That cache is rebuilt from the bus after a restart,
so any number of API replicas can serve the same site.

Across a router restart the subscriptions come back by themselves (Zenoh re-declares
them), but the changes published while this process was cut off are gone. The parking
service's liveliness token tells when that may have happened: it goes away when the link
to the router (or parking) is lost, and comes back with it. Each time it comes back
``on_parking_back`` runs (the app sends every client a fresh snapshot of its zone and
panel topics), once parking's state queryables are reachable again.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections import deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field

import msgspec
import orjson

from services.api.hub import Hub
from services.api.metrics import ApiMetrics
from services.runtime.bus import Bus, LivelinessEvent, Sample, Subscription
from shared.contracts import ContractError
from shared.frames import EstimateHead, decode_estimate_head, frame_items
from shared.keys import SiteKeys

__all__ = ["LiveState", "VehicleEntry"]

log = logging.getLogger("parkwise.api")

_KINDS = ("track", "spot", "zone", "panel", "reject")


@dataclass(slots=True)
class VehicleEntry:
    """The latest estimate of one vehicle (as received, parsed when asked for) and its
    trail."""

    payload: bytes
    ts_ms: int
    received_s: float
    trail: deque[tuple[int, float, float]] = field(default_factory=lambda: deque(maxlen=120))
    _data: dict[str, object] | None = None

    @property
    def data(self) -> dict[str, object]:
        """The estimate's parsed form (parsed once, at the first ask)."""
        if self._data is None:
            self._data = orjson.loads(self.payload)
        return self._data

    def update(self, payload: bytes, ts_ms: int, received_s: float) -> None:
        self.payload, self.ts_ms, self.received_s, self._data = payload, ts_ms, received_s, None


class LiveState:
    """The bus subscriptions of one API process."""

    def __init__(
        self,
        bus: Bus,
        keys: SiteKeys,
        hub: Hub,
        metrics: ApiMetrics,
        max_age_s: float,
        on_parking_back: Callable[[], Awaitable[None]] | None = None,
    ) -> None:
        self.bus = bus
        self.on_parking_back = on_parking_back
        self.parking_alive = False
        self.parking_returns = 0  # how many times parking's token came back (start included)
        self._watch: Subscription[LivelinessEvent] | None = None
        self.keys = keys
        self.hub = hub
        self.metrics = metrics
        self.max_age_s = max_age_s
        self.vehicles: dict[str, VehicleEntry] = {}
        self._tasks: list[asyncio.Task[None]] = []
        self._subs: list[Subscription[Sample]] = []
        self._in = {k: metrics.bus_in.labels(k) for k in _KINDS}
        self._bad = {k: metrics.bus_bad.labels(k) for k in _KINDS}
        self.received = 0

    def start(self) -> None:
        k = self.keys
        plan = [
            ("track", k.track_frames(), None),  # frames: no parse of the whole (below)
            ("spot", k.spots(), self._on_spot),
            ("zone", k.zones(), self._on_zone),
            ("panel", k.panels(), self._on_panel),
            ("reject", k.rejects(), self._on_reject),
        ]
        for kind, expr, handler in plan:
            sub = self.bus.subscribe(expr, queue_size=100_000)
            self._subs.append(sub)
            self._tasks.append(asyncio.create_task(self._consume(kind, sub, handler)))
        self._tasks.append(asyncio.create_task(self._expire()))
        self._watch = self.bus.watch_liveliness(k.alive_watch("parking"))
        self._tasks.append(asyncio.create_task(self._follow_parking(self._watch)))

    async def stop(self) -> None:
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await t
        for s in self._subs:
            s.close()
        if self._watch is not None:
            self._watch.close()
            self._watch = None
        self._tasks.clear()
        self._subs.clear()

    async def _follow_parking(self, watch: Subscription[LivelinessEvent]) -> None:
        """Parking's tokens: from none to one is a return, after which ``on_parking_back``."""
        alive: set[str] = set()
        async for event in watch:
            if not event.alive:
                alive.discard(event.key)
                self.parking_alive = bool(alive)
                if not alive:
                    log.warning("parking unreachable", extra={"key": event.key})
                continue
            back = not alive
            alive.add(event.key)
            self.parking_alive = True
            if not back:
                continue
            self.parking_returns += 1
            if self.parking_returns > 1:
                log.info("parking reachable again", extra={"returns": self.parking_returns})
            if self.on_parking_back is None:
                continue
            try:
                # its queryables are declared with its token, but may reach us just after it
                await self.bus.wait_for_queryables(self.keys.state("zones"), timeout_s=2.0)
                await self.on_parking_back()
            except Exception:  # a failed refresh must not stop the watch
                log.exception("refreshing the clients after parking came back failed")

    async def _consume(self, kind: str, sub: Subscription[Sample], handler: object) -> None:
        """Each message to ``handler(key, payload, data)``, its JSON parsed; None: a track
        frame to ``_on_track_frame``, which takes each estimate on its own."""
        counter, bad = self._in[kind], self._bad[kind]
        fn = handler  # bound method: (key, payload, data) -> None
        async for sample in sub:
            counter.inc()
            self.received += 1
            payload = bytes(sample.payload)
            if fn is None:
                try:
                    self._on_track_frame(payload)
                except ContractError:
                    bad.inc()
                except Exception:  # a bug here must not stop the feed
                    bad.inc()
                    log.exception("api failed on a track frame", extra={"key": sample.key})
                continue
            try:
                data = orjson.loads(payload)
            except orjson.JSONDecodeError:
                bad.inc()
                continue
            if not isinstance(data, dict):
                bad.inc()
                continue
            try:
                fn(sample.key, payload, data)  # type: ignore[operator]
            except (KeyError, TypeError, ValueError):
                bad.inc()
            except Exception:  # a bug here must not stop the feed
                bad.inc()
                log.exception("api failed on a bus message", extra={"key": sample.key})

    @staticmethod
    def frame(kind: str, payload: bytes) -> str:
        return '{"type":"' + kind + '","data":' + payload.decode() + "}"

    def _on_track_frame(self, payload: bytes) -> None:
        """A tracking shard's frame: each estimate taken on its own, from its head (a bad
        one counted); ``ContractError`` if the payload is no track frame."""
        bad = self._bad["track"]
        batch: list[tuple[tuple[str, ...], str]] = []
        for item in frame_items(payload, "estimates"):
            try:
                vehicle = self._on_track(item, decode_estimate_head(item))
            except msgspec.DecodeError:
                bad.inc()
                continue
            if vehicle is not None:
                batch.append(((f"vehicle:{vehicle}", "vehicles", "all"), item.decode()))
        if batch:
            self.hub.publish_batch("tracks", batch)

    def _on_track(self, payload: bytes, head: EstimateHead) -> str | None:
        """Keep a vehicle's estimate if it is its newest: its vehicle, else None."""
        vehicle, ts = head.vehicle, head.ts_ms
        entry = self.vehicles.get(vehicle)
        now = time.monotonic()
        if entry is None:
            entry = self.vehicles[vehicle] = VehicleEntry(payload, ts, now)
        elif ts >= entry.ts_ms:
            entry.update(payload, ts, now)
        else:
            return None  # older than what we have
        entry.trail.append((ts, head.lat, head.lon))
        return vehicle

    def _on_spot(self, key: str, payload: bytes, data: dict[str, object]) -> None:
        zone = data["zone"]
        self.hub.publish((f"zone:{zone}", "all"), self.frame("spot", payload))

    def _on_zone(self, key: str, payload: bytes, data: dict[str, object]) -> None:
        zone = key.rsplit("/", 1)[1]
        self.hub.publish((f"zone:{zone}", "all"), self.frame("zone", payload))

    def _on_panel(self, key: str, payload: bytes, data: dict[str, object]) -> None:
        panel = key.rsplit("/", 1)[1]
        self.hub.publish((f"panel:{panel}", "all"), self.frame("panel", payload))

    def _on_reject(self, key: str, payload: bytes, data: dict[str, object]) -> None:
        _, _, kind, reason = key.rsplit("/", 3)
        self.metrics.rejects.labels(kind, reason).inc()
        self.hub.publish(("rejects", "all"), self.frame("reject", payload))

    async def _expire(self) -> None:
        while True:
            await asyncio.sleep(5.0)
            cut = time.monotonic() - self.max_age_s
            for v in [v for v, e in self.vehicles.items() if e.received_s < cut]:
                del self.vehicles[v]

    def latest(self, vehicle: str) -> VehicleEntry | None:
        entry = self.vehicles.get(vehicle)
        if entry is None or entry.received_s < time.monotonic() - self.max_age_s:
            return None
        return entry
