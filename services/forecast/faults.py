"""Faults of a free-space feed, found as the counts come: gaps, stuck feeds, closures, overcounts.

The archive publishes a count in every slot while it changes and carries it on for up to six
hours; an empty cell means nothing was published for longer (the feed or its scraper was
down, or the count sat still for hours). After an outage the archive states the last count
again, unchanged. The kinds, checked per place and per slot:

- ``gap``: an empty cell.
- ``above_capacity``: a count above the stated capacity.
- ``stuck``: a non-zero count unchanged for ``stuck_after_h`` (18 h) or more. Empty cells
  count as unchanged time, so a count restated after a long outage is stuck at once.
- ``closed``: a count of zero unchanged for ``closed_after_h`` (6 h) or more through the
  night (local ``night_hours``, 01:00-05:00): a car park full at night is not plausible,
  one closed or reporting zero is.
- ``stuck_zero``: zero unchanged for ``stuck_zero_after_h`` (7 days) or more: a feed stuck
  at zero rather than a closure.

``FaultMonitor.step`` sees one slot (all places) at a time and flags the slot from what it
has seen up to it, so its flags at slot ``i`` never depend on a later slot: that is what the
forecast may use at an origin (``FaultReport.flags``). The records (``Fault``) are drawn
afterwards over whole episodes: a stuck count is a fault from the slot it last changed,
although it is flagged only once it has been still for long enough. ``FaultReport.valid``
(a count with no record over it) is the hindsight mask for training targets and scoring.
The forecast learns from neither kind of faulty count: a flagged one is no input, one
inside a record is no target.

``detect_faults`` computes the same flags a column at a time (a history of a year in a
fraction of a second); ``monitor_faults`` steps a monitor through the slots, the streaming
form that ``FaultMonitor.resume`` continues from a history.
"""

from __future__ import annotations

import enum
from collections import Counter
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from services.forecast.data import CarparkData, format_utc
from services.forecast.timeline import LocalClock, Region

__all__ = [
    "Fault",
    "FaultKind",
    "FaultMonitor",
    "FaultReport",
    "FaultRules",
    "detect_faults",
    "monitor_faults",
    "night_slots",
]

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
FlagArray = npt.NDArray[np.uint8]


class FaultKind(enum.StrEnum):
    """What is wrong with a count (see the module docstring)."""

    GAP = "gap"
    ABOVE_CAPACITY = "above_capacity"
    STUCK = "stuck"
    CLOSED = "closed"
    STUCK_ZERO = "stuck_zero"

    @property
    def bit(self) -> int:
        """The kind's bit in a flag byte."""
        return _BITS[self]


_BITS = {kind: 1 << n for n, kind in enumerate(FaultKind)}
# a run's kind code: 0 none, then by severity (a closure that lasts becomes stuck at zero)
_RUN_CODE = {FaultKind.STUCK: 1, FaultKind.CLOSED: 2, FaultKind.STUCK_ZERO: 3}
_CODE_KIND = {code: kind for kind, code in _RUN_CODE.items()}


@dataclass(frozen=True)
class FaultRules:
    """Thresholds of the fault kinds (see the module docstring)."""

    stuck_after_h: float = 18.0
    closed_after_h: float = 6.0
    stuck_zero_after_h: float = 7 * 24.0
    night_hours: tuple[int, int] = (1, 5)


@dataclass(frozen=True)
class Fault:
    """One episode of one kind at one place: slots ``first`` to ``last`` (indices), i.e.
    from ``start`` to ``end`` (UTC, ``end`` the end of the last slot)."""

    place_id: str
    kind: FaultKind
    first: int
    last: int
    start: np.datetime64
    end: np.datetime64

    @property
    def hours(self) -> float:
        return float((self.end - self.start) / np.timedelta64(1, "h"))

    def as_row(self) -> dict[str, object]:
        return {
            "place_id": self.place_id,
            "kind": str(self.kind),
            "from_utc": format_utc(self.start),
            "to_utc": format_utc(self.end),
            "hours": round(self.hours, 2),
        }


@dataclass
class _Episode:
    place: int
    kind: FaultKind
    first: int
    last: int


