"""Faults of a feed: each kind on small series, the streaming and column forms agreeing, the
flags using the past only, and the faults of the real Dresden archive."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.forecast.data import CarparkData
from services.forecast.faults import (
    Fault,
    FaultKind,
    FaultMonitor,
    FaultReport,
    FaultRules,
    detect_faults,
    monitor_faults,
    night_slots,
)
from tests.forecast.conftest import carparks

# 2026-01-05T00:00Z is 01:00 in Dresden (winter time): the night hours 01:00-05:00 local are
# 00:00-04:00 UTC
H = 4  # slots per hour


def _wave(n: int, base: float = 50.0) -> np.ndarray:
    """A count that changes every slot."""
    return base + np.round(20 * np.sin(np.arange(n) / 5.0)) + (np.arange(n) % 2)


def _records(report: FaultReport) -> list[tuple[FaultKind, int, int]]:
    return [(f.kind, f.first, f.last) for f in report.faults]


def test_a_count_that_keeps_changing_has_no_fault() -> None:
    report = detect_faults(carparks(_wave(400), [100]))
    assert report.faults == ()
    assert report.valid.all() and report.usable.all()


def test_a_gap() -> None:
    free = _wave(40)
    free[10:13] = np.nan
    report = detect_faults(carparks(free, [100]))
    assert _records(report) == [(FaultKind.GAP, 10, 12)]
    assert (report.flags[10:13, 0] == FaultKind.GAP.bit).all()
    assert report.valid[:, 0].sum() == 37


def test_counts_above_capacity() -> None:
    free = _wave(40)
    free[20:23] = [120, np.nan, 130]
    report = detect_faults(carparks(free, [100]))
    assert _records(report) == [(FaultKind.ABOVE_CAPACITY, 20, 22), (FaultKind.GAP, 21, 21)]
    assert report.flags[20, 0] == FaultKind.ABOVE_CAPACITY.bit
    assert not report.valid[20:23, 0].any()
    assert report.valid[23:, 0].all()


def test_a_count_stuck_for_hours_is_flagged_once_it_is_implausible() -> None:
    free = _wave(8 * 24 * H // 4)
    free[40:140] = 37.0  # 25 h unchanged
    report = detect_faults(carparks(free, [100]))
    assert _records(report) == [(FaultKind.STUCK, 40, 139)]
    stuck = report.flags[:, 0] == FaultKind.STUCK.bit
    # flagged as it happens only once it has been still for 18 h
    assert np.flatnonzero(stuck).tolist() == list(range(40 + 18 * H, 140))
    assert not report.valid[40:140, 0].any()


def test_a_count_restated_after_an_outage_is_stuck() -> None:
    # the archive states the last count again each midnight, carried on for 6 h
    free = _wave(4 * 24 * H)
    free[30:] = np.nan
    for day in (1, 2, 3):
        free[day * 24 * H : day * 24 * H + 6 * H] = free[29]
    free[-5:] = [3, 4, 5, 6, 7]
    report = detect_faults(carparks(free, [100]))
    kinds = {kind for kind, _, _ in _records(report)}
    assert kinds == {FaultKind.STUCK, FaultKind.GAP}
    stuck = [r for r in _records(report) if r[0] is FaultKind.STUCK]
    assert stuck == [(FaultKind.STUCK, 29, 3 * 24 * H + 6 * H - 1)]
    assert report.usable[-5:, 0].all()


def test_zero_through_the_night_is_a_closure() -> None:
    free = _wave(2 * 24 * H)
    free[20 * H : 30 * H] = 0.0  # 20:00 .. 06:00 UTC, through the night
    report = detect_faults(carparks(free, [100]))
    assert _records(report) == [(FaultKind.CLOSED, 20 * H, 30 * H - 1)]
    closed = np.flatnonzero(report.flags[:, 0] == FaultKind.CLOSED.bit)
    assert closed[0] == 26 * H  # 02:00 UTC: 6 h of zero, the night begun


def test_zero_through_the_day_is_a_full_car_park() -> None:
    free = _wave(2 * 24 * H)
    free[8 * H : 19 * H] = 0.0  # 11 h full in the daytime
    report = detect_faults(carparks(free, [100]))
    assert report.faults == ()


def test_zero_for_a_week_is_a_feed_stuck_at_zero() -> None:
    free = _wave(10 * 24 * H)
    free[2 * H : 2 * H + 8 * 24 * H] = 0.0
    report = detect_faults(carparks(free, [100]))
    assert _records(report) == [(FaultKind.STUCK_ZERO, 2 * H, 2 * H + 8 * 24 * H - 1)]


# -- the two forms agree, and flags use the past only ------------------------------------

RULES = FaultRules(stuck_after_h=2.0, closed_after_h=1.0, stuck_zero_after_h=6.0)


@st.composite
def feeds(draw: st.DrawFn) -> CarparkData:
    n_places = draw(st.integers(1, 3))
    columns = []
    length = draw(st.integers(2, 160))
    for _ in range(n_places):
        column: list[float] = []
        while len(column) < length:
            value = draw(st.sampled_from([0.0, 1.0, 2.0, 7.0, 10.0, 11.0, 40.0, np.nan]))
            column += [value] * draw(st.integers(1, 40))
        columns.append(column[:length])
    start = np.datetime64("2026-01-05T00:00") + np.timedelta64(draw(st.integers(0, 95)) * 15, "m")
    return carparks(np.array(columns).T, [10.0] * n_places, start=str(start))


@given(feeds())
def test_streaming_and_column_forms_agree(data: CarparkData) -> None:
    column = detect_faults(data, rules=RULES)
    streamed = monitor_faults(data, rules=RULES)
    np.testing.assert_array_equal(column.flags, streamed.flags)
    np.testing.assert_array_equal(column.valid, streamed.valid)
    assert sorted(_key(f) for f in column.faults) == sorted(_key(f) for f in streamed.faults)


def _key(f: Fault) -> tuple[str, str, int, int]:
    return (f.place_id, str(f.kind), f.first, f.last)


@given(feeds(), st.floats(0.05, 0.95))
def test_flags_of_a_slot_use_the_past_only(data: CarparkData, cut: float) -> None:
    k = max(1, int(cut * data.n_slots))
    whole = detect_faults(data, rules=RULES)
    head = detect_faults(data.head(k), rules=RULES)
    np.testing.assert_array_equal(head.flags, whole.flags[:k])
    changed = data.free.copy()
    changed[k:] = np.where(np.isnan(changed[k:]), 5.0, np.nan)
    np.testing.assert_array_equal(
        detect_faults(data.with_free(changed), rules=RULES).flags[:k], whole.flags[:k]
    )


@settings(max_examples=50)
@given(feeds(), st.floats(0.05, 0.95))
def test_a_resumed_monitor_goes_on_as_if_it_had_stepped(data: CarparkData, cut: float) -> None:
    k = max(1, int(cut * data.n_slots))
    whole = detect_faults(data, rules=RULES)
    monitor, flags = FaultMonitor.resume(data.head(k), rules=RULES)
    np.testing.assert_array_equal(flags, whole.flags[:k])
    night = night_slots(data, None, RULES)
    for i in range(k, data.n_slots):
        np.testing.assert_array_equal(monitor.step(data.free[i], bool(night[i])), whole.flags[i])


# -- the real archive ----------------------------------------------------------------------


def _place(data: CarparkData, name: str) -> int:
    return data.place_ids.index(f"dresden-parken-{name}")


def test_real_faults_by_kind(dresden_faults: FaultReport) -> None:
    assert dresden_faults.counts() == {
        "gap": 3151,
        "above_capacity": 2852,
        "stuck": 48,
        "closed": 137,
        "stuck_zero": 7,
    }


def test_a_car_park_reporting_zero_for_months_is_stuck_at_zero(
    dresden: CarparkData, dresden_faults: FaultReport
) -> None:
    p = _place(dresden, "Kraftwerk-Mitte")
    records = [f for f in dresden_faults.by_place(dresden.place_ids[p]) if f.kind != "gap"]
    assert [f.kind for f in records] == [FaultKind.STUCK_ZERO]
    assert records[0].hours > 400 * 24
    assert not dresden_faults.valid[:, p].any()


def test_a_car_park_frozen_at_one_count_for_a_year_is_stuck(
    dresden: CarparkData, dresden_faults: FaultReport
) -> None:
    p = _place(dresden, "SP1-Strassburger-Platz")
    stuck = [f for f in dresden_faults.by_place(dresden.place_ids[p]) if f.kind == "stuck"]
    assert len(stuck) == 1 and stuck[0].hours > 400 * 24
    assert str(stuck[0].start).startswith("2025-03-12")
    assert dresden_faults.valid[:, p].mean() < 0.05


def test_the_scraper_outage_is_found_at_almost_every_car_park(
    dresden: CarparkData, dresden_faults: FaultReport
) -> None:
    during = dresden.index_of(np.datetime64("2025-11-02T03:00"))
    assert np.isfinite(dresden.free[during]).sum() >= 30  # restated counts, not empty cells
    assert dresden_faults.valid[during].sum() == 0
    stale = {FaultKind.STUCK, FaultKind.CLOSED}
    places = {
        f.place_id for f in dresden_faults.faults if f.kind in stale and f.first <= during <= f.last
    }
    assert len(places) >= 30


def test_overcounts_are_flagged_and_never_valid(
    dresden: CarparkData, dresden_faults: FaultReport
) -> None:
    above = dresden.free > dresden.capacity
    assert above.sum() > 90_000  # several car parks count beyond their stated capacity
    assert not dresden_faults.valid[above].any()
    assert (dresden_faults.flags[above] & FaultKind.ABOVE_CAPACITY.bit).all()
    wtc = _place(dresden, "World-Trade-Center")
    assert np.nanmax(dresden.free[:, wtc]) == 8447
    assert np.nanmax(np.where(dresden_faults.valid[:, wtc], dresden.free[:, wtc], 0)) <= 220


@pytest.mark.parametrize("cut", ["2025-06-01T10:15", "2025-11-01T04:00", "2026-03-01T00:00"])
def test_real_flags_use_the_past_only(
    dresden: CarparkData, dresden_faults: FaultReport, cut: str
) -> None:
    k = dresden.index_of(np.datetime64(cut))
    head = detect_faults(dresden.head(k))
    np.testing.assert_array_equal(head.flags, dresden_faults.flags[:k])
