"""The ``parkwise`` command line: every Parkwise command in one place."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Any, NoReturn

import typer
from rich.console import Console

from shared.site import Site, SiteError, load_site

app = typer.Typer(
    help="Parkwise: smart-parking platform.", no_args_is_help=True, pretty_exceptions_enable=False
)
site_app = typer.Typer(help="Site files: generate and check.", no_args_is_help=True)
app.add_typer(site_app, name="site")

err = Console(stderr=True)


def resolve_site_path(site: str) -> Path:
    """A site file path, or the id of a site shipped in ``deploy/sites``."""
    from services.runtime.sites import resolve_site_path as resolve

    try:
        return resolve(site)
    except FileNotFoundError as exc:
        raise typer.BadParameter(str(exc)) from exc


def open_site(site: str) -> Site:
    try:
        return load_site(resolve_site_path(site))
    except SiteError as exc:
        err.print(f"[red]invalid site:[/] {exc}")
        raise typer.Exit(2) from exc


SiteArg = Annotated[str, typer.Argument(help="Site file or shipped site id (e.g. uab-campus)")]


@app.command()
def simulate(
    site: SiteArg,
    out: Annotated[Path, typer.Option("--out", "-o", help="Trace file to write (JSON Lines)")],
    vehicles: Annotated[int, typer.Option(min=1, help="Number of vehicles")] = 1,
    duration: Annotated[float, typer.Option(min=1.0, help="Duration, seconds")] = 60.0,
    seed: Annotated[int, typer.Option(help="Random seed")] = 0,
) -> None:
    """Simulate vehicles on a site: RSSI reports in the wire format plus ground truth."""
    from field.simulator.trace import simulate_to_trace
    from services.console import phase

    path = resolve_site_path(site)
    open_site(site)
    with phase("simulating, scenario seconds", total=duration) as advance:
        summary = simulate_to_trace(
            path, vehicles, duration, seed, out, progress_callback=lambda t: advance(completed=t)
        )
    err.print(f"wrote {out}: " + ", ".join(f"{k} {v}" for k, v in summary.items()))


@app.command()
def track(
    site: SiteArg,
    reports: Annotated[
        Path, typer.Argument(help="RSSI reports, one JSON object a line (or a trace)")
    ],
    out: Annotated[Path, typer.Option("--out", "-o", help="Track estimates to write")],
    positioning: Annotated[str, typer.Option(help="ml | wapm | wapm-study | multilat")] = "ml",
    road: Annotated[str, typer.Option(help="none | project | road-ml")] = "road-ml",
    motion: Annotated[str, typer.Option(help="raw | cv | ct | imm | kf1d")] = "kf1d",
    strongest: Annotated[int | None, typer.Option(help="Use the k strongest readings")] = None,
    batch_ms: Annotated[int, typer.Option(help="Reports within this window form a batch")] = 50,
    self_calibrate: Annotated[
        bool,
        typer.Option(
            "--self-calibrate/--no-self-calibrate",
            help="Refit P0, gamma and sensor offsets from the reports as they come",
        ),
    ] = True,
    turn_rate: Annotated[
        list[float] | None,
        typer.Option(
            "--turn-rate",
            help="With --motion imm: add a fixed-rate turn pair at this rate, deg/s (repeatable)",
        ),
    ] = None,
) -> None:
    """Track vehicles offline: the same code the tracking service runs."""
    from services.tracking.config import TrackerConfig
    from services.tracking.filters import IMMParams
    from services.tracking.offline import OfflineError, track_file

    s = open_site(site)
    if turn_rate and motion != "imm":
        err.print("[red]error:[/] --turn-rate needs --motion imm")
        raise typer.Exit(2)
    try:
        config = TrackerConfig(imm=IMMParams.with_turns(turn_rate)) if turn_rate else None
    except ValueError as exc:
        err.print(f"[red]error:[/] {exc}")
        raise typer.Exit(2) from exc
    from rich.progress import Progress

    try:
        size = reports.stat().st_size
    except OSError:
        size = None  # track_file says why it cannot read it
    try:
        with Progress(console=err, transient=True) as progress:
            task = progress.add_task("tracking", total=size)

            def advance(done: int) -> None:
                progress.update(task, completed=done)

            summary = track_file(
                s,
                reports,
                out,
                positioning=positioning,
                road=road,
                motion=motion,
                strongest_k=strongest,
                batch_ms=batch_ms,
                self_calibrate=self_calibrate,
                errors=err,
                config=config,
                progress=advance,
            )
    except OfflineError as exc:
        err.print(f"[red]error:[/] {exc}")
        raise typer.Exit(2) from exc
    err.print(f"wrote {out}: " + ", ".join(f"{k} {v}" for k, v in summary.items()))


@site_app.command("grid")
def site_grid(
    spots: Annotated[int, typer.Option(min=10, help="Target number of spots")],
    out: Annotated[Path, typer.Option("--out", "-o")],
    seed: Annotated[int, typer.Option()] = 0,
) -> None:
    """Generate a city-grid site with about SPOTS parking spots."""
    from field.grid import generate_grid_for_spots, write_site

    doc = generate_grid_for_spots(spots, seed)
    write_site(doc, out)
    s = load_site(out)
    err.print(
        f"wrote {out}: {len(s.sensors)} spots, {len(s.roads)} roads, "
        f"{len(s.zones)} zones, {len(s.panels)} panels"
    )


@site_app.command("check")
def site_check(site: SiteArg) -> None:
    """Load a site file and print what it holds, or the first error in it."""
    s = open_site(site)
    Console().print(
        f"{s.id} ({s.name}): {len(s.sensors)} sensors, {len(s.roads)} roads, "
        f"{len(s.zones)} zones, {len(s.panels)} panels"
    )


@app.command()
def demo(
    vehicles: Annotated[int, typer.Option(min=1)] = 3,
    duration: Annotated[float, typer.Option(min=5.0)] = 120.0,
    workdir: Annotated[Path, typer.Option()] = Path("var/demo"),
) -> None:
    """Simulate the uab-campus site and track it offline, printing the accuracy achieved."""
    from services.tracking.offline import score_tracks

    workdir.mkdir(parents=True, exist_ok=True)
    trace = workdir / "uab-campus.trace.jsonl"
    tracks = workdir / "uab-campus.tracks.jsonl"
    simulate("uab-campus", out=trace, vehicles=vehicles, duration=duration, seed=1)
    track("uab-campus", trace, out=tracks)
    Console().print(score_tracks(trace, tracks))


# -- services -------------------------------------------------------------------------------

ConnectOpt = Annotated[
    list[str] | None,
    typer.Option("--connect", help="Zenoh endpoint(s) to connect to (else PARKWISE_BUS_CONNECT)"),
]


def _bus_settings(connect: list[str] | None) -> Any:
    from services.runtime.bus import BusSettings

    return BusSettings(connect=connect) if connect else BusSettings()


@app.command()
def router(
    listen: Annotated[
        list[str] | None, typer.Option("--listen", help="Endpoint(s) to listen on")
    ] = None,
) -> None:
    """A Zenoh router for the services on this machine (a Python session in router mode)."""
    from services.runtime.bus.router import main as router_main

    args: list[str] = []
    for endpoint in listen or ["tcp/127.0.0.1:7447"]:
        args += ["--listen", endpoint]
    raise typer.Exit(router_main(args))


def _settings(cls: Any, **given: Any) -> Any:
    """A service's settings: the environment, with the options given on top; exit 2 if bad."""
    from services.runtime.settings import SettingsError, load_settings

    try:
        return load_settings(cls, **given)
    except SettingsError as exc:
        err.print(f"[red]{exc}[/]")
        raise typer.Exit(2) from exc