class FaultMonitor:
    """The faults of ``P`` places, slot by slot: ``step`` flags one slot from the past only.

    Closed episodes are collected in ``episodes`` (slot indices); ``finish`` closes the open
    ones at the end of the data.
    """

    def __init__(self, capacity: FloatArray, step_s: int, rules: FaultRules | None = None) -> None:
        self.rules = rules or FaultRules()
        self.capacity = np.asarray(capacity, dtype=float)
        self.step_s = step_s
        n = len(self.capacity)
        slots_per_h = 3600.0 / step_s
        self._stuck = self.rules.stuck_after_h * slots_per_h
        self._closed = self.rules.closed_after_h * slots_per_h
        self._stuck_zero = self.rules.stuck_zero_after_h * slots_per_h
        self._value = np.full(n, np.nan)
        self._run_first = np.full(n, -1, dtype=np.int64)
        self._run_last = np.full(n, -1, dtype=np.int64)
        self._run_night = np.zeros(n, dtype=bool)
        self._run_code = np.zeros(n, dtype=np.int64)
        self._gap_first = np.full(n, -1, dtype=np.int64)
        self._above_first = np.full(n, -1, dtype=np.int64)
        self._above_last = np.full(n, -1, dtype=np.int64)
        self.slot = -1
        self.episodes: list[_Episode] = []

    @classmethod
    def resume(
        cls, history: CarparkData, region: Region | None = None, rules: FaultRules | None = None
    ) -> tuple[FaultMonitor, FlagArray]:
        """A monitor that has seen every slot of ``history`` (its state computed a column at a
        time), and the flags of those slots. Its ``episodes`` start empty."""
        monitor = cls(history.capacity, history.step_s, rules)
        night = night_slots(history, region, monitor.rules)
        flags = np.empty(history.free.shape, dtype=np.uint8)
        for p in range(history.n_places):
            column = history.free[:, p]
            cap = float(history.capacity[p])
            flags[:, p], _, state = _scan_column(column, cap, night, history.step_s, monitor.rules)
            monitor._value[p] = state.value
            monitor._run_first[p] = state.run_first
            monitor._run_last[p] = state.run_last
            monitor._run_night[p] = state.run_night
            monitor._run_code[p] = state.run_code
            monitor._gap_first[p] = state.gap_first
            monitor._above_first[p] = state.above_first
            monitor._above_last[p] = state.above_last
        monitor.slot = history.n_slots - 1
        return monitor, flags

    def step(self, free: FloatArray, night: bool) -> FlagArray:
        """Flags (``FaultKind.bit``) of the next slot's counts; ``night`` if it lies in the
        local night hours."""
        i = self.slot = self.slot + 1
        present = ~np.isnan(free)
        changed = present & (free != self._value)
        ended = np.flatnonzero(changed & (self._run_code > 0))
        for p in ended:
            self._close_run(int(p))
        self._value = np.where(changed, free, self._value)
        self._run_first = np.where(changed, i, self._run_first)
        self._run_night = np.where(changed, night, self._run_night | night)
        self._run_code = np.where(changed, 0, self._run_code)
        self._run_last = np.where(present, i, self._run_last)

        age = np.where(self._run_first >= 0, i - self._run_first, 0)
        zero = self._value == 0
        code = np.zeros(len(free), dtype=np.int64)
        code = np.where(~zero & (age >= self._stuck), _RUN_CODE[FaultKind.STUCK], code)
        code = np.where(
            zero & self._run_night & (age >= self._closed), _RUN_CODE[FaultKind.CLOSED], code
        )
        code = np.where(zero & (age >= self._stuck_zero), _RUN_CODE[FaultKind.STUCK_ZERO], code)
        code = np.where(present, code, 0)
        self._run_code = np.maximum(self._run_code, code)

        flags = np.zeros(len(free), dtype=np.uint8)
        for kind, run_code in _RUN_CODE.items():
            flags[code == run_code] |= kind.bit
        flags[~present] |= FaultKind.GAP.bit
        above = present & (free > self.capacity)
        flags[above] |= FaultKind.ABOVE_CAPACITY.bit

        for p in np.flatnonzero(present & (self._gap_first >= 0)):
            self._add(int(p), FaultKind.GAP, int(self._gap_first[p]), i - 1)
        self._gap_first = np.where(present, -1, np.where(self._gap_first >= 0, self._gap_first, i))
        for p in np.flatnonzero(present & ~above & (self._above_first >= 0)):
            self._add(
                int(p),
                FaultKind.ABOVE_CAPACITY,
                int(self._above_first[p]),
                int(self._above_last[p]),
            )
        self._above_first = np.where(
            above & (self._above_first < 0), i, np.where(present & ~above, -1, self._above_first)
        )
        self._above_last = np.where(above, i, self._above_last)
        return flags

    def finish(self) -> None:
        """Close every open episode at the last slot seen."""
        i = self.slot
        for p in range(len(self.capacity)):
            if self._run_code[p] > 0:
                self._close_run(p)
            if self._gap_first[p] >= 0:
                self._add(p, FaultKind.GAP, int(self._gap_first[p]), i)
                self._gap_first[p] = -1
            if self._above_first[p] >= 0:
                self._add(
                    p, FaultKind.ABOVE_CAPACITY, int(self._above_first[p]), int(self._above_last[p])
                )
                self._above_first[p] = -1

    def _close_run(self, p: int) -> None:
        kind = _CODE_KIND[int(self._run_code[p])]
        self._add(p, kind, int(self._run_first[p]), int(self._run_last[p]))
        self._run_code[p] = 0

    def _add(self, p: int, kind: FaultKind, first: int, last: int) -> None:
        self.episodes.append(_Episode(p, kind, first, last))


