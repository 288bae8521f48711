"""``parkwise bench``: the benchmarks, each printing a table and, last, one JSON line."""

from __future__ import annotations

from importlib.util import find_spec
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

# the bench extra (pyproject.toml); without it `parkwise` has no bench command
# (services/cli.py skips an ImportError here). Found, not imported: every command pays this.
BENCH_EXTRA = ("aiohttp", "filterpy", "httpx", "matplotlib", "websockets")
_MISSING = [m for m in BENCH_EXTRA if find_spec(m) is None]
if _MISSING:
    raise ImportError(f"the bench extra is not installed (no {', '.join(_MISSING)})")

from bench.hostile import register as register_hostile  # noqa: E402
from services.console import emit_json_line  # noqa: E402

__all__ = ["bench_app", "emit_json_line"]

bench_app = typer.Typer(
    help="Benchmarks: each prints a table and, last, one JSON line.", no_args_is_help=True
)
err = Console(stderr=True)


@bench_app.command("speed")
def bench_speed(
    steps: Annotated[int, typer.Option(help="Timed steps per size for the batched engine")] = 20,
) -> None:
    """Microseconds per vehicle-step: filterpy reference vs the batched engine."""
    from bench import speed

    console = Console()
    result = speed.run(steps=steps, console=console)
    emit_json_line(
        {
            "bench": "speed",
            "us_per_step_10000": result["us_per_step_10000"],
            "ratio_vs_filterpy_10000": result["ratio_vs_filterpy_10000"],
            "max_abs_dx_m": result["max_abs_dx_m"],
        }
    )


@bench_app.command("localization")
def bench_localization(
    spots: Annotated[int, typer.Option(min=100, help="Spots of the generated grid")] = 2000,
    vehicles: Annotated[int, typer.Option(min=1, help="Simulated vehicles")] = 100,
    duration: Annotated[float, typer.Option(min=2.0, help="Seconds of their reports")] = 12.0,
    batch: Annotated[
        list[int] | None, typer.Option("--batch", min=1, help="Batch size (repeatable)")
    ] = None,
    repeats: Annotated[int, typer.Option(min=1, help="Timed repeats, the best kept")] = 5,
    budget: Annotated[float, typer.Option(min=0.0, help="Seconds per repeat")] = 0.05,
    only_default: Annotated[
        bool, typer.Option("--only-default", help="Only the default locator")
    ] = False,
) -> None:
    """Microseconds per report of each locator (readings included), by batch size."""
    from bench import localization

    emit_json_line(
        localization.run(
            spots,
            vehicles,
            duration,
            tuple(batch) if batch else localization.BATCHES,
            repeats=repeats,
            budget_s=budget,
            only_default=only_default,
            console=Console(),
        )
    )


@bench_app.command("forecast")
def bench_forecast(
    test_weeks: Annotated[int, typer.Option(min=1, help="Last weeks of the data held out")] = 8,
    stride: Annotated[int, typer.Option(min=1, help="Score every n-th origin slot")] = 1,
    out: Annotated[
        Path | None, typer.Option("--out", help="Folder for the plots (e.g. docs)")
    ] = None,
) -> None:
    """Free-space forecasts on the Dresden car parks: MAE per horizon beside three baselines,
    interval coverage and the causality check (data/dresden-carparks)."""
    from bench import forecast

    result = forecast.run(test_weeks=test_weeks, stride=stride, console=Console(), out_dir=out)
    keys = (
        "bench", "ratio_vs_best_baseline_15", "ratio_vs_best_baseline_30",
        "ratio_vs_best_baseline_60", "ratio_vs_best_baseline_120", "mae_60", "mae_pct_60",
        "interval_coverage", "causal",
    )  # fmt: skip
    emit_json_line({k: result[k] for k in keys if k in result})


@bench_app.command("accuracy")
def bench_accuracy(
    runs: Annotated[int, typer.Option(help="Monte Carlo runs per scored configuration")] = 200,
    out: Annotated[Path, typer.Option(help="Results folder (Markdown and PNG)")] = Path("results"),
    seed: Annotated[int, typer.Option()] = 2026,
) -> None:
    """Monte Carlo accuracy tables of the tracking pipelines."""
    from bench import accuracy

    result = accuracy.run(runs=runs, out=out, seed=seed, console=Console())
    emit_json_line(result)


