"""``parkwise record``, ``parkwise replay`` and ``parkwise demo-traces``.

``register(app)`` adds the three commands to a Typer app (``services.cli`` calls it;
``python -m field.replay`` runs them on their own). Both bus commands open a client
session like the services (``PARKWISE_BUS_*``, ``--connect``), stop cleanly on SIGINT or
SIGTERM (a second signal is not caught), print a summary on stderr and, last, one JSON
line on stdout.
"""

from __future__ import annotations

import asyncio
import signal
from collections.abc import Callable, Coroutine
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any, TypeVar

import typer
from rich.console import Console

from services.console import emit_json_line
from services.runtime.bus import Bus, BusConnectError, BusSettings

__all__ = ["SeqBase", "demo_traces_command", "record_command", "register", "replay_command"]

T = TypeVar("T")
err = Console(stderr=True)

ConnectOpt = Annotated[
    list[str] | None,
    typer.Option("--connect", help="Zenoh endpoint(s) to connect to (else PARKWISE_BUS_CONNECT)"),
]


class SeqBase(StrEnum):
    """Where replayed sequence numbers start."""

    trace = "trace"
    clock = "clock"


def register(app: typer.Typer) -> None:
    """Add ``record``, ``replay`` and ``demo-traces`` to ``app``."""
    app.command("record")(record_command)
    app.command("replay")(replay_command)
    app.command("demo-traces")(demo_traces_command)


# --- helpers ---------------------------------------------------------------------------


def _site_id(site: str) -> str:
    """The site id of a site file, of a shipped site, or ``site`` itself if it is an id."""
    from services.runtime.sites import resolve_site_path
    from shared.keys import KeySpaceError, check_chunk
    from shared.site import SiteError, load_site

    try:
        path = resolve_site_path(site)
    except FileNotFoundError:
        pass
    else:
        try:
            return load_site(path).id
        except SiteError as exc:
            err.print(f"[red]invalid site:[/] {exc}")
            raise typer.Exit(2) from exc
    try:
        check_chunk(site, "site")
    except KeySpaceError as exc:
        raise typer.BadParameter(f"no site file {site!r} and not a site id: {exc}") from exc
    err.print(f"[yellow]no site file {site!r}: taken as a site id[/]")
    return site


def _settings(connect: list[str] | None) -> BusSettings:
    return BusSettings(connect=connect) if connect else BusSettings()


def _run_on_bus(
    settings: BusSettings, body: Callable[[Bus, asyncio.Event], Coroutine[Any, Any, T]]
) -> T:
    """Open the bus, run ``body(bus, stop)``; the first SIGINT or SIGTERM sets ``stop``."""
    from services.runtime.bus.zenoh_bus import ZenohBus

    async def runner() -> T:
        loop = asyncio.get_running_loop()
        stop = asyncio.Event()

        def on_signal(sig: signal.Signals) -> None:
            stop.set()
            loop.remove_signal_handler(sig)  # a second one is not caught: a way out

        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, on_signal, sig)
        async with await ZenohBus.open(settings) as bus:
            return await body(bus, stop)

    try:
        return asyncio.run(runner())
    except BusConnectError as exc:
        err.print(f"[red]cannot connect:[/] {exc}")
        raise typer.Exit(1) from exc


# --- record ----------------------------------------------------------------------------