def _run_service(name: str, settings: Any, build: Any, connect: list[str] | None) -> NoReturn:
    """Run a service on the runner with its settings; exit with its status."""
    from services.runtime.service import run_service

    code = run_service(
        name,
        settings,
        lambda site, bus: build(site, bus, settings),
        bus_settings=_bus_settings(connect),
    )
    raise typer.Exit(code)


ServiceSiteArg = Annotated[
    str | None,
    typer.Argument(help="Site file or shipped site id (else the service's SITE setting)"),
]
InstanceOpt = Annotated[
    str | None, typer.Option(help="This instance's name (health token, stats); unique")
]


@app.command()
def gateway(
    site: ServiceSiteArg = None,
    shards: Annotated[
        int | None, typer.Option(min=1, help="Tracking shards to spread vehicles over [1]")
    ] = None,
    instance: InstanceOpt = None,
    journal_capacity: Annotated[
        int | None,
        typer.Option(min=1, help="Accepted occupancy reports kept in full for recovery"),
    ] = None,
    connect: ConnectOpt = None,
) -> None:
    """The gateway: validates field reports, routes them on, publishes refusals
    (settings: PARKWISE_GATEWAY_*)."""
    from gateway.service import GatewayService
    from gateway.settings import GatewaySettings

    given = {"site": site, "shards": shards, "instance": instance}
    settings = _settings(GatewaySettings, **given, journal_capacity=journal_capacity)
    _run_service("gateway", settings, GatewayService, connect)


