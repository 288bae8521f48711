"""The weekday x time-of-day profile: a weighted median, the day classes, and tables built
from finished days only."""

from __future__ import annotations

import datetime as dt

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from services.forecast.profile import ProfileConfig, Profiler, profile_series, weighted_nanmedian
from services.forecast.timeline import SUNDAY_CLASS, LocalClock, Region

CLOCK = LocalClock(Region(), 900)


def _day(date: str) -> int:
    return (dt.date.fromisoformat(date) - dt.date(1970, 1, 1)).days


@given(
    st.lists(
        st.tuples(st.one_of(st.floats(0, 500), st.just(float("nan"))), st.floats(0.01, 10)),
        min_size=1,
        max_size=25,
    )
)
def test_the_weighted_median_minimises_the_weighted_absolute_deviation(
    pairs: list[tuple[float, float]],
) -> None:
    values = np.array([v for v, _ in pairs])
    weights = np.array([w for _, w in pairs])
    median = weighted_nanmedian(values, weights)
    seen = np.isfinite(values)
    if not seen.any():
        assert np.isnan(median)
        return

    def cost(m: float) -> float:
        return float(np.sum(weights[seen] * np.abs(values[seen] - m)))

    assert median in values[seen]
    assert cost(float(median)) <= min(cost(float(v)) for v in values[seen]) + 1e-9


def test_the_weighted_median_of_equal_weights_is_the_median() -> None:
    values = np.array([[3.0, np.nan], [1.0, 4.0], [7.0, np.nan]])
    np.testing.assert_array_equal(weighted_nanmedian(values, np.ones(3)), [3.0, 4.0])


def test_day_classes_and_the_local_clock() -> None:
    assert CLOCK.day_class(_day("2026-05-01")) == SUNDAY_CLASS  # Labour Day, a Friday
    assert CLOCK.day_class(_day("2026-05-02")) == 5
    assert CLOCK.day_class(_day("2025-11-19")) == SUNDAY_CLASS  # Repentance Day, Saxony only
    assert CLOCK.day_class(_day("2026-05-04")) == 0
    secs = np.array(
        [np.datetime64(t, "s").astype(np.int64) for t in ("2026-03-29T00:30", "2026-03-29T01:30")]
    )
    day, tod = CLOCK.locate(secs)
    assert tod.tolist() == [6, 14]  # 01:30 CET, then 03:30 CEST: summer time began at 02:00
    assert day.tolist() == [_day("2026-03-29")] * 2


def test_a_repeating_week_is_learned_class_by_class() -> None:
    rng = np.random.default_rng(3)
    week = rng.integers(0, 100, size=(7, 96, 2)).astype(float)
    profiler = Profiler(
        ProfileConfig(days=3, half_life=2.0, smooth=0), 96, np.array([100.0, 100.0])
    )
    first = _day("2026-01-05")  # a Monday
    for d in range(first, first + 28):
        cls = CLOCK.day_class(d)
        profiler.add_day(d, cls, week[(d - first) % 7])
    tables = profiler.tables()
    for cls in range(6):
        np.testing.assert_array_equal(tables[cls], week[cls])
    # 2026-01-06 (Epiphany) is no holiday in Saxony: the Sunday class holds Sundays only
    np.testing.assert_array_equal(tables[SUNDAY_CLASS], week[6])


def test_a_day_is_never_profiled_with_its_own_counts() -> None:
    n_days = 30
    slots = np.datetime64("2026-01-05T00:00", "s") + np.arange(n_days * 96) * np.timedelta64(
        900, "s"
    )
    day, tod = CLOCK.locate_slots(slots)
    rng = np.random.default_rng(0)
    usable = rng.uniform(0, 100, size=(len(slots), 1))
    config = ProfileConfig(days=3)
    p0, p1 = profile_series(usable, day, tod, CLOCK, np.array([100.0]), config)
    cut = int(np.flatnonzero(day == day[0] + 20)[0])  # the first slot of a day
    changed = usable.copy()
    changed[cut:] = 0.0
    q0, q1 = profile_series(changed, day, tod, CLOCK, np.array([100.0]), config)
    today = day == day[cut]
    np.testing.assert_array_equal(q0[: cut + today.sum()], p0[: cut + today.sum()])
    tomorrow = day == day[cut] + 1
    np.testing.assert_array_equal(q1[tomorrow], p1[tomorrow])
    # a week later the same weekday's profile has taken the change in
    assert not np.array_equal(q0[day == day[cut] + 7], p0[day == day[cut] + 7])
