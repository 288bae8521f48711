"""Spot occupancy: the state of every spot from sensor reports and operator actions.

Each spot has one sensor (the site guarantees it). A spot is in one of four states:

- ``closed``: an operator closed it; this wins over everything until it is reopened.
  Sensor reports keep being recorded while it is closed, and on reopening the spot takes
  the state they say (or ``unknown``).
- ``unknown``: its sensor never reported, or has been silent for at least
  ``silence_timeout_ms`` (on the sensor's own report times), or reports of it may have
  been lost (``doubt``: a gap in the gateway's journal that could not be recovered) and
  no newer report has come since.
- ``occupied`` / ``free``: what the newest report of its sensor says.

Ordering. A report is ordered by its key ``(ts_ms, seq, occupied, battery_v)``: the time
first (the gateway bounds it to a skew of gateway time, and a sensor that restarts resets
``seq`` but not the clock), then the sequence number, then the content (only so that two
different reports with the same ``(ts_ms, seq)`` still resolve the same way whatever
order they arrive in). A report whose key is below the newest accepted one is *stale*,
one whose key equals it a *duplicate*: neither changes anything. So applying a report
twice is a no-op, and any permutation or duplication of a stream leaves every spot in the
state of the sorted, de-duplicated stream: the state of a sensor is a function of its
largest-key report and of ``now_ms``. (The battery voltage is the one of the newest
accepted report that carried one; only a stream whose newest report lacks it while an
older one carries it, delivered late, depends on the order.)

Gaps. A report carries the full state of its spot, not a delta, so a gap in ``seq``
(missed reports) is recovered by the report that reveals it: the gap is counted in the
sensor's health (``missed``) and the state follows the new report. What cannot be
recovered is silence: with no newer report the spot is ``unknown``. A lower ``seq`` with
a newer time is a sensor restart (counted).

Silence is found by ``expire(now_ms)``: a min-heap of deadlines ``ts_ms + timeout``, one
entry per accepted report, popped in order (an entry superseded by a newer report of the
same sensor is skipped), so a sweep costs O(log n) per report, not O(n) per call.

Every state change is returned as a ``SpotChange`` event (spot, old, new, ts_ms, cause)
for the service to persist and publish; the book itself is pure and deterministic given
the ``now_ms`` passed in.
"""

from __future__ import annotations

import heapq
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import TYPE_CHECKING, Literal

from services.parking.deadlines import pop_due
from shared.contracts import OccupancyReport

if TYPE_CHECKING:
    from shared.site import Site

__all__ = [
    "ApplyResult",
    "ChangeCause",
    "OccupancyBook",
    "OccupancyConfig",
    "Rejection",
    "SensorHealth",
    "SpotChange",
    "SpotRecord",
    "SpotSpec",
    "SpotState",
]


class SpotState(StrEnum):
    """The state of one parking spot."""

    FREE = "free"
    OCCUPIED = "occupied"
    UNKNOWN = "unknown"
    CLOSED = "closed"


class ChangeCause(StrEnum):
    """Why a spot changed state."""

    REPORT = "report"  # a sensor report
    SILENCE = "silence"  # the sensor went silent past the timeout
    CLOSE = "close"  # an operator closed the spot
    REOPEN = "reopen"  # an operator reopened it
    GAP = "gap"  # reports of its sensor may have been lost: unknown until the next one


Rejection = Literal["duplicate", "stale", "unknown_sensor"]

_ReportKey = tuple[int, int, bool, float]


@dataclass(frozen=True, slots=True)
class SpotSpec:
    """A spot, its zone and the sensor under it."""

    spot: str
    zone: str
    sensor: str


@dataclass(frozen=True, slots=True)
class SpotChange:
    """One transition of a spot's state; ``sensor``/``seq`` name the report behind it."""

    spot: str
    zone: str
    old: SpotState
    new: SpotState
    ts_ms: int
    cause: ChangeCause
    sensor: str | None = None
    seq: int | None = None


