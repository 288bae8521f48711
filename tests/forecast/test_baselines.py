"""The baselines: what each forecasts, and that none reads a count after its origin."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from services.forecast.baselines import BASELINES, persistence, seasonal_naive, weekly_mean

WEEK = 10  # a short "week" keeps the arrays small


def test_persistence_carries_the_last_usable_count() -> None:
    u = np.array([[1.0], [np.nan], [np.nan], [4.0], [np.nan]])
    np.testing.assert_array_equal(persistence(u, np.arange(5), 2, WEEK)[:, 0], [1, 1, 1, 4, 4])
    assert np.isnan(persistence(np.full((3, 1), np.nan), np.arange(3), 1, WEEK)).all()


def test_the_seasonal_naive_is_the_count_a_week_before_the_target() -> None:
    u = np.arange(40, dtype=float)[:, None]
    u[21] = np.nan
    got = seasonal_naive(u, np.array([25, 28]), 2, WEEK)[:, 0]
    np.testing.assert_array_equal(got, [17, 20])
    # a week before is missing: persistence
    assert seasonal_naive(u, np.array([29]), 2, WEEK)[0, 0] == 29


def test_the_weekly_mean_adds_the_recent_deviation() -> None:
    # three weeks of the same pattern, then the same pattern 5 higher
    pattern = np.tile(np.arange(WEEK, dtype=float), 4)[:, None]
    pattern[3 * WEEK :] += 5
    got = weekly_mean(pattern, np.array([3 * WEEK + 8]), 1, WEEK, weeks=3, window=4)[0, 0]
    assert got == 9 + 5
    # no deviation to add where the last hours are missing
    gap = pattern.copy()
    gap[3 * WEEK + 5 : 3 * WEEK + 9] = np.nan
    assert weekly_mean(gap, np.array([3 * WEEK + 8]), 1, WEEK, weeks=3, window=4)[0, 0] == 9


@given(st.integers(0, 10_000), st.integers(1, 8), st.integers(3 * WEEK, 5 * WEEK - 9))
def test_no_baseline_reads_after_its_origin(seed: int, k: int, origin: int) -> None:
    rng = np.random.default_rng(seed)
    u = rng.uniform(0, 50, size=(5 * WEEK, 3))
    u[rng.random(u.shape) < 0.2] = np.nan
    later = u.copy()
    later[origin + 1 :] = rng.uniform(0, 50, size=later[origin + 1 :].shape)
    for method in BASELINES.values():
        np.testing.assert_array_equal(
            method(u, np.array([origin]), k, WEEK), method(later, np.array([origin]), k, WEEK)
        )
