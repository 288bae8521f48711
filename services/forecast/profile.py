"""The typical day of each place: a robust day-class x time-of-day profile of recent weeks.

For a reference day ``d`` the table of class ``c`` (Monday .. Saturday, Sunday-or-holiday)
at time-of-day slot ``s`` is the weighted median of the usable counts at ``s - w .. s + w``
(``smooth`` = ``w``, wrapping at midnight) on the last ``days`` days of class ``c`` before
``d``, the ``k``-th most recent of them weighted ``0.5 ** (k / half_life)``. A table is built
at the start of a day from finished days only, so it never holds a count of the day it
serves. Where a class has no usable count at a slot, the median over the last ``days`` days
of every class stands in, then the place's median of those, then half its capacity.

``profile_series`` runs a ``ProfileTracker`` over a whole series and gives, for each slot
``t``, ``P0[t]`` (the profile of ``t``'s own day, built at that day's start) and ``P1[t]``
(the profile of ``t``'s day as built a day earlier): what a forecast made on ``t``'s day or
on the day before sees for ``t``.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from services.forecast.timeline import N_CLASSES, LocalClock

__all__ = [
    "ProfileConfig",
    "ProfileTracker",
    "Profiler",
    "profile_series",
    "weighted_nanmedian",
]

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


@dataclass(frozen=True)
class ProfileConfig:
    """How many same-class days, how fast their weight falls, and the slots pooled."""

    days: int = 10
    half_life: float = 4.0
    smooth: int = 1


def weighted_nanmedian(values: FloatArray, weights: FloatArray) -> FloatArray:
    """The weighted median along axis 0, NaN ignored (NaN where all are NaN)."""
    if values.shape[0] == 0:
        return np.full(values.shape[1:], np.nan)
    v = np.moveaxis(values, 0, -1)  # the sorted axis last, where it is contiguous
    v = np.ascontiguousarray(v)
    missing = np.isnan(v)
    order = np.argsort(np.where(missing, np.inf, v), axis=-1)
    v_sorted = np.take_along_axis(v, order, axis=-1)
    w = np.where(missing, 0.0, np.broadcast_to(weights, v.shape))
    cum = np.cumsum(np.take_along_axis(w, order, axis=-1), axis=-1)
    total = cum[..., -1:]
    pick = np.argmax(cum >= 0.5 * total, axis=-1)[..., None]
    out = np.take_along_axis(v_sorted, pick, axis=-1)[..., 0]
    return np.where(total[..., 0] > 0, out, np.nan)


class Profiler:
    """The profile tables of ``n_places`` places, fed one finished local day at a time."""

    def __init__(self, config: ProfileConfig, slots_per_day: int, capacity: FloatArray) -> None:
        self.config = config
        self.slots_per_day = slots_per_day
        self.capacity = np.asarray(capacity, dtype=float)
        self._by_class: list[deque[FloatArray]] = [
            deque(maxlen=config.days) for _ in range(N_CLASSES)
        ]
        self._recent: deque[FloatArray] = deque(maxlen=config.days)
        self._medians: list[FloatArray | None] = [None] * N_CLASSES
        self._fallback: FloatArray | None = None
        self.last_day: int | None = None

    def add_day(self, day: int, day_class: int, values: FloatArray) -> None:
        """A finished day's usable counts, ``(slots_per_day, n_places)`` with NaN."""
        if self.last_day is not None and day <= self.last_day:
            raise ValueError(f"day {day} is not after day {self.last_day}")
        pooled = self._pooled(values)
        self._by_class[day_class].append(pooled)
        self._recent.append(pooled)
        self._medians[day_class] = None
        self._fallback = None
        self.last_day = day

    def tables(self) -> FloatArray:
        """``(N_CLASSES, slots_per_day, n_places)`` from the days added so far."""
        if self._fallback is None:
            fallback = self._median(self._recent)
            seen = np.isfinite(fallback).any(axis=0)
            level = np.nanmedian(np.where(seen, fallback, 0.0), axis=0)
            level = np.where(seen, level, 0.5 * self.capacity)
            self._fallback = np.where(np.isfinite(fallback), fallback, level)
        out = np.empty((N_CLASSES, *self._fallback.shape))
        for c in range(N_CLASSES):
            median = self._medians[c]
            if median is None:
                median = self._medians[c] = self._median(self._by_class[c])
            out[c] = np.where(np.isfinite(median), median, self._fallback)
        return out

    def _pooled(self, values: FloatArray) -> FloatArray:
        """The day's counts at ``s - w .. s + w`` stacked: ``(2w + 1, slots, places)``."""
        w = self.config.smooth
        return np.stack([np.roll(values, shift, axis=0) for shift in range(-w, w + 1)])

    def _median(self, days: deque[FloatArray]) -> FloatArray:
        shape = (self.slots_per_day, len(self.capacity))
        if not days:
            return np.full(shape, np.nan)
        stacked = np.concatenate(list(reversed(days)))  # the most recent day first
        pool = 2 * self.config.smooth + 1
        rank = np.repeat(np.arange(len(days)), pool)
        weights = 0.5 ** (rank / self.config.half_life)
        return weighted_nanmedian(stacked, weights)