@app.command()
def tracking(
    site: ServiceSiteArg = None,
    shard: Annotated[
        list[int] | None, typer.Option(help="Shard(s) this instance wants to own [0]")
    ] = None,
    shards: Annotated[int | None, typer.Option(min=1, help="Total number of shards [1]")] = None,
    tick_ms: Annotated[int | None, typer.Option(min=1, max=1000, help="Batching tick")] = None,
    self_calibrate: Annotated[
        bool | None,
        typer.Option(
            "--self-calibrate/--no-self-calibrate",
            help="Refit the radio channel from live reports (off for a surveyed site) [on]",
            show_default=False,
        ),
    ] = None,
    instance: Annotated[
        str | None,
        typer.Option(
            help="Instance name (health token, stats at query/state/tracking/NAME);"
            " default tracking-<shards>. Give each instance of the same shards its own"
        ),
    ] = None,
    standby: Annotated[
        bool | None,
        typer.Option(
            "--standby/--no-standby",
            help="While another instance owns a shard, keep its snapshots and recent reports"
            " to take over without a gap (--no-standby: resume from --state-dir only) [on]",
            show_default=False,
        ),
    ] = None,
    state_dir: Annotated[
        Path | None,
        typer.Option(help="Write each owned shard's snapshot here; resume from it at start"),
    ] = None,
    snapshot_ms: Annotated[
        int | None, typer.Option(min=10, max=60_000, help="Snapshot period of an owned shard")
    ] = None,
    settle_ms: Annotated[
        int | None,
        typer.Option(
            min=0, max=60_000, help="Watch the other candidates this long before claiming"
        ),
    ] = None,
    connect: ConnectOpt = None,
) -> None:
    """A tracking instance: one tracker per vehicle of the shards it owns
    (settings: PARKWISE_TRACKING_*)."""
    from services.tracking.service import TrackingService
    from services.tracking.settings import TrackingSettings

    settings = _settings(
        TrackingSettings,
        site=site,
        shard=shard,
        shards=shards,
        tick_ms=tick_ms,
        self_calibrate=self_calibrate,
        instance=instance,
        standby=standby,
        state_dir=state_dir,
        snapshot_ms=snapshot_ms,
        settle_ms=settle_ms,
    )
    _run_service("tracking", settings, TrackingService, connect)


