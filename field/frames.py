"""Station frames on the field side: what a station sends within a short window, at once.

``StationFrames`` gathers the RSSI reports of each station for ``window_ms`` from the first
one held, then publishes, per station, one ``StationFrame`` on ``field/rssi-frame/<station>``
when it holds more than one report, or the report alone on ``field/rssi/<station>``. Its
``sleep_until`` is the pacing sleep of a feeder: when the window ends before the feeder
would wake, what is held goes out first, so no report waits longer than the window. With
``window_ms=0`` every report goes out alone, at once (single-report publishing).

``Relays`` are roadside base stations that carry the reports of in-vehicle units: at a
vehicle's first report it is given one of ``count`` stations (``rsu-0`` ...), in turn, and
keeps it; each station numbers what it forwards with its own ``seq``. A station then
collects many vehicles' reports in a window, so frames form at 1 report a second a vehicle.
"""

from __future__ import annotations

import asyncio
import time
from typing import Any

from services.runtime.bus import Bus
from shared.frames import station_frame
from shared.keys import SiteKeys

__all__ = ["Relays", "StationFrames"]


class StationFrames:
    """Per-station frames of the reports published within one window (module doc)."""

    def __init__(self, bus: Bus, keys: SiteKeys, window_ms: float = 20.0) -> None:
        if window_ms < 0:
            raise ValueError("window_ms must be >= 0")
        self.bus = bus
        self.keys = keys
        self.window_s = window_ms / 1000.0
        self.frames = 0  # frames published
        self.singles = 0  # reports published alone
        self._held: dict[str, list[bytes]] = {}
        self._opened = 0.0

    @property
    def held(self) -> int:
        """Reports held, not yet published."""
        return sum(len(v) for v in self._held.values())

    async def add(self, station: str, report: bytes) -> None:
        """Hold one encoded report of ``station`` (publish it at once when not framing)."""
        if self.window_s == 0:
            await self._send(station, [report])
            return
        if not self._held:
            self._opened = time.monotonic()
        self._held.setdefault(station, []).append(report)
        if time.monotonic() - self._opened >= self.window_s:
            await self.flush()

    async def flush(self) -> None:
        """Publish everything held: a frame per station, or its one report alone."""
        held, self._held = self._held, {}
        for station, reports in held.items():
            await self._send(station, reports)

    def due_s(self) -> float | None:
        """When what is held must go out (monotonic seconds), or None when nothing is."""
        return self._opened + self.window_s if self._held else None

    async def sleep_until(self, monotonic_s: float) -> None:
        """Sleep until ``monotonic_s``; what is held goes out once its window has ended."""
        if self._held and self._opened + self.window_s <= monotonic_s:
            await self._sleep(self._opened + self.window_s)
            await self.flush()
        await self._sleep(monotonic_s)

    @staticmethod
    async def _sleep(monotonic_s: float) -> None:
        delay = monotonic_s - time.monotonic()
        if delay > 0:
            await asyncio.sleep(delay)

    async def _send(self, station: str, reports: list[bytes]) -> None:
        if len(reports) == 1:
            await self.bus.publish(self.keys.rssi_report(station), reports[0])
            self.singles += 1
        else:
            await self.bus.publish(self.keys.rssi_frame(station), station_frame(station, reports))
            self.frames += 1


class Relays:
    """Roadside base stations forwarding in-vehicle units' reports (module doc)."""

    def __init__(self, count: int, prefix: str = "rsu") -> None:
        if count < 1:
            raise ValueError("count must be >= 1")
        self.stations = [f"{prefix}-{k}" for k in range(count)]
        self._of: dict[str, str] = {}
        self._seq = dict.fromkeys(self.stations, -1)

    def station_of(self, vehicle: str) -> str:
        """The station that carries ``vehicle``'s reports."""
        station = self._of.get(vehicle)
        if station is None:
            station = self._of[vehicle] = self.stations[len(self._of) % len(self.stations)]
        return station

    def relay(self, payload: dict[str, Any]) -> dict[str, Any]:
        """The report as its station forwards it: the station's id and its next ``seq``."""
        station = self.station_of(payload["vehicle"])
        self._seq[station] += 1
        return {**payload, "station": station, "seq": self._seq[station]}
