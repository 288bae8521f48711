"""Backtests: the model fitted on the history before a start, then run forward slot by slot.

``run_backtest`` fits on the slots before ``start`` (``CarparkData.head``), builds a
``Forecaster`` from them, and then feeds it one slot at a time, asking it for forecasts at
every ``every``-th slot from ``start`` on (and, if asked, fitting again now and then on the
slots before the current one): a forecast made at an origin has seen nothing after it.

``FORECASTS.csv`` has one row per origin, place and horizon:
``origin_utc,place_id,horizon_min,free_pred,free_lo,free_hi``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from services.forecast.data import CarparkData, ForecastDataError, format_utc
from services.forecast.model import Forecaster, ForecastModel, ModelConfig, fit
from services.forecast.timeline import Region

__all__ = ["CSV_COLUMNS", "BacktestResult", "run_backtest", "write_forecasts"]

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

CSV_COLUMNS = ("origin_utc", "place_id", "horizon_min", "free_pred", "free_lo", "free_hi")


@dataclass(frozen=True, eq=False)
class BacktestResult:
    """Forecasts at ``origins`` (slot indices of the data): ``(origins, horizons, places)``."""

    place_ids: tuple[str, ...]
    horizons_min: tuple[int, ...]
    origins: IntArray
    origin_times: npt.NDArray[np.datetime64]
    pred: FloatArray
    lo: FloatArray
    hi: FloatArray
    basis: IntArray
    model: ForecastModel


def _steps_needed(horizons_min: Sequence[int], step_s: int, config: ModelConfig) -> int:
    step_min = step_s // 60
    if not horizons_min or any(h <= 0 or h % step_min for h in horizons_min):
        raise ValueError(f"horizons must be positive multiples of {step_min} min")
    return max(horizons_min) // step_min + config.max_age_slots


def run_backtest(
    data: CarparkData,
    start: int,
    every_slots: int,
    horizons_min: Sequence[int],
    *,
    stop: int | None = None,
    config: ModelConfig | None = None,
    region: Region | None = None,
    model: ForecastModel | None = None,
    refit_every: int | None = None,
    progress: Callable[[int], None] | None = None,
) -> BacktestResult:
    """Forecasts at slots ``start, start + every_slots, ...`` before ``stop`` (the end of the
    data by default). ``model`` (fitted on data before ``start``) saves the first fit;
    ``refit_every`` slots the model is fitted again on every slot before the current one."""
    config = config or (model.config if model is not None else ModelConfig())
    stop = data.n_slots if stop is None else min(stop, data.n_slots)
    if every_slots < 1:
        raise ValueError("every must be at least one slot")
    if not 0 < start < stop:
        raise ForecastDataError("the start must leave history before it and slots after it")
    steps = _steps_needed(horizons_min, data.step_s, config)
    history = data.head(start)
    if model is None:
        model = fit(history, config, region, steps=steps)
    elif model.fitted_until > data.slots[start]:
        raise ValueError("the model was fitted on slots after the start")
    forecaster = Forecaster(model, history)
    origins = np.arange(start, stop, every_slots, dtype=np.int64)
    shape = (len(origins), len(horizons_min), data.n_places)
    pred, lo, hi = np.empty(shape), np.empty(shape), np.empty(shape)
    basis = np.empty(shape, dtype=np.int64)
    n = 0
    for i in range(start, int(origins[-1]) + 1):
        if refit_every and i > start and (i - start) % refit_every == 0:
            forecaster.replace_model(fit(data.head(i), model.config, region, steps=steps))
        forecaster.update(data.slots[i], data.free[i])
        if (i - start) % every_slots == 0:
            f = forecaster.forecast(horizons_min)
            pred[n], lo[n], hi[n], basis[n] = f.pred, f.lo, f.hi, f.basis
            n += 1
            if progress is not None:
                progress(n)
    return BacktestResult(
        place_ids=data.place_ids,
        horizons_min=tuple(int(h) for h in horizons_min),
        origins=origins,
        origin_times=data.slots[origins],
        pred=pred,
        lo=lo,
        hi=hi,
        basis=basis,
        model=forecaster.model,
    )


def write_forecasts(result: BacktestResult, path: Path) -> int:
    """``FORECASTS.csv`` (``CSV_COLUMNS``), ordered by origin, place, horizon; the rows."""
    rows = 0
    with path.open("w", encoding="utf-8", newline="") as out:
        out.write(",".join(CSV_COLUMNS) + "\n")
        for n, when in enumerate(result.origin_times):
            origin = format_utc(when)
            lines = []
            for p, place in enumerate(result.place_ids):
                for h, horizon in enumerate(result.horizons_min):
                    lines.append(
                        f"{origin},{place},{horizon},{result.pred[n, h, p]:.1f},"
                        f"{result.lo[n, h, p]:.1f},{result.hi[n, h, p]:.1f}\n"
                    )
            out.writelines(lines)
            rows += len(lines)
    return rows