class ProfileTracker:
    """A ``Profiler`` fed slot by slot: the tables of the current day and the day before.

    ``push`` takes a slot's usable counts with its local ``day`` and ``tod`` and returns its
    ``(P0, P1)``; ``today`` holds the tables built at the start of the current day (what a
    forecast made now reads for today and tomorrow).
    """

    def __init__(self, config: ProfileConfig, clock: LocalClock, capacity: FloatArray) -> None:
        self.clock = clock
        self.profiler = Profiler(config, clock.slots_per_day, capacity)
        self.n_places = len(capacity)
        self.day: int | None = None
        self.today = np.full((N_CLASSES, clock.slots_per_day, self.n_places), np.nan)
        self.yesterday: FloatArray | None = None
        self._class = 0
        self._grid = np.full((clock.slots_per_day, self.n_places), np.nan)

    def push(self, usable: FloatArray, day: int, tod: int) -> tuple[FloatArray, FloatArray]:
        """``(P0, P1)`` of a slot (its counts NaN where not usable), then the slot is kept."""
        if self.day is None or day != self.day:
            self._start(day)
        self._grid[tod] = usable
        day_class = self._class
        p0 = self.today[day_class, tod]
        if self.yesterday is None:
            p1 = np.full(self.n_places, np.nan)
        else:
            p1 = self.yesterday[day_class, tod]
        return p0, p1

    def _start(self, day: int) -> None:
        if self.day is not None:
            if day < self.day:
                raise ValueError(f"day {day} comes after day {self.day}")
            self.profiler.add_day(self.day, self.clock.day_class(self.day), self._grid)
        contiguous = self.day is not None and day == self.day + 1
        self.yesterday = self.today if contiguous else None
        self.today = self.profiler.tables()
        self.day = day
        self._class = self.clock.day_class(day)
        self._grid = np.full((self.clock.slots_per_day, self.n_places), np.nan)


def profile_series(
    usable: FloatArray,
    day: IntArray,
    tod: IntArray,
    clock: LocalClock,
    capacity: FloatArray,
    config: ProfileConfig,
) -> tuple[FloatArray, FloatArray]:
    """``(P0, P1)`` of every slot (see the module docstring) from the usable counts
    (``(T, P)``, NaN where not usable) and each slot's local ``day`` and ``tod``."""
    tracker = ProfileTracker(config, clock, capacity)
    p0 = np.empty(usable.shape)
    p1 = np.empty(usable.shape)
    for i in range(len(day)):
        p0[i], p1[i] = tracker.push(usable[i], int(day[i]), int(tod[i]))
    return p0, p1