def _night(clock: LocalClock, tod: npt.NDArray[np.int64], rules: FaultRules) -> BoolArray:
    lo, hi = rules.night_hours
    per_h = 3600 // clock.step_s
    return (tod >= lo * per_h) & (tod < hi * per_h)


@dataclass(frozen=True, eq=False)
class FaultReport:
    """The faults of a data set: ``flags`` as known at each slot (causal), ``valid`` in
    hindsight (a count not inside any fault record), and the records."""

    faults: tuple[Fault, ...]
    flags: FlagArray
    valid: BoolArray
    place_ids: tuple[str, ...] = field(repr=False)

    @property
    def usable(self) -> BoolArray:
        """Counts the forecast may use at their own slot: present and not flagged then."""
        usable: BoolArray = self.flags == 0
        return usable

    def counts(self) -> dict[str, int]:
        """Number of records of each kind."""
        counted = Counter(str(f.kind) for f in self.faults)
        return {str(k): counted.get(str(k), 0) for k in FaultKind}

    def hours(self) -> dict[str, float]:
        """Hours covered by the records of each kind (summed over places)."""
        total: dict[str, float] = {}
        for f in self.faults:
            total[str(f.kind)] = total.get(str(f.kind), 0.0) + f.hours
        return {str(k): round(total.get(str(k), 0.0), 1) for k in FaultKind}

    def by_place(self, place_id: str) -> list[Fault]:
        return [f for f in self.faults if f.place_id == place_id]


def detect_faults(
    data: CarparkData, region: Region | None = None, rules: FaultRules | None = None
) -> FaultReport:
    """The faults of every slot of ``data``: what a ``FaultMonitor`` stepped through the
    slots would flag, computed a column at a time."""
    rules = rules or FaultRules()
    night = night_slots(data, region, rules)
    flags = np.empty(data.free.shape, dtype=np.uint8)
    episodes: list[_Episode] = []
    for p in range(data.n_places):
        column = data.free[:, p]
        flags[:, p], found, _ = _scan_column(
            column, float(data.capacity[p]), night, data.step_s, rules
        )
        episodes += [_Episode(p, kind, first, last) for kind, first, last in found]
    return build_report(data, flags, episodes)


def night_slots(data: CarparkData, region: Region | None, rules: FaultRules) -> BoolArray:
    """Whether each slot of ``data`` starts in the local night hours."""
    clock = LocalClock(region or Region(), data.step_s)
    _, tod = clock.locate_slots(data.slots)
    return _night(clock, tod, rules)


def _runs(mask: BoolArray) -> list[tuple[int, int]]:
    """``(first, last)`` of each maximal run of True."""
    edges = np.diff(np.concatenate(([0], mask.astype(np.int8), [0])))
    starts = np.flatnonzero(edges == 1)
    stops = np.flatnonzero(edges == -1) - 1
    return list(zip(starts.tolist(), stops.tolist(), strict=True))


@dataclass(frozen=True)
class _ColumnState:
    """Where a ``FaultMonitor`` stands for one place after the last slot of a scan."""

    value: float
    run_first: int
    run_last: int
    run_night: bool
    run_code: int
    gap_first: int
    above_first: int
    above_last: int