@dataclass(frozen=True, slots=True)
class ApplyResult:
    """The outcome of applying one report: accepted or why not, and the changes it made."""

    accepted: bool
    changes: tuple[SpotChange, ...] = ()
    reason: Rejection | None = None
    missed: int = 0  # reports skipped in seq between the previous accepted one and this


@dataclass(frozen=True, slots=True)
class SensorHealth:
    """A sensor's health: last report, battery, silence and counters."""

    sensor: str
    spot: str
    last_seq: int | None
    last_ts_ms: int | None
    battery_v: float | None
    silent: bool
    reports: int
    duplicates: int
    stale: int
    missed: int
    restarts: int


@dataclass(frozen=True, slots=True)
class SpotRecord:
    """What a spot needs to be persisted and restored: operator flag and last report."""

    spot: str
    sensor: str
    closed: bool
    occupied: bool | None
    last_seq: int | None
    last_ts_ms: int | None
    battery_v: float | None
    doubtful: bool = False


@dataclass(frozen=True)
class OccupancyConfig:
    """Occupancy rules: how long a sensor may stay silent before its spot is unknown."""

    silence_timeout_ms: int = 30 * 60_000

    def __post_init__(self) -> None:
        if self.silence_timeout_ms <= 0:
            raise ValueError("silence_timeout_ms must be positive")


class _Sensor:
    """Mutable per-sensor bookkeeping."""

    __slots__ = (
        "battery_v",
        "doubtful",
        "duplicates",
        "key",
        "missed",
        "reports",
        "restarts",
        "stale",
    )

    def __init__(self) -> None:
        self.key: _ReportKey | None = None
        self.battery_v: float | None = None
        self.doubtful = False
        self.reports = 0
        self.duplicates = 0
        self.stale = 0
        self.missed = 0
        self.restarts = 0


def _key(report: OccupancyReport) -> _ReportKey:
    """The total order of a sensor's reports."""
    battery = -1.0 if report.battery_v is None else float(report.battery_v)
    return (report.ts_ms, report.seq, report.occupied, battery)


