"""``parkwise forecast``: backtests of the free-space forecast and the faults of a feed."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import orjson
import typer
from rich.console import Console
from rich.table import Table

__all__ = ["forecast_app"]

forecast_app = typer.Typer(
    help="Forecasts of free spaces in car parks, and the faults of their feeds.",
    no_args_is_help=True,
)
err = Console(stderr=True)

MetaArg = Annotated[Path, typer.Argument(help="META.csv: place_id,name,capacity,lat,lon")]
FreeArg = Annotated[Path, typer.Argument(help="FREE.csv or FREE.csv.gz: slot_utc,<place_id>...")]


def _horizons(text: str) -> list[int]:
    try:
        values = [int(part) for part in text.split(",") if part.strip()]
    except ValueError as exc:
        raise typer.BadParameter(f"{text!r} is not a list of minutes") from exc
    if not values or len(set(values)) != len(values):
        raise typer.BadParameter("give distinct horizons, e.g. 15,30,60,120")
    return values


@forecast_app.command("backtest")
def backtest(
    meta: MetaArg,
    free: FreeArg,
    start: Annotated[
        str, typer.Option("--from", help="First origin (ISO, UTC); the model learns from before it")
    ],
    out: Annotated[Path, typer.Option("--out", "-o", help="FORECASTS.csv to write")],
    every: Annotated[int, typer.Option(min=1, help="Minutes between origins")] = 15,
    horizons: Annotated[str, typer.Option(help="Minutes ahead, comma-separated")] = "15,30,60,120",
    refit_days: Annotated[
        int, typer.Option(min=0, help="Fit again every N days on the data so far (0: never)")
    ] = 0,
) -> None:
    """Forecast every place at every origin from --from on, each from the data up to it.

    Writes origin_utc,place_id,horizon_min,free_pred,free_lo,free_hi (80 % interval), one
    row per origin, place and horizon. A place whose feed is down or faulty at an origin
    still has its rows: its last usable count up to 2 h old is carried forward by the model,
    and beyond that the forecast is its weekday and time-of-day profile with the wider
    interval of the profile's own errors. The model is fitted on the data before --from
    (and again every --refit-days on the data up to then).
    """
    from services.console import phase
    from services.forecast.backtest import run_backtest, write_forecasts
    from services.forecast.data import ForecastDataError, load_carparks, parse_utc

    try:
        steps = _horizons(horizons)
        data = load_carparks(meta, free)
        first = data.index_of(parse_utc(start))
        step_min = data.step_s // 60
        if every % step_min:
            raise typer.BadParameter(f"--every must be a multiple of {step_min} min")
        every_slots = every // step_min
        total = len(range(first, data.n_slots, every_slots))
        with phase("forecasting, origins", total=total) as advance:
            result = run_backtest(
                data,
                first,
                every_slots,
                steps,
                refit_every=refit_days * 86400 // data.step_s or None,
                progress=lambda n: advance(completed=n),
            )
        rows = write_forecasts(result, out)
    except (ForecastDataError, ValueError) as exc:
        err.print(f"[red]forecast backtest:[/] {exc}")
        raise typer.Exit(2) from exc
    err.print(
        f"{rows} rows: {len(result.origins)} origins x {len(result.place_ids)} places x "
        f"{len(steps)} horizons -> {out}"
    )


@forecast_app.command("faults")
def faults(
    meta: MetaArg,
    free: FreeArg,
    as_json: Annotated[
        bool, typer.Option("--json", help="One JSON object per fault instead of a table")
    ] = False,
) -> None:
    """The faults of a feed: gaps, stuck counts, closures, counts above capacity."""
    from services.forecast.data import ForecastDataError, load_carparks
    from services.forecast.faults import FaultKind, detect_faults

    try:
        data = load_carparks(meta, free)
    except ForecastDataError as exc:
        err.print(f"[red]forecast faults:[/] {exc}")
        raise typer.Exit(2) from exc
    report = detect_faults(data)
    if as_json:
        for fault in report.faults:
            sys.stdout.write(orjson.dumps(fault.as_row()).decode() + "\n")
        return
    table = Table(title="Faults by place: records (hours)")
    table.add_column("place")
    for kind in FaultKind:
        table.add_column(str(kind), justify="right")
    table.add_column("valid", justify="right")
    for p, place in enumerate(data.place_ids):
        found = report.by_place(place)
        cells = []
        for kind in FaultKind:
            mine = [f for f in found if f.kind is kind]
            hours = sum(f.hours for f in mine)
            cells.append(f"{len(mine)} ({hours:.0f})" if mine else "")
        table.add_row(place, *cells, f"{report.valid[:, p].mean():.0%}")
    Console().print(table)
