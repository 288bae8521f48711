"""``parkwise bench forecast``: free-space forecasts of the Dresden car parks on held-out weeks.

The data are ``data/dresden-carparks/`` (33 car parks, every 15 minutes, 2025-03-01 to
2026-05-31; ``data/README.md``). The last ``test_weeks`` (8) weeks are the test: the model
(``services.forecast.model``) is fitted on the slots before them, then run forward through
them slot by slot (``run_backtest``), a forecast at every ``stride`` (1: every 15 min) origin
of the test, for every place and horizon (15, 30, 60, 120 min). Its settings (the profile's
10 days per day class with a half-life of 4, the six blocks of the day) were chosen on the
8 weeks before the test with the model fitted before those (``before_weeks=8`` runs that
window: the data then end where it ends, and the real test weeks are not read).

Beside it, three baselines (``services.forecast.baselines``) from the same usable counts:
persistence, the seasonal naive (the count one week before the target) and the mean of the
same slot over the 3 previous weeks plus the last 2 hours' mean deviation from it.

Scored: every origin of the test and every place whose target count is valid in hindsight
(``FaultReport.valid``: present and not inside a gap, stuck, closed or above-capacity
record); the same points for every method. MAE in spaces and in % of each place's capacity;
``ratio_vs_best_baseline_<h>`` is the model's MAE over the best baseline's at ``h``;
``interval_coverage`` the share of scored targets inside the model's 80 % interval, over all
horizons.

Causality: the forecasts at the origins up to a check slot ``t`` (mid-morning of the test's
second day) are made again from data changed after ``t`` (every count after it mirrored,
``capacity - count``, and every fifth slot emptied), the model fitted again too; ``causal``
is true when none of them moved, and when a forecast made after ``t`` did (the change is
seen once it is in the past).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import numpy.typing as npt
from rich.console import Console
from rich.table import Table

from services.console import phase
from services.forecast.backtest import BacktestResult, run_backtest
from services.forecast.baselines import BASELINES
from services.forecast.data import DRESDEN, CarparkData, format_utc, load_carparks
from services.forecast.faults import FaultReport, detect_faults
from services.forecast.model import ModelConfig, fit

__all__ = ["HORIZONS", "WEEK_PLACE", "check_causality", "run"]

FloatArray = npt.NDArray[np.float64]

HORIZONS = (15, 30, 60, 120)
MODEL = "model"
# the car park of the one-week plot: a strong daily cycle and few faults in the test
WEEK_PLACE = "dresden-parken-Semperoper"


@dataclass(frozen=True)
class _Scores:
    mae: dict[str, dict[int, float]]
    mae_pct: dict[str, dict[int, float]]
    coverage: dict[int, float]
    points: dict[int, int]
    covered: int
    scored: int


def _score(data: CarparkData, report: FaultReport, result: BacktestResult, week: int) -> _Scores:
    """MAE of the model and the baselines, and the model's interval coverage, per horizon."""
    usable = np.where(report.usable, data.free, np.nan)
    truth_all = np.where(report.valid, data.free, np.nan)
    step_min = data.step_s // 60
    mae: dict[str, dict[int, float]] = {name: {} for name in (MODEL, *BASELINES)}
    mae_pct: dict[str, dict[int, float]] = {name: {} for name in (MODEL, *BASELINES)}
    coverage: dict[int, float] = {}
    points: dict[int, int] = {}
    covered = scored = 0
    for h, horizon in enumerate(result.horizons_min):
        k = horizon // step_min
        inside = result.origins + k < data.n_slots
        origins = result.origins[inside]
        truth = truth_all[origins + k]
        preds = {MODEL: result.pred[inside, h]}
        for name, method in BASELINES.items():
            preds[name] = method(usable, origins, k, week)
        mask = np.isfinite(truth)
        for values in preds.values():
            mask &= np.isfinite(values)
        for name, values in preds.items():
            err = np.abs(values - truth)[mask]
            mae[name][horizon] = float(err.mean())
            pct = (np.abs(values - truth) / data.capacity)[mask]
            mae_pct[name][horizon] = float(100 * pct.mean())
        lo, hi = result.lo[inside, h], result.hi[inside, h]
        hit = ((truth >= lo) & (truth <= hi))[mask]
        coverage[horizon] = float(hit.mean())
        points[horizon] = int(mask.sum())
        covered += int(hit.sum())
        scored += int(mask.sum())
    return _Scores(mae, mae_pct, coverage, points, covered, scored)


def _altered(data: CarparkData, after: int) -> CarparkData:
    """``data`` with every count after slot ``after`` mirrored and every fifth slot empty."""
    free = data.free.copy()
    tail = free[after + 1 :]
    tail[:] = np.clip(data.capacity - tail, 0, None)
    tail[::5] = np.nan
    return data.with_free(free)