@bench_app.command("gateway")
def bench_gateway(
    reports: Annotated[int, typer.Option(min=100, help="Reports per round")] = 20_000,
    rounds: Annotated[int, typer.Option(min=1, help="Alternating rounds of each relay")] = 3,
    frame: Annotated[
        int, typer.Option(min=1, help="Reports per station frame from the field (1: alone)")
    ] = 1,
) -> None:
    """Accepted reports per second through the gateway against a bare Zenoh relay."""
    from bench import gateway

    emit_json_line(gateway.run(reports=reports, rounds=rounds, console=Console(), frame=frame))


@bench_app.command("faults")
def bench_faults(
    only: Annotated[
        list[str] | None, typer.Option("--only", help="Run only this scenario (repeatable)")
    ] = None,
    work: Annotated[
        Path | None, typer.Option(help="Where the logs go (a temporary directory by default)")
    ] = None,
) -> None:
    """Fault injection: kill -9 of parking and tracking, PostgreSQL and router restarts."""
    import tempfile

    from bench import faults

    console = Console()
    with tempfile.TemporaryDirectory(prefix="parkwise-faults-") as tmp:
        figures = faults.run(work or Path(tmp), console, only)
    emit_json_line(figures)
    ok = figures["occupancy_lost"] == 0 and figures["max_recovery_s"] is not None
    raise typer.Exit(0 if ok else 1)


@bench_app.command("api")
def bench_api(
    duration: Annotated[float, typer.Option(min=1.0, help="Seconds of each load phase")] = 10.0,
    concurrency: Annotated[int, typer.Option(min=1, help="HTTP clients")] = 16,
    vehicles: Annotated[int, typer.Option(min=1, help="Live vehicles")] = 200,
    ws_clients: Annotated[int, typer.Option(min=1, help="WebSocket clients")] = 1000,
    ws_rate: Annotated[float, typer.Option(min=0.1, help="Probe estimates a second")] = 10.0,
) -> None:
    """API latency under load from a second process, and WebSocket fan-out."""
    from bench.api import run as run_api

    emit_json_line(run_api(duration, concurrency, vehicles, ws_clients, ws_rate, console=err))


@bench_app.command("e2e")
def bench_e2e(
    vehicles: Annotated[
        int, typer.Option(min=1, help="Simulated vehicles, 1 report/s each")
    ] = 5000,
    duration: Annotated[float, typer.Option(min=3.0, help="Seconds of traffic")] = 60.0,
    shards: Annotated[int, typer.Option(min=1, help="Tracking shards")] = 2,
    self_calibrate: Annotated[
        bool,
        typer.Option("--self-calibrate/--no-self-calibrate", help="Tracking refits the channel"),
    ] = True,
    stages: Annotated[
        bool, typer.Option("--stages", help="Also time the gateway and tracking outputs")
    ] = False,
    stations: Annotated[
        int,
        typer.Option(min=0, help="Roadside stations carrying the reports (0: each unit alone)"),
    ] = 20,
    frame_ms: Annotated[
        float, typer.Option(min=0.0, help="A station's reports of this window in one frame")
    ] = 20.0,
) -> None:
    """The whole platform: report publish to position on a WebSocket, and messages lost."""
    from bench.e2e import run as run_e2e

    emit_json_line(
        run_e2e(
            vehicles,
            duration,
            shards=shards,
            console=err,
            self_calibrate=self_calibrate,
            stages=stages,
            stations=stations,
            frame_ms=frame_ms,
        )
    )


@bench_app.command("refit")
def bench_refit(
    vehicles: Annotated[int, typer.Option(min=1, help="Simulated vehicles, 1 report/s each")] = 500,
    duration: Annotated[float, typer.Option(min=10.0, help="Seconds of reports")] = 60.0,
    mode: Annotated[
        list[str] | None,
        typer.Option("--mode", help="inline, thread or process (repeatable; all by default)"),
    ] = None,
) -> None:
    """How long a tracking step waits for a self-calibration refit, per refit mode."""
    from bench import refit
    from services.tracking.calibration.worker import REFIT_MODES

    modes = mode or list(REFIT_MODES)
    bad = [m for m in modes if m not in REFIT_MODES]
    if bad:
        raise typer.BadParameter(f"unknown mode(s) {bad}; choose from {list(REFIT_MODES)}")
    emit_json_line(refit.run(vehicles, duration, modes=modes, console=Console()))  # type: ignore[arg-type]


@bench_app.command("guidance")
def bench_guidance(
    spots: Annotated[int, typer.Option(min=100)] = 50_000,
    queries: Annotated[int, typer.Option(min=100)] = 20_000,
    seed: Annotated[int, typer.Option()] = 2026,
) -> None:
    """Guidance query latency on a generated city."""
    from bench import guidance

    result = guidance.run(spots=spots, queries=queries, seed=seed, console=Console())
    emit_json_line(result)


register_hostile(bench_app)
