"""The local calendar of UTC slots: local day, time-of-day slot and day class.

Car parks follow the local clock (``Europe/Berlin`` for Dresden, with its summer time), so
every UTC slot start gets

- ``day``: the local calendar day, counted from 1970-01-01;
- ``tod``: the local time of day in slots (``0 .. slots_per_day - 1``; the hour repeated
  when summer time ends shares its slots, the hour skipped when it starts has none);
- a day class: Monday ``0`` to Saturday ``5``, and ``6`` for Sundays and the public
  holidays of the region (``holidays.Germany(subdiv="SN")`` for Saxony).

A day's class is known in advance, which is what lets a profile look into tomorrow.
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass, field
from functools import lru_cache
from zoneinfo import ZoneInfo

import numpy as np
import numpy.typing as npt

__all__ = ["N_CLASSES", "SUNDAY_CLASS", "LocalClock", "Region"]

IntArray = npt.NDArray[np.int64]

SUNDAY_CLASS = 6
N_CLASSES = 7
_EPOCH = dt.date(1970, 1, 1)


@dataclass(frozen=True)
class Region:
    """Where the places are: the time zone and the public holidays (country, subdivision)."""

    timezone: str = "Europe/Berlin"
    country: str = "DE"
    subdivision: str | None = "SN"


@lru_cache(maxsize=64)
def _holidays(country: str, subdivision: str | None, year: int) -> frozenset[dt.date]:
    import holidays

    return frozenset(holidays.country_holidays(country, subdiv=subdivision, years=year).keys())


@dataclass(frozen=True)
class LocalClock:
    """Local day, time-of-day slot and day class of UTC times in a ``Region``."""

    region: Region
    step_s: int
    _zone: ZoneInfo = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.step_s <= 0 or 86400 % self.step_s:
            raise ValueError(f"a step of {self.step_s} s does not divide a day")
        object.__setattr__(self, "_zone", ZoneInfo(self.region.timezone))

    @property
    def slots_per_day(self) -> int:
        return 86400 // self.step_s

    def locate(self, seconds: IntArray) -> tuple[IntArray, IntArray]:
        """``(day, tod)`` of UTC times given in seconds since the epoch."""
        secs = np.asarray(seconds, dtype=np.int64)
        hours = secs // 3600
        unique_hours, inverse = np.unique(hours, return_inverse=True)
        offsets = np.array([self._offset_s(int(h)) for h in unique_hours], dtype=np.int64)
        local = secs + offsets[inverse.reshape(secs.shape)]
        return local // 86400, (local % 86400) // self.step_s

    def locate_slots(self, slots: npt.NDArray[np.datetime64]) -> tuple[IntArray, IntArray]:
        """``(day, tod)`` of ``datetime64`` slot starts."""
        return self.locate(slots.astype("datetime64[s]").astype(np.int64))

    def day_class(self, day: int) -> int:
        """Monday 0 .. Saturday 5; 6 for a Sunday or a public holiday."""
        date = _EPOCH + dt.timedelta(days=int(day))
        region = self.region
        if date in _holidays(region.country, region.subdivision, date.year):
            return SUNDAY_CLASS
        return date.weekday()

    def day_classes(self, days: IntArray) -> IntArray:
        """``day_class`` of each day."""
        unique, inverse = np.unique(np.asarray(days, dtype=np.int64), return_inverse=True)
        classes = np.array([self.day_class(int(d)) for d in unique], dtype=np.int64)
        return classes[inverse.reshape(np.shape(days))]

    def _offset_s(self, hour: int) -> int:
        return _zone_offset(self.region.timezone, hour)


@lru_cache(maxsize=65536)
def _zone_offset(timezone: str, hour: int) -> int:
    local = dt.datetime.fromtimestamp(hour * 3600, dt.UTC).astimezone(ZoneInfo(timezone))
    offset = local.utcoffset()
    return 0 if offset is None else int(offset.total_seconds())