def check_causality(
    data: CarparkData,
    start: int,
    after: int,
    horizons_min: Sequence[int],
    config: ModelConfig | None = None,
    reference: BacktestResult | None = None,
) -> dict[str, Any]:
    """Whether forecasts at origins ``start .. after`` are unchanged when the data after
    ``after`` change (model fitted again), and a forecast a few slots later moves."""
    later = after + 4
    if (
        reference is None
        or reference.origins[0] != start
        or len(reference.origins) <= later - start
    ):
        reference = run_backtest(data, start, 1, horizons_min, stop=later + 1, config=config)
    changed = run_backtest(
        _altered(data, after), start, 1, horizons_min, stop=later + 1, config=config
    )
    n_before = after - start + 1
    same = all(
        np.array_equal(getattr(changed, field)[:n_before], getattr(reference, field)[:n_before])
        for field in ("pred", "lo", "hi")
    )
    moved = not np.array_equal(changed.pred[later - start], reference.pred[later - start])
    return {
        "origins_checked": n_before,
        "unchanged_before": same,
        "moved_after": moved,
        "causal": bool(same and moved),
        "changed_after_utc": format_utc(data.slots[after]),
    }


def run(
    meta: Path | None = None,
    free: Path | None = None,
    *,
    test_weeks: int = 8,
    before_weeks: int = 0,
    horizons: Sequence[int] = HORIZONS,
    stride: int = 1,
    config: ModelConfig | None = None,
    causality: bool = True,
    week_place: str = WEEK_PLACE,
    console: Console | None = None,
    out_dir: Path | None = None,
) -> dict[str, Any]:
    """MAE per horizon of the model and the baselines on the held-out weeks, the interval
    coverage and the causality check; plots into ``out_dir`` when given."""
    t0 = time.perf_counter()
    config = config or ModelConfig()
    data = load_carparks(meta or DRESDEN / "meta.csv", free or DRESDEN / "free_15min.csv.gz")
    week = 7 * 86400 // data.step_s
    if before_weeks:
        data = data.head(data.n_slots - before_weeks * week)
    start = data.n_slots - test_weeks * week
    if start <= 2 * week:
        raise ValueError("the data are too short for the held-out weeks")
    report = detect_faults(data)
    steps = max(horizons) // (data.step_s // 60) + config.max_age_slots
    with phase("fitting on the weeks before the test"):
        model = fit(data.head(start), config, steps=steps)
    t_fit = time.perf_counter()
    origins = len(range(start, data.n_slots, stride))
    with phase("forecasting the test weeks, origins", total=origins) as advance:
        result = run_backtest(
            data, start, stride, horizons, model=model, progress=lambda n: advance(completed=n)
        )
    t_run = time.perf_counter()
    scores = _score(data, report, result, week)
    causal: dict[str, Any] = {"causal": None}
    if causality:
        after = start + 96 + 38  # the second day of the test, mid-morning (UTC)
        with phase("causality check"):
            causal = check_causality(
                data, start, after, horizons, config, result if stride == 1 else None
            )

    best: dict[int, str] = {}
    out: dict[str, Any] = {
        "bench": "forecast",
        "data": "data/dresden-carparks" if meta is None else str(meta.parent),
        "places": data.n_places,
        "fit_before_utc": format_utc(data.slots[start]),
        "test_from_utc": format_utc(data.slots[start]),
        "test_to_utc": format_utc(data.slots[-1] + np.timedelta64(data.step_s, "s")),
        "origins": len(result.origins),
        "stride_min": stride * data.step_s // 60,
    }
    for horizon in horizons:
        base = {n: scores.mae[n][horizon] for n in BASELINES}
        best[horizon] = min(base, key=lambda n: base[n])
        ratio = scores.mae[MODEL][horizon] / base[best[horizon]]
        out[f"ratio_vs_best_baseline_{horizon}"] = round(ratio, 3)
    for horizon in horizons:
        out[f"mae_{horizon}"] = round(scores.mae[MODEL][horizon], 3)
    out["mae_pct_60"] = round(scores.mae_pct[MODEL].get(60, float("nan")), 3)
    out["interval_coverage"] = round(scores.covered / max(scores.scored, 1), 4)
    out["interval_coverage_by_horizon"] = {h: round(c, 4) for h, c in scores.coverage.items()}
    out["causal"] = causal["causal"]
    out["causality"] = causal
    out["best_baseline"] = best
    out["mae"] = {n: {h: round(v, 3) for h, v in by_h.items()} for n, by_h in scores.mae.items()}
    out["mae_pct"] = {
        n: {h: round(v, 3) for h, v in by_h.items()} for n, by_h in scores.mae_pct.items()
    }
    out["points"] = scores.points
    out["faults"] = report.counts()
    out["fault_hours"] = report.hours()
    out["seconds"] = {
        "fit": round(t_fit - t0, 1),
        "forecast": round(t_run - t_fit, 1),
        "total": round(time.perf_counter() - t0, 1),
    }
    if console is not None:
        _print(console, out, scores, horizons)
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        title = f"Free-space forecasts of {data.n_places} car parks, {test_weeks} held-out weeks"
        _plot_mae(scores, horizons, title, out_dir / "forecast_mae.png")
        _plot_week(data, report, result, week_place, out_dir / "forecast_week.png")
    return out