def _engine(database_url: str) -> Any:
    """The database engine of a URL (a SQLite file's folder made first)."""
    from services.parking.store import make_engine

    if database_url.startswith("sqlite:///"):
        Path(database_url.removeprefix("sqlite:///")).parent.mkdir(parents=True, exist_ok=True)
    return make_engine(database_url)


DatabaseOpt = Annotated[
    str | None,
    typer.Option(
        help="SQLAlchemy URL (PARKWISE_PARKING_DATABASE_URL or DATABASE_URL;"
        " the SQLite file var/parkwise.db by default)"
    ),
]


@app.command()
def parking(
    site: ServiceSiteArg = None,
    database_url: DatabaseOpt = None,
    connect: ConnectOpt = None,
) -> None:
    """The parking service: occupancy, zone counts, panels and guidance, persisted
    (settings: PARKWISE_PARKING_*)."""
    from services.parking.service import ParkingService
    from services.parking.settings import ParkingSettings
    from services.parking.store import migrate

    settings = _settings(ParkingSettings, site=site, database_url=database_url)
    engine = _engine(settings.database_url)
    migrate(engine)

    def build(s: Site, bus: Any, settings: ParkingSettings) -> ParkingService:
        return ParkingService(s, bus, engine, settings)

    _run_service("parking", settings, build, connect)


@app.command("db-migrate")
def db_migrate(database_url: DatabaseOpt = None) -> None:
    """Bring the parking database to the newest schema (Alembic), then exit."""
    from sqlalchemy.exc import OperationalError

    from services.parking.settings import ParkingSettings
    from services.parking.store import migrate

    settings = _settings(ParkingSettings, database_url=database_url)
    engine = _engine(settings.database_url)
    try:
        migrate(engine)
    except OperationalError as exc:
        err.print(f"[red]database unreachable:[/] {exc.orig}")
        raise typer.Exit(1) from exc
    finally:
        engine.dispose()
    err.print("database schema up to date")


@app.command()
def feed(
    site: SiteArg,
    vehicles: Annotated[int, typer.Option(min=1)] = 5,
    duration: Annotated[float, typer.Option(min=1.0, help="Scenario seconds")] = 3600.0,
    seed: Annotated[int, typer.Option()] = 0,
    speed: Annotated[float, typer.Option(min=0.01, help="x real time")] = 1.0,
    frame_ms: Annotated[
        float,
        typer.Option(min=0.0, help="A station's reports of this window in one frame (0: alone)"),
    ] = 20.0,
    relays: Annotated[
        int,
        typer.Option(min=0, help="Roadside stations carrying the vehicles' reports (0: none)"),
    ] = 0,
    connect: ConnectOpt = None,
) -> None:
    """Simulated base stations and spot sensors, publishing on the bus in real time."""
    from field.feed import feed as run_feed
    from services.runtime.logs import configure_logging
    from services.runtime.service import serve

    s = open_site(site)
    configure_logging("feed")

    async def main(bus: Any) -> None:
        sent = await run_feed(
            s,
            bus,
            vehicles=vehicles,
            duration_s=duration,
            seed=seed,
            speed=speed,
            frame_ms=frame_ms,
            relays=relays,
        )
        err.print(f"feed done: {dict(sent)}")

    raise typer.Exit(serve("feed", main, _bus_settings(connect)))


@app.command()
def run(
    site: Annotated[str, typer.Argument(help="Site file or shipped site id")] = "uab-campus",
    vehicles: Annotated[int, typer.Option(min=1, help="Simulated vehicles")] = 5,
    shards: Annotated[int, typer.Option(min=1, help="Tracking shards")] = 1,
    listen: Annotated[str, typer.Option(help="Router endpoint")] = "tcp/127.0.0.1:7447",
    no_feed: Annotated[bool, typer.Option("--no-feed", help="Without the simulated feed")] = False,
    api_port: Annotated[int, typer.Option(help="Port of the API (http://127.0.0.1:PORT)")] = 8000,
    for_seconds: Annotated[
        float | None, typer.Option(help="Stop after this long (default: until Ctrl-C)")
    ] = None,
) -> None:
    """The local platform: router, gateway, tracking, parking, the API and a simulated feed."""
    from services.launcher import Platform, platform_services

    open_site(site)
    specs = platform_services(
        site, listen, vehicles=vehicles, shards=shards, feed=not no_feed, api_port=api_port
    )
    platform = Platform(specs, listen)
    try:
        platform.start()
    except RuntimeError as exc:
        platform.stop()
        err.print(f"[red]{exc}[/]")
        raise typer.Exit(1) from exc
    raise typer.Exit(platform.watch(for_seconds))


