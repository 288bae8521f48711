"""The model: exact on a repeating week, bounded and ordered forecasts, the feed-down
fallback, and better than the baselines on real weeks it has not seen."""

from __future__ import annotations

import numpy as np
import pytest

from services.forecast.backtest import run_backtest
from services.forecast.baselines import persistence, weekly_mean
from services.forecast.data import CarparkData, ForecastDataError
from services.forecast.faults import detect_faults
from services.forecast.model import Forecaster, ForecastModel, fit
from tests.forecast.conftest import STEADY, carparks, window

HORIZONS = (15, 30, 60, 120)
WEEK = 7 * 96


def _repeating_weeks(weeks: int) -> CarparkData:
    tod = np.arange(96)
    days = []
    for weekday in range(7):
        busy = 0.0 if weekday == 6 else 60.0 - 5 * weekday
        # a count that never stands still (a still one would be a stuck feed)
        days.append(100 - busy * np.exp(-(((tod - 48) / 14.0) ** 2)) + tod / 96)
    week = np.concatenate(days)
    # 2026-01-05 is a Monday; January has no holiday after the 1st in Saxony
    return carparks(np.tile(week, weeks)[:, None], [120.0], start="2026-01-04T23:00")


def test_a_repeating_week_is_forecast_almost_exactly() -> None:
    data = _repeating_weeks(5)
    result = run_backtest(data, 4 * WEEK, 1, HORIZONS)
    for h, horizon in enumerate(HORIZONS):
        k = horizon // 15
        inside = result.origins + k < data.n_slots
        truth = data.free[result.origins[inside] + k, 0]
        err = np.abs(result.pred[inside, h, 0] - truth)
        assert err.max() < 1.0 and err.mean() < 0.2  # the median smooths the valley's floor


@pytest.fixture(scope="module")
def steady(dresden: CarparkData) -> CarparkData:
    """Six car parks, 2026-01-05 .. 2026-03-30 (12 weeks)."""
    return window(dresden.select(STEADY), "2026-01-05T00:00", "2026-03-30T00:00")


@pytest.fixture(scope="module")
def steady_model(steady: CarparkData) -> ForecastModel:
    """Fitted on all but the last two weeks."""
    return fit(steady.head(steady.n_slots - 2 * WEEK))


def test_forecasts_are_bounded_and_ordered(
    steady: CarparkData, steady_model: ForecastModel
) -> None:
    result = run_backtest(steady, steady.n_slots - 2 * 96, 3, HORIZONS, model=steady_model)
    cap = steady.capacity
    assert np.all(result.lo >= 0) and np.all(result.hi <= cap)
    assert np.all(result.lo <= result.pred) and np.all(result.pred <= result.hi)
    assert np.isfinite(result.pred).all()


def test_a_place_whose_feed_is_down_is_forecast_from_its_profile(
    steady: CarparkData, steady_model: ForecastModel
) -> None:
    start = steady.n_slots - 96 + 40  # 10:00 UTC
    model = steady_model
    free = steady.free.copy()
    free[start - 3 * 4 : start + 1, 2] = np.nan  # the feed of one place down for 3 h
    forecasts = []
    for data in (steady, steady.with_free(free)):
        forecaster = Forecaster(model, data.head(start))
        forecaster.update(data.slots[start], data.free[start])
        forecasts.append(forecaster.forecast(HORIZONS))
    live, down = forecasts
    assert (live.basis[:, 2] == 0).all()
    assert (down.basis[:, 2] == 2).all()
    others = [0, 1, 3, 4, 5]
    np.testing.assert_array_equal(down.pred[:, others], live.pred[:, others])
    assert np.isfinite(down.pred[:, 2]).all()
    # the profile's interval is wider than the one of a live count
    width_live = live.hi[:, 2] - live.lo[:, 2]
    width_down = down.hi[:, 2] - down.lo[:, 2]
    assert width_down[0] > width_live[0] and width_down.mean() > width_live.mean()


def test_the_forecaster_takes_slots_in_order_and_horizons_it_reaches(
    steady: CarparkData, steady_model: ForecastModel
) -> None:
    start = steady.n_slots - 10
    forecaster = Forecaster(steady_model, steady.head(start))
    with pytest.raises(ForecastDataError):
        forecaster.update(steady.slots[start + 1], steady.free[start + 1])
    with pytest.raises(ValueError, match="multiples"):
        forecaster.forecast([20])
    with pytest.raises(ValueError, match="reaches"):
        forecaster.forecast([180])


def test_better_than_the_baselines_on_weeks_it_has_not_seen(
    steady: CarparkData, steady_model: ForecastModel
) -> None:
    start = steady.n_slots - 2 * WEEK
    result = run_backtest(steady, start, 2, HORIZONS, model=steady_model)
    report = detect_faults(steady)
    usable = np.where(report.usable, steady.free, np.nan)
    truth_all = np.where(report.valid, steady.free, np.nan)
    mae = {}
    for h, horizon in enumerate(HORIZONS):
        k = horizon // 15
        inside = result.origins + k < steady.n_slots
        origins = result.origins[inside]
        truth = truth_all[origins + k]
        methods = {
            "model": result.pred[inside, h],
            "persistence": persistence(usable, origins, k, WEEK),
            "weekly mean": weekly_mean(usable, origins, k, WEEK),
        }
        mask = np.isfinite(truth)
        mae[horizon] = {n: float(np.abs(v - truth)[mask].mean()) for n, v in methods.items()}
    assert mae[60]["model"] < 0.85 * mae[60]["persistence"]
    assert mae[60]["model"] < mae[60]["weekly mean"]
    assert mae[120]["model"] < 0.85 * min(mae[120]["persistence"], mae[120]["weekly mean"])
    assert mae[15]["model"] <= mae[15]["persistence"]