def _print(console: Console, out: dict[str, Any], scores: _Scores, horizons: Sequence[int]) -> None:
    table = Table(
        title=(
            f"Free-space forecasts, {out['places']} car parks, test "
            f"{out['test_from_utc']} .. {out['test_to_utc']}: MAE in spaces (% of capacity)"
        )
    )
    table.add_column("method")
    for h in horizons:
        table.add_column(f"{h} min", justify="right")
    for name in scores.mae:
        table.add_row(
            name,
            *(f"{scores.mae[name][h]:.2f} ({scores.mae_pct[name][h]:.2f} %)" for h in horizons),
        )
    table.add_row(
        "model / best baseline", *(f"{out[f'ratio_vs_best_baseline_{h}']:.3f}" for h in horizons)
    )
    table.add_row("80 % interval coverage", *(f"{scores.coverage[h]:.1%}" for h in horizons))
    console.print(table)
    console.print(
        f"scored points per horizon: {scores.points[horizons[0]]:,}; faults in the data: "
        f"{out['faults']}; causal: {out['causal']}"
    )


def _plot_mae(scores: _Scores, horizons: Sequence[int], title: str, path: Path) -> None:
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for name in scores.mae:
        style = "o-" if name == MODEL else "s--"
        width = 2.2 if name == MODEL else 1.2
        axes[0].plot(horizons, [scores.mae[name][h] for h in horizons], style, lw=width, label=name)
        axes[1].plot(
            horizons, [scores.mae_pct[name][h] for h in horizons], style, lw=width, label=name
        )
    axes[0].set_ylabel("MAE (spaces)")
    axes[1].set_ylabel("MAE (% of capacity)")
    for ax in axes:
        ax.set_xlabel("horizon (min)")
        ax.set_xticks(list(horizons))
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_week(
    data: CarparkData, report: FaultReport, result: BacktestResult, place: str, path: Path
) -> None:
    """One week (the test's second, if it has two) of one car park: the 60-min forecast and
    its interval beside the counts."""
    p = data.place_ids.index(place)
    h = result.horizons_min.index(60) if 60 in result.horizons_min else 0
    k = result.horizons_min[h] * 60 // data.step_s
    week = 7 * 86400 // data.step_s
    targets = result.origins + k
    first = result.origins[0] + (week if targets[-1] >= result.origins[0] + 2 * week else 0)
    chosen = (targets >= first) & (targets < first + week) & (targets < data.n_slots)
    tau = targets[chosen]
    when = data.slots[tau].astype("datetime64[m]").astype(object)
    truth = np.where(report.valid[tau, p], data.free[tau, p], np.nan)
    fig, ax = plt.subplots(figsize=(12, 4.2))
    ax.fill_between(
        when,
        result.lo[chosen, h, p],
        result.hi[chosen, h, p],
        color="tab:blue",
        alpha=0.25,
        label="80 % interval",
        step=None,
    )
    ax.plot(
        when,
        result.pred[chosen, h, p],
        color="tab:blue",
        lw=1.2,
        label=f"forecast {result.horizons_min[h]} min ahead",
    )
    ax.plot(when, truth, color="k", lw=1.0, label="count (valid)")
    faulty = ~report.valid[tau, p] & np.isfinite(data.free[tau, p])
    if faulty.any():
        ax.plot(
            np.array(when)[faulty],
            data.free[tau, p][faulty],
            "x",
            color="tab:red",
            ms=3,
            label="count flagged faulty",
        )
    ax.axhline(data.capacity[p], color="0.5", lw=0.8, ls=":", label="capacity")
    ax.set_ylabel("free spaces")
    ax.set_title(f"{data.names[p]}: one test week (UTC)")
    ax.legend(fontsize=8, loc="upper right", ncol=2)
    ax.grid(alpha=0.3)
    fig.autofmt_xdate()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