def _scan_column(
    x: FloatArray, capacity: float, night: BoolArray, step_s: int, rules: FaultRules
) -> tuple[FlagArray, list[tuple[FaultKind, int, int]], _ColumnState]:
    """Flags and episodes of one place, as ``FaultMonitor.step`` finds them slot by slot."""
    n = len(x)
    idx = np.arange(n)
    present = ~np.isnan(x)
    last_present = np.maximum.accumulate(np.where(present, idx, -1))
    value = np.where(last_present >= 0, x[np.maximum(last_present, 0)], np.nan)
    before = np.concatenate(([np.nan], value[:-1]))
    changed = present & (x != before)
    run_first = np.maximum.accumulate(np.where(changed, idx, -1))
    age = np.where(run_first >= 0, idx - run_first, 0)
    nights = np.cumsum(night)
    nights_before = np.where(run_first > 0, nights[np.maximum(run_first - 1, 0)], 0)
    run_night = (run_first >= 0) & (nights - nights_before > 0)

    per_h = 3600.0 / step_s
    zero = value == 0
    code = np.zeros(n, dtype=np.int64)
    code[~zero & (age >= rules.stuck_after_h * per_h)] = _RUN_CODE[FaultKind.STUCK]
    code[zero & run_night & (age >= rules.closed_after_h * per_h)] = _RUN_CODE[FaultKind.CLOSED]
    code[zero & (age >= rules.stuck_zero_after_h * per_h)] = _RUN_CODE[FaultKind.STUCK_ZERO]
    code[~present] = 0

    flags = np.zeros(n, dtype=np.uint8)
    for kind, run_code in _RUN_CODE.items():
        flags[code == run_code] |= kind.bit
    flags[~present] |= FaultKind.GAP.bit
    above = present & (x > capacity)
    flags[above] |= FaultKind.ABOVE_CAPACITY.bit

    found: list[tuple[FaultKind, int, int]] = []
    run_id = np.cumsum(changed) - 1
    flagged = (code > 0) & (run_id >= 0)
    if np.any(flagged):
        ids = run_id[flagged]
        worst = np.zeros(int(run_id.max()) + 1, dtype=np.int64)
        np.maximum.at(worst, ids, code[flagged])
        last_of_run = np.full(len(worst), -1, dtype=np.int64)
        np.maximum.at(last_of_run, run_id[present & (run_id >= 0)], idx[present & (run_id >= 0)])
        first_of_run = idx[changed]
        for r in np.flatnonzero(worst):
            found.append((_CODE_KIND[int(worst[r])], int(first_of_run[r]), int(last_of_run[r])))
    found += [(FaultKind.GAP, a, b) for a, b in _runs(~present)]
    pos = np.flatnonzero(present)
    above_runs = _runs(above[pos])
    for a, b in above_runs:
        found.append((FaultKind.ABOVE_CAPACITY, int(pos[a]), int(pos[b])))

    last = n - 1
    first = int(run_first[last])
    trailing_gap = not present[last]
    gap_first = int(np.flatnonzero(present)[-1]) + 1 if present.any() else 0
    above_open = bool(len(pos)) and bool(above[pos[-1]])
    state = _ColumnState(
        value=float(value[last]),
        run_first=first,
        run_last=int(last_present[last]) if first >= 0 else -1,
        run_night=bool(run_night[last]),
        run_code=int(code[first:].max()) if first >= 0 else 0,
        gap_first=gap_first if trailing_gap else -1,
        above_first=int(pos[above_runs[-1][0]]) if above_open else -1,
        above_last=int(pos[-1]) if above_open else -1,
    )
    return flags, found, state


def monitor_faults(
    data: CarparkData, region: Region | None = None, rules: FaultRules | None = None
) -> FaultReport:
    """``detect_faults`` by stepping a ``FaultMonitor`` through the slots (the streaming form)."""
    rules = rules or FaultRules()
    night = night_slots(data, region, rules)
    monitor = FaultMonitor(data.capacity, data.step_s, rules)
    flags = np.empty(data.free.shape, dtype=np.uint8)
    for i in range(data.n_slots):
        flags[i] = monitor.step(data.free[i], bool(night[i]))
    monitor.finish()
    return build_report(data, flags, monitor.episodes)


def build_report(data: CarparkData, flags: FlagArray, episodes: list[_Episode]) -> FaultReport:
    """Records and the hindsight mask from a monitor's flags and episodes."""
    valid = ~np.isnan(data.free)
    step = np.timedelta64(data.step_s, "s")
    faults = []
    for e in sorted(episodes, key=lambda e: (e.place, e.first, e.kind.bit)):
        valid[e.first : e.last + 1, e.place] = False
        faults.append(
            Fault(
                place_id=data.place_ids[e.place],
                kind=e.kind,
                first=e.first,
                last=e.last,
                start=data.slots[e.first],
                end=data.slots[e.last] + step,
            )
        )
    return FaultReport(tuple(faults), flags, valid, data.place_ids)
