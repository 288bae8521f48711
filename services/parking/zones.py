"""Zone and site counts, DATEX II-style status with hysteresis, and the occupancy trend.

Counts. Each zone (and the site as a whole) keeps ``total``, ``free``, ``occupied``,
``unknown`` and ``closed``. A spot change event ``old -> new`` moves one spot from one
bucket to another in its zone and in the site: O(1) per change, and always equal to a
recount of the spot states (a Hypothesis law in the tests).

Occupancy is ``occupied / (free + occupied)``: the share of the spots whose state is known
and open (an unknown spot is assumed to be like the known ones; a closed one is not
offered at all). It is 0 when no spot is known.

Status (DATEX II ``parkingSiteStatus`` style), a state machine with hysteresis so that a
zone near a threshold does not flap:

- ``full`` whenever no spot is free; a full zone leaves ``full`` only once at least
  ``full_leave_free`` spots are free (1: exactly "no free spot");
- ``almostFull`` is entered at ``occupancy >= almost_full_enter`` (0.90) and left only
  when ``occupancy < almost_full_leave`` (0.85);
- ``spacesAvailable`` otherwise.

A counter starts as if coming from ``spacesAvailable``.

Trend: the net change of the number of occupied spots (arrivals minus departures, i.e.
``free <-> occupied`` transitions only, so that a sensor outage or an operator closing a
row is not mistaken for traffic) over the last ``trend_window_ms``. It is ``increasing``
when that net change is at least ``max(trend_min_spots, ceil(trend_fraction * total))``,
``decreasing`` when it is at most minus that, else ``stable``. The window is a deque of
``(ts_ms, +-1)`` with a running sum: O(1) amortised per change. Time only moves forward:
the window ends at the latest time seen (``now_ms`` of a read, or a change's ``ts_ms``).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from enum import StrEnum
from typing import TYPE_CHECKING

from services.parking.occupancy import SpotChange, SpotState

if TYPE_CHECKING:
    from services.parking.occupancy import OccupancyBook
    from shared.site import Site

__all__ = [
    "Trend",
    "ZoneConfig",
    "ZoneCounter",
    "ZoneCounts",
    "ZoneStatus",
    "next_status",
    "recount",
]


class ZoneStatus(StrEnum):
    """DATEX II-style status of a zone or site."""

    SPACES_AVAILABLE = "spacesAvailable"
    ALMOST_FULL = "almostFull"
    FULL = "full"


class Trend(StrEnum):
    """Direction of the occupancy over the trend window."""

    INCREASING = "increasing"
    DECREASING = "decreasing"
    STABLE = "stable"


@dataclass(frozen=True)
class ZoneConfig:
    """Status thresholds (hysteresis) and the trend window."""

    almost_full_enter: float = 0.90
    almost_full_leave: float = 0.85
    full_leave_free: int = 1
    trend_window_ms: int = 15 * 60_000
    trend_fraction: float = 0.05
    trend_min_spots: int = 2

    def __post_init__(self) -> None:
        if not 0.0 < self.almost_full_leave <= self.almost_full_enter <= 1.0:
            raise ValueError("need 0 < almost_full_leave <= almost_full_enter <= 1")
        if self.full_leave_free < 1:
            raise ValueError("full_leave_free must be >= 1")
        if self.trend_window_ms <= 0 or self.trend_fraction < 0 or self.trend_min_spots < 1:
            raise ValueError("need trend_window_ms > 0, trend_fraction >= 0, trend_min_spots >= 1")


@dataclass(frozen=True, slots=True)
class ZoneCounts:
    """A snapshot of one zone (or the site): counts, occupancy, status and trend."""

    zone: str
    total: int
    free: int
    occupied: int
    unknown: int
    closed: int
    occupancy: float
    status: ZoneStatus
    trend: Trend


def next_status(status: ZoneStatus, free: int, occupied: int, config: ZoneConfig) -> ZoneStatus:
    """The status after a change of counts, from the status before (hysteresis)."""
    if free == 0 or (status == ZoneStatus.FULL and free < config.full_leave_free):
        return ZoneStatus.FULL
    ratio = occupied / (free + occupied)
    if status == ZoneStatus.SPACES_AVAILABLE:
        high = ratio >= config.almost_full_enter
    else:
        high = ratio >= config.almost_full_leave
    return ZoneStatus.ALMOST_FULL if high else ZoneStatus.SPACES_AVAILABLE


_BUCKET = {SpotState.FREE: 0, SpotState.OCCUPIED: 1, SpotState.UNKNOWN: 2, SpotState.CLOSED: 3}
_TRAFFIC = (SpotState.FREE, SpotState.OCCUPIED)


class _Tally:
    """Mutable counts, status and trend window of one zone."""

    __slots__ = ("counts", "status", "total", "window", "window_sum")

    def __init__(self) -> None:
        self.counts = [0, 0, 0, 0]  # free, occupied, unknown, closed
        self.total = 0
        self.status = ZoneStatus.SPACES_AVAILABLE
        self.window: deque[tuple[int, int]] = deque()
        self.window_sum = 0


def recount(
    spot_zones: Mapping[str, str], states: Mapping[str, SpotState]
) -> dict[str, tuple[int, int, int, int, int]]:
    """``(total, free, occupied, unknown, closed)`` per zone, counted from scratch."""
    out: dict[str, list[int]] = {}
    for spot, zone in spot_zones.items():
        row = out.setdefault(zone, [0, 0, 0, 0, 0])
        row[0] += 1
        row[1 + _BUCKET[states[spot]]] += 1
    return {z: (r[0], r[1], r[2], r[3], r[4]) for z, r in out.items()}


class ZoneCounter:
    """Counts of every zone and of the site, kept up to date from spot change events."""

    def __init__(
        self,
        spot_zones: Mapping[str, str],
        states: Mapping[str, SpotState] | None = None,
        config: ZoneConfig | None = None,
        *,
        site_id: str = "site",
        zone_ids: Iterable[str] = (),
    ) -> None:
        self.config = config or ZoneConfig()
        self.site_id = site_id
        self._zones: dict[str, _Tally] = {z: _Tally() for z in zone_ids}
        self._site = _Tally()
        self._clock = -(2**62)
        for spot, zone in spot_zones.items():
            tally = self._zones.setdefault(zone, _Tally())
            b = _BUCKET[SpotState.UNKNOWN if states is None else states[spot]]
            for t in (tally, self._site):
                t.total += 1
                t.counts[b] += 1
        for t in (*self._zones.values(), self._site):
            t.status = next_status(t.status, t.counts[0], t.counts[1], self.config)

    @classmethod
    def from_site(
        cls,
        site: Site,
        states: Mapping[str, SpotState] | None = None,
        config: ZoneConfig | None = None,
    ) -> ZoneCounter:
        """Counters for every zone of a site (spots ``unknown`` unless ``states`` given)."""
        spot_zones = {s.spot: s.zone for s in site.sensors}
        return cls(spot_zones, states, config, site_id=site.id, zone_ids=[z.id for z in site.zones])

    @classmethod
    def from_book(
        cls, book: OccupancyBook, config: ZoneConfig | None = None, *, site_id: str = "site"
    ) -> ZoneCounter:
        """Counters matching the current states of an occupancy book."""
        return cls(book.spot_zones(), book.states(), config, site_id=site_id)

    @property
    def zone_ids(self) -> tuple[str, ...]:
        """Ids of the zones counted."""
        return tuple(self._zones)

    def _trend_threshold(self, t: _Tally) -> int:
        return max(self.config.trend_min_spots, math.ceil(self.config.trend_fraction * t.total))

    def _advance(self, t: _Tally, now_ms: int) -> None:
        """Drop window entries older than the window ending at ``now_ms``."""
        horizon = now_ms - self.config.trend_window_ms
        w = t.window
        while w and w[0][0] <= horizon:
            t.window_sum -= w.popleft()[1]

    def apply(self, change: SpotChange) -> None:
        """Account for one spot change in its zone and in the site."""
        old, new = _BUCKET[change.old], _BUCKET[change.new]
        traffic = change.old in _TRAFFIC and change.new in _TRAFFIC
        delta = 1 if change.new == SpotState.OCCUPIED else -1
        self._clock = max(self._clock, change.ts_ms)
        in_window = change.ts_ms > self._clock - self.config.trend_window_ms
        for t in (self._zones[change.zone], self._site):
            t.counts[old] -= 1
            t.counts[new] += 1
            t.status = next_status(t.status, t.counts[0], t.counts[1], self.config)
            if traffic and in_window:
                t.window.append((change.ts_ms, delta))
                t.window_sum += delta
            self._advance(t, self._clock)

    def apply_many(self, changes: Iterable[SpotChange]) -> list[str]:
        """Apply changes in order; the ids of the zones they touched, in first-touch order."""
        touched: dict[str, None] = {}
        for c in changes:
            self.apply(c)
            touched[c.zone] = None
        return list(touched)

    def _snapshot(self, name: str, t: _Tally, now_ms: int) -> ZoneCounts:
        self._clock = max(self._clock, now_ms)
        self._advance(t, self._clock)
        free, occupied, unknown, closed = t.counts
        known = free + occupied
        thr = self._trend_threshold(t)
        trend = (
            Trend.INCREASING
            if t.window_sum >= thr
            else Trend.DECREASING
            if t.window_sum <= -thr
            else Trend.STABLE
        )
        return ZoneCounts(
            zone=name,
            total=t.total,
            free=free,
            occupied=occupied,
            unknown=unknown,
            closed=closed,
            occupancy=occupied / known if known else 0.0,
            status=t.status,
            trend=trend,
        )

    def counts(self, zone: str, now_ms: int) -> ZoneCounts:
        """One zone's counts, status and trend at ``now_ms``."""
        return self._snapshot(zone, self._zones[zone], now_ms)

    def site(self, now_ms: int) -> ZoneCounts:
        """The whole site's counts, status and trend (named by ``site_id``)."""
        return self._snapshot(self.site_id, self._site, now_ms)

    def all_counts(self, now_ms: int) -> dict[str, ZoneCounts]:
        """Every zone's counts at ``now_ms``."""
        return {z: self._snapshot(z, t, now_ms) for z, t in self._zones.items()}

    def free(self, zone: str) -> int:
        """Free spots in a zone now."""
        return self._zones[zone].counts[0]

    def status(self, zone: str) -> ZoneStatus:
        """A zone's status now."""
        return self._zones[zone].status
