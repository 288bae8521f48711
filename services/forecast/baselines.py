"""The reference forecasts a model has to beat, from the usable counts up to the origin only.

Each takes the usable counts ``u`` (``(T, P)``, NaN where missing or flagged at their slot,
``FaultReport.usable``), the origin slots and a step ``k`` (slots ahead), and returns
``(len(origins), P)`` forecasts of ``u`` at ``origin + k``:

- ``persistence``: the last usable count at or before the origin (however old).
- ``seasonal_naive``: the count one week (``week`` slots) before the target; where it is
  missing, persistence.
- ``weekly_mean``: the mean ``m`` of the counts at the target's slot 1, 2 and 3 weeks
  before, plus the mean of ``u - m`` over the last ``window`` slots (2 h) up to the origin
  (0 where none); where ``m`` is missing, persistence.

Week offsets are in slots (7 x 24 h of UTC), the same for every method.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

__all__ = ["BASELINES", "persistence", "seasonal_naive", "weekly_mean"]

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


def _at(u: FloatArray, index: IntArray) -> FloatArray:
    """``u[index]``, NaN where the index is before the first slot."""
    out = u[np.maximum(index, 0)]
    out[index < 0] = np.nan
    return out


def _nanmean(stack: FloatArray) -> FloatArray:
    ok = np.isfinite(stack)
    count = ok.sum(axis=0)
    total = np.where(ok, stack, 0.0).sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def persistence(u: FloatArray, origins: IntArray, k: int, week: int) -> FloatArray:
    """The last usable count at or before each origin."""
    del k, week
    rows = np.arange(u.shape[0])[:, None]
    last = np.maximum.accumulate(np.where(np.isfinite(u), rows, -1), axis=0)
    filled = np.take_along_axis(u, np.maximum(last, 0), axis=0)
    filled[last < 0] = np.nan
    return filled[origins]


def seasonal_naive(u: FloatArray, origins: IntArray, k: int, week: int) -> FloatArray:
    """The count a week before the target, else persistence."""
    if k > week:
        raise ValueError("a seasonal naive forecast cannot reach beyond a week")
    last_week = _at(u, origins + k - week)
    return np.where(np.isfinite(last_week), last_week, persistence(u, origins, k, week))


def weekly_mean(
    u: FloatArray, origins: IntArray, k: int, week: int, weeks: int = 3, window: int = 8
) -> FloatArray:
    """The same slot's mean over the last ``weeks`` weeks plus the last ``window`` slots'
    mean deviation from it, else persistence."""
    if k > week:
        raise ValueError("a weekly mean cannot reach beyond a week")

    def mean_at(slots: IntArray) -> FloatArray:
        return _nanmean(np.stack([_at(u, slots - w * week) for w in range(1, weeks + 1)]))

    level = mean_at(origins + k)
    deviations = np.stack([_at(u, origins - j) - mean_at(origins - j) for j in range(window)])
    shift = _nanmean(deviations)
    forecast = level + np.where(np.isfinite(shift), shift, 0.0)
    return np.where(np.isfinite(level), forecast, persistence(u, origins, k, week))


BASELINES = {
    "persistence": persistence,
    "seasonal naive": seasonal_naive,
    "3-week mean + 2 h deviation": weekly_mean,
}