@app.command()
def api(
    site: Annotated[
        str | None, typer.Option(help="Site file or shipped site id (PARKWISE_API_SITE)")
    ] = None,
    host: Annotated[str | None, typer.Option(help="Listen address (PARKWISE_API_HOST)")] = None,
    port: Annotated[int | None, typer.Option(help="Listen port (PARKWISE_API_PORT)")] = None,
    instance: InstanceOpt = None,
    connect: ConnectOpt = None,
) -> None:
    """The public API: REST, WebSocket, NGSI-LD and DATEX II (settings: PARKWISE_API_*)."""
    from services.api.service import ApiService
    from services.api.settings import ApiSettings

    settings = _settings(ApiSettings, site=site, host=host, port=port, instance=instance)
    _run_service("api", settings, ApiService, connect)


@app.command()
def health(
    service: Annotated[str, typer.Argument(help="gateway, tracking, parking or api")],
    site: Annotated[str, typer.Option(help="Site id")] = "uab-campus",
    timeout: Annotated[float, typer.Option(min=0.1, help="Seconds to wait")] = 5.0,
    connect: ConnectOpt = None,
) -> None:
    """Exit 0 if an instance of SERVICE holds its liveliness token on the bus (healthchecks)."""
    import asyncio

    from shared.keys import SiteKeys

    async def check() -> bool:
        from services.runtime.bus.zenoh_bus import ZenohBus

        async with await ZenohBus.open(_bus_settings(connect)) as bus:
            watch = bus.watch_liveliness(SiteKeys(site).alive_watch(service))
            try:
                async with asyncio.timeout(timeout):
                    while True:
                        if (await watch.recv()).alive:
                            return True
            except TimeoutError:
                return False

    alive = asyncio.run(check())
    err.print(f"{service}: {'alive' if alive else 'no live instance'}")
    raise typer.Exit(0 if alive else 1)


@app.command("hash-password")
def hash_password(
    password: Annotated[str, typer.Option(prompt=True, hide_input=True, confirmation_prompt=True)],
) -> None:
    """An argon2 hash of an operator password, for PARKWISE_API_OPERATORS."""
    from argon2 import PasswordHasher

    sys.stdout.write(PasswordHasher().hash(password) + "\n")


@app.command("pairing-code")
def pairing_code(
    vehicle: Annotated[str, typer.Argument(help="Vehicle id")],
    site: Annotated[str, typer.Option(help="Site id")] = "uab-campus",
) -> None:
    """The code an in-vehicle unit shows to pair a phone (needs the API's secret settings)."""
    from services.api.auth import Authority
    from services.api.settings import ApiSettings

    sys.stdout.write(Authority(ApiSettings(), open_site(site).id).pairing_code(vehicle) + "\n")


def _register_plugins() -> None:
    from field.replay.commands import register as register_replay
    from services.carparks.cli import carparks_app
    from services.forecast.cli import forecast_app

    register_replay(app)
    app.add_typer(carparks_app, name="carparks")
    app.add_typer(forecast_app, name="forecast")
    try:
        from bench.cli import bench_app
    except ImportError:  # an installation without the benchmarks
        return
    app.add_typer(bench_app, name="bench")


_register_plugins()


def main() -> None:
    app()


if __name__ == "__main__":
    main()