def record_command(
    site: Annotated[str, typer.Argument(help="Site file, shipped site id, or a site id")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Trace file to write (JSON Lines)")],
    duration: Annotated[
        float | None, typer.Option(min=0.0, help="Stop after this many seconds")
    ] = None,
    count: Annotated[int | None, typer.Option(min=1, help="Stop after this many records")] = None,
    connect: ConnectOpt = None,
) -> None:
    """Record a site's field traffic (RSSI, occupancy, simulated truth) into a trace."""
    from rich.progress import Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

    from field.replay.recorder import RecordSummary, record

    site_id = _site_id(site)
    settings = _settings(connect)

    async def body(bus: Bus, stop: asyncio.Event) -> RecordSummary:
        with Progress(
            SpinnerColumn(),
            TextColumn("{task.description}"),
            TimeElapsedColumn(),
            console=err,
            transient=True,
        ) as progress:
            task = progress.add_task("subscribing", total=None)
            live: list[RecordSummary] = []

            def ready(summary: RecordSummary) -> None:
                live.append(summary)
                err.print(f"recording {', '.join(summary.keys)} into {out}")

            async def ticker() -> None:
                while True:
                    if live:
                        s = live[0]
                        skipped = sum(s.skipped.values())
                        progress.update(task, description=f"{s.records} records, {skipped} skipped")
                    await asyncio.sleep(0.25)

            ticking = asyncio.create_task(ticker())
            try:
                return await record(
                    bus,
                    site_id,
                    out,
                    duration_s=duration,
                    count=count,
                    stop=stop,
                    generator={"connect": list(settings.connect)},
                    on_ready=ready,
                )
            finally:
                ticking.cancel()

    try:
        summary = _run_on_bus(settings, body)
    except OSError as exc:
        err.print(f"[red]cannot write {out}:[/] {exc}")
        raise typer.Exit(1) from exc
    written = ", ".join(f"{k} {v}" for k, v in sorted(summary.written.items())) or "nothing"
    skipped = ", ".join(f"{k} {v}" for k, v in sorted(summary.skipped.items())) or "none"
    err.print(
        f"wrote {out}: {summary.records} records ({written}) in {summary.duration_s:.1f} s, "
        f"{summary.bytes} bytes; skipped: {skipped}; dropped {summary.dropped}"
    )
    emit_json_line(summary.as_dict())


# --- replay ----------------------------------------------------------------------------


def replay_command(
    trace: Annotated[
        Path, typer.Argument(help="Trace file (JSON Lines)", exists=True, dir_okay=False)
    ],
    speed: Annotated[float, typer.Option(help="x real time (> 0)")] = 1.0,
    loop: Annotated[bool, typer.Option("--loop", help="Repeat until stopped")] = False,
    loops: Annotated[int, typer.Option(min=1, help="Rounds to play")] = 1,
    site: Annotated[
        str | None, typer.Option(help="Publish under this site (file or id), not the trace's")
    ] = None,
    gap: Annotated[
        float, typer.Option(min=0.0, help="Trace seconds from a loop's end to the next")
    ] = 1.0,
    seq_base: Annotated[
        SeqBase,
        typer.Option(
            help="trace: loop 1 sends the trace's seq; clock: all shifted by the start "
            "time in ms, so a restarted replayer is not refused as a replay"
        ),
    ] = SeqBase.trace,
    wait: Annotated[
        float, typer.Option(min=0.0, help="Seconds to wait for subscribers before sending")
    ] = 5.0,
    frame_ms: Annotated[
        float,
        typer.Option(min=0.0, help="A station's reports of this window in one frame (0: alone)"),
    ] = 20.0,
    connect: ConnectOpt = None,
) -> None:
    """Publish a trace on the field keys as base stations and sensors would, paced."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn
    from rich.progress import TimeElapsedColumn as Elapsed

    from field.replay.replayer import ReplayProgress, ReplaySummary, plan_replay, replay
    from field.replay.schedule import ReplayError
    from field.simulator.trace import TraceError

    if not speed > 0:
        raise typer.BadParameter("speed must be positive", param_hint="--speed")
    if loop and loops != 1:
        raise typer.BadParameter("use --loop or --loops N, not both", param_hint="--loops")
    rounds = None if loop else loops
    site_id = _site_id(site) if site is not None else None
    try:
        plan = plan_replay(trace)
    except (TraceError, ReplayError) as exc:
        err.print(f"[red]cannot replay:[/] {exc}")
        raise typer.Exit(2) from exc
    per_loop = plan.scan.records
    kinds = ", ".join(f"{k} {v}" for k, v in plan.scan.counts.items())
    err.print(
        f"{trace}: {per_loop} records ({kinds}) of site {plan.header.site}, at {speed:g}x, "
        + ("until stopped" if rounds is None else f"{rounds} loop(s)")
    )

    async def body(bus: Bus, stop: asyncio.Event) -> ReplaySummary:
        with Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            Elapsed(),
            console=err,
        ) as progress:
            total = per_loop if rounds is None else per_loop * rounds
            task = progress.add_task("waiting for subscribers", total=total)

            def show(p: ReplayProgress) -> None:
                if rounds is None:
                    progress.update(
                        task, description=f"loop {p.loop + 1}", completed=p.sent_in_loop
                    )
                else:
                    progress.update(
                        task, description=f"loop {p.loop + 1}/{rounds}", completed=p.sent
                    )

            return await replay(
                bus,
                plan,
                speed=speed,
                loops=rounds,
                site=site_id,
                gap_ms=round(gap * 1000),
                seq_from_clock=seq_base is SeqBase.clock,
                wait_s=wait,
                stop=stop,
                progress=show,
                frame_ms=frame_ms,
            )

    summary = _run_on_bus(_settings(connect), body)
    if summary.no_subscriber:
        err.print(
            f"[yellow]no subscriber known for {', '.join(summary.no_subscriber)} before the "
            "first record: sent anyway[/]"
        )
    rate = sum(summary.sent.values()) / summary.duration_s if summary.duration_s > 0 else 0.0
    err.print(
        "sent "
        + ", ".join(f"{k} {summary.sent.get(k, 0)}" for k in ("rssi", "occupancy", "truth"))
        + f" in {summary.loops} loop(s), {summary.duration_s:.1f} s ({rate:.0f}/s)"
        + (f", {summary.slips} slip(s) behind schedule" if summary.slips else "")
        + (", stopped" if summary.stopped else "")
    )
    emit_json_line(summary.as_dict())


# --- demo traces -------------------------------------------------------------------------


def demo_traces_command(
    directory: Annotated[
        Path | None, typer.Option("--dir", help="Where to write them (default var/traces)")
    ] = None,
    force: Annotated[bool, typer.Option("--force", help="Regenerate even if present")] = False,
) -> None:
    """Generate the demo traces (uab-campus, grid-2000) if they are missing."""
    from field.replay.demo import DEFAULT_DIR, ensure_demo_traces

    for name, path in ensure_demo_traces(directory or DEFAULT_DIR, force=force).items():
        err.print(f"{name}: {path}")
        emit_json_line({"demo_trace": name, "path": str(path)})