class OccupancyBook:
    """The state of every spot of a site, updated by reports, operator actions and time."""

    def __init__(
        self,
        spots: Sequence[SpotSpec],
        config: OccupancyConfig | None = None,
    ) -> None:
        self.config = config or OccupancyConfig()
        self._spot_ids = [s.spot for s in spots]
        self._zones = [s.zone for s in spots]
        self._sensor_ids = [s.sensor for s in spots]
        self._spot_index = {s: i for i, s in enumerate(self._spot_ids)}
        self._sensor_index = {s: i for i, s in enumerate(self._sensor_ids)}
        if len(self._spot_index) != len(spots) or len(self._sensor_index) != len(spots):
            raise ValueError("OccupancyBook: duplicate spot or sensor id")
        self._sensors = [_Sensor() for _ in spots]
        self._closed = [False] * len(spots)
        self._state = [SpotState.UNKNOWN] * len(spots)
        self._deadlines: list[tuple[int, int, int]] = []  # (ts + timeout, spot index, ts)
        self.rejected: Counter[str] = Counter()

    @classmethod
    def from_site(cls, site: Site, config: OccupancyConfig | None = None) -> OccupancyBook:
        """A book for every spot of a site, all ``unknown``."""
        return cls([SpotSpec(s.spot, s.zone, s.id) for s in site.sensors], config)

    # -- reading -------------------------------------------------------------------------

    @property
    def spots(self) -> Sequence[str]:
        """Spot ids, in site order."""
        return tuple(self._spot_ids)

    def __len__(self) -> int:
        return len(self._spot_ids)

    def state(self, spot: str) -> SpotState:
        """The current state of a spot (as of the last ``expire``)."""
        return self._state[self._spot_index[spot]]

    def states(self) -> dict[str, SpotState]:
        """Every spot's state."""
        return dict(zip(self._spot_ids, self._state, strict=True))

    def zone_of(self, spot: str) -> str:
        """The zone a spot belongs to."""
        return self._zones[self._spot_index[spot]]

    def spot_zones(self) -> dict[str, str]:
        """Spot id to zone id."""
        return dict(zip(self._spot_ids, self._zones, strict=True))

    def spot_of(self, sensor: str) -> str:
        """The spot a sensor watches."""
        return self._spot_ids[self._sensor_index[sensor]]

    def is_closed(self, spot: str) -> bool:
        """Whether an operator closed the spot."""
        return self._closed[self._spot_index[spot]]

    def sensed(self, spot: str) -> bool | None:
        """What the newest report says (occupied?), whatever the state; None before any."""
        key = self._sensors[self._spot_index[spot]].key
        return None if key is None else key[2]

    def _silent(self, i: int, now_ms: int) -> bool:
        key = self._sensors[i].key
        return key is None or now_ms - key[0] >= self.config.silence_timeout_ms

    def health(self, sensor: str, now_ms: int) -> SensorHealth:
        """The health of one sensor at ``now_ms``."""
        i = self._sensor_index[sensor]
        s = self._sensors[i]
        return SensorHealth(
            sensor=sensor,
            spot=self._spot_ids[i],
            last_seq=None if s.key is None else s.key[1],
            last_ts_ms=None if s.key is None else s.key[0],
            battery_v=s.battery_v,
            silent=self._silent(i, now_ms),
            reports=s.reports,
            duplicates=s.duplicates,
            stale=s.stale,
            missed=s.missed,
            restarts=s.restarts,
        )

    def silent_sensors(self, now_ms: int) -> list[str]:
        """Sensors silent at ``now_ms`` (never heard, or past the timeout)."""
        return [sid for i, sid in enumerate(self._sensor_ids) if self._silent(i, now_ms)]

    def records(self) -> list[SpotRecord]:
        """Every spot's persistent record (operator flag and last accepted report)."""
        return [self._record(i) for i in range(len(self._sensors))]

    def record(self, sensor: str) -> SpotRecord:
        """The persistent record of one sensor's spot."""
        return self._record(self._sensor_index[sensor])

    def _record(self, i: int) -> SpotRecord:
        s = self._sensors[i]
        return SpotRecord(
            spot=self._spot_ids[i],
            sensor=self._sensor_ids[i],
            closed=self._closed[i],
            occupied=None if s.key is None else s.key[2],
            last_seq=None if s.key is None else s.key[1],
            last_ts_ms=None if s.key is None else s.key[0],
            battery_v=s.battery_v,
            doubtful=s.doubtful,
        )

    def restore(self, records: Iterable[SpotRecord], now_ms: int) -> None:
        """Load persisted records (no change events); states are derived at ``now_ms``."""
        for r in records:
            i = self._spot_index[r.spot]
            s = self._sensors[i]
            self._closed[i] = r.closed
            if r.last_ts_ms is not None and r.last_seq is not None and r.occupied is not None:
                batt = -1.0 if r.battery_v is None else float(r.battery_v)
                s.key = (r.last_ts_ms, r.last_seq, r.occupied, batt)
                heapq.heappush(
                    self._deadlines,
                    (r.last_ts_ms + self.config.silence_timeout_ms, i, r.last_ts_ms),
                )
            s.battery_v = r.battery_v
            s.doubtful = r.doubtful
            self._state[i] = self._derive(i, now_ms)

    # -- updating ------------------------------------------------------------------------

    def _derive(self, i: int, now_ms: int) -> SpotState:
        """The state a spot should be in at ``now_ms``."""
        if self._closed[i]:
            return SpotState.CLOSED
        s = self._sensors[i]
        key = s.key
        if key is None or s.doubtful or now_ms - key[0] >= self.config.silence_timeout_ms:
            return SpotState.UNKNOWN
        return SpotState.OCCUPIED if key[2] else SpotState.FREE

    def _change(
        self,
        i: int,
        new: SpotState,
        ts_ms: int,
        cause: ChangeCause,
        seq: int | None = None,
    ) -> SpotChange | None:
        """Set a spot's state; the change event, or None if it did not change."""
        old = self._state[i]
        if new == old:
            return None
        self._state[i] = new
        by_sensor = cause in (ChangeCause.REPORT, ChangeCause.SILENCE, ChangeCause.GAP)
        sensor = self._sensor_ids[i] if by_sensor else None
        return SpotChange(self._spot_ids[i], self._zones[i], old, new, ts_ms, cause, sensor, seq)

    def apply(self, report: OccupancyReport, now_ms: int) -> ApplyResult:
        """Apply one sensor report; stale and duplicate reports change nothing."""
        i = self._sensor_index.get(report.sensor)
        if i is None:
            self.rejected["unknown_sensor"] += 1
            return ApplyResult(False, reason="unknown_sensor")
        s = self._sensors[i]
        key = _key(report)
        missed = 0
        if s.key is not None:
            if key == s.key:
                s.duplicates += 1
                self.rejected["duplicate"] += 1
                return ApplyResult(False, reason="duplicate")
            if key < s.key:
                s.stale += 1
                self.rejected["stale"] += 1
                return ApplyResult(False, reason="stale")
            last_seq = s.key[1]
            if report.seq > last_seq + 1:
                missed = report.seq - last_seq - 1
                s.missed += missed
            elif report.seq < last_seq:
                s.restarts += 1
        s.key = key
        s.doubtful = False
        s.reports += 1
        if report.battery_v is not None:
            s.battery_v = float(report.battery_v)
        timeout = self.config.silence_timeout_ms
        heapq.heappush(self._deadlines, (report.ts_ms + timeout, i, report.ts_ms))
        new = self._derive(i, now_ms)
        if new == SpotState.UNKNOWN and not self._closed[i]:
            # accepted, but already older than the timeout: the spot is silent
            change = self._change(i, new, report.ts_ms + timeout, ChangeCause.SILENCE)
        else:
            change = self._change(i, new, report.ts_ms, ChangeCause.REPORT, report.seq)
        return ApplyResult(True, () if change is None else (change,), None, missed)

    def apply_many(self, reports: Iterable[OccupancyReport], now_ms: int) -> list[SpotChange]:
        """Apply reports in order; every change they made, in order."""
        out: list[SpotChange] = []
        for r in reports:
            out.extend(self.apply(r, now_ms).changes)
        return out

    def expire(self, now_ms: int) -> list[SpotChange]:
        """Mark spots whose sensor has been silent for the timeout ``unknown``."""
        out: list[SpotChange] = []
        for deadline, i, ts in pop_due(self._deadlines, now_ms):
            key = self._sensors[i].key
            if key is None or key[0] != ts:
                continue  # superseded by a newer report
            change = self._change(i, self._derive(i, now_ms), deadline, ChangeCause.SILENCE)
            if change is not None:
                out.append(change)
        return out

    def doubt(self, sensors: Iterable[str], now_ms: int) -> list[SpotChange]:
        """Reports of these sensors may have been lost: their spots are ``unknown`` (unless
        closed) until a report newer than the last one accepted arrives."""
        out: list[SpotChange] = []
        for sensor in sensors:
            i = self._sensor_index.get(sensor)
            if i is None:
                continue
            self._sensors[i].doubtful = True
            change = self._change(i, self._derive(i, now_ms), now_ms, ChangeCause.GAP)
            if change is not None:
                out.append(change)
        return out

    def close(self, spot: str, now_ms: int) -> list[SpotChange]:
        """Close a spot (operator); it stays ``closed`` whatever its sensor says."""
        i = self._spot_index[spot]
        self._closed[i] = True
        change = self._change(i, SpotState.CLOSED, now_ms, ChangeCause.CLOSE)
        return [] if change is None else [change]

    def reopen(self, spot: str, now_ms: int) -> list[SpotChange]:
        """Reopen a closed spot; it takes the state its sensor reports (or ``unknown``)."""
        i = self._spot_index[spot]
        if not self._closed[i]:
            return []
        self._closed[i] = False
        change = self._change(i, self._derive(i, now_ms), now_ms, ChangeCause.REOPEN)
        return [] if change is None else [change]
