"""``parkwise bench api``: API latency under load from a second process, and WebSocket fan-out.

The platform's router, gateway, parking service and API run as their own processes on a
generated city grid (2,000 spots, 70 % occupied); the bench process seeds live tracks for
``vehicles`` vehicles on the bus and keeps them moving (one estimate per vehicle a second).

1. HTTP: a second process (``bench.api_load http``) runs ``concurrency`` clients
   for ``duration_s``, alternating GET ``/api/v1/vehicles/{v}`` (served from the API's live
   cache) and POST ``/api/v1/vehicles/{v}/guidance`` (a query to the parking service, which
   routes over the road graph and places a hold); p50 / p99 of each.
2. WebSocket: a second process opens ``ws_clients`` connections subscribed to one probe
   vehicle; the bench publishes the probe's estimate ``ws_rate_hz`` times a second, each
   stamped with the wall clock at publish; every client records each frame's delivery
   delay. p50 / p99 over all deliveries, and deliveries missing.
"""

from __future__ import annotations

import asyncio
import os
import socket
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import orjson
from rich.console import Console
from rich.table import Table

from services.launcher import Platform, ServiceSpec
from services.runtime.bus import BusSettings
from services.runtime.bus.zenoh_bus import ZenohBus
from shared.frames import track_frame_bytes
from shared.keys import SiteKeys
from shared.site import Site, load_site

__all__ = ["bench_platform", "run", "seed_estimate"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def seed_estimate(site: Site, vehicle: str, ts_ms: int, x: float, y: float) -> bytes:
    """A plausible confirmed TrackEstimate payload at ``(x, y)`` (local frame)."""
    lat, lon = site.frame.to_wgs84(x, y)
    return orjson.dumps(
        {
            "v": 1,
            "vehicle": vehicle,
            "ts_ms": ts_ms,
            "lat": float(lat),
            "lon": float(lon),
            "x_m": x,
            "y_m": y,
            "vx_mps": 0.5,
            "vy_mps": 0.5,
            "cov_xy_m2": [[1.5, 0.1], [0.1, 1.2]],
            "model_probs": {"cv": 0.9, "ct": 0.1},
            "status": "confirmed",
            "road": None,
            "along_m": None,
            "speed_mps": 0.71,
            "heading_deg": 45.0,
            "fix_method": "ml",
        }
    )


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def _wait_ready(url: str, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            if httpx.get(f"{url}/readyz", timeout=1).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        if time.monotonic() > deadline:
            raise RuntimeError("the API did not become ready")
        time.sleep(0.2)


@contextmanager
def bench_platform(
    tmp: Path, site_path: Path, field_side: Sequence[ServiceSpec]
) -> Iterator[tuple[str, str]]:
    """Router, ``field_side`` (gateway, tracking shards), parking and API on ``site_path``,
    as their own processes with their logs in ``tmp``; yields (router endpoint, API URL)
    once the API is ready, and stops them all."""
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    specs = [
        ServiceSpec("router", ("router", "--listen", endpoint)),
        *field_side,
        ServiceSpec("parking", ("parking", str(site_path))),
        ServiceSpec("api", ("api", "--site", str(site_path), "--port", str(port))),
    ]
    with (tmp / "platform.log").open("w") as log:
        platform = Platform(
            specs,
            endpoint,
            console=Console(file=log, width=200),
            env={"DATABASE_URL": f"sqlite:///{tmp / 'parking.db'}"},
        )
        platform.start()
        try:
            _wait_ready(url)
            yield endpoint, url
        finally:
            platform.stop()


def _frame(estimate: bytes) -> bytes:
    """One estimate as the frame a tracking shard would publish."""
    return track_frame_bytes(0, _now_ms(), [estimate])


def _now_ms() -> int:
    return time.time_ns() // 1_000_000


def run(
    duration_s: float = 10.0,
    concurrency: int = 16,
    vehicles: int = 200,
    ws_clients: int = 1000,
    ws_rate_hz: float = 10.0,
    spots: int = 2000,
    console: Console | None = None,
) -> dict[str, Any]:
    from field.grid import generate_grid_for_spots, write_site

    console = console or Console(stderr=True)
    tmp = Path(tempfile.mkdtemp(prefix="parkwise-bench-api-"))
    site_path = write_site(generate_grid_for_spots(spots, seed=7), tmp / "grid.geojson")
    site = load_site(site_path)
    keys = SiteKeys(site.id)
    with bench_platform(tmp, site_path, [ServiceSpec("gateway", ("gateway", str(site_path)))]) as (
        endpoint,
        url,
    ):
        return asyncio.run(
            _bench(
                site,
                keys,
                endpoint,
                url,
                duration_s,
                concurrency,
                vehicles,
                ws_clients,
                ws_rate_hz,
                console,
            )
        )


async def _bench(
    site: Site,
    keys: SiteKeys,
    endpoint: str,
    url: str,
    duration_s: float,
    concurrency: int,
    n_vehicles: int,
    ws_clients: int,
    ws_rate_hz: float,
    console: Console,
) -> dict[str, Any]:
    rng = np.random.default_rng(11)
    bus = await ZenohBus.open(BusSettings(connect=[endpoint]))
    try:
        now = _now_ms()
        for k, s in enumerate(site.sensors):
            payload = orjson.dumps(
                {
                    "v": 1,
                    "sensor": s.id,
                    "seq": 1,
                    "ts_ms": now - 5000 + k % 1000,
                    "occupied": bool(rng.random() < 0.7),
                    "battery_v": 3.0,
                }
            )
            await bus.publish(keys.occupancy_report(s.id), payload)
        names = [f"car-{i}" for i in range(n_vehicles)]
        at = rng.choice(len(site.sensors), n_vehicles, replace=False)
        pos = {
            v: (site.sensors[i].x_m, site.sensors[i].y_m) for v, i in zip(names, at, strict=True)
        }

        async def move(stop: asyncio.Event) -> None:  # one estimate per vehicle a second
            while not stop.is_set():
                t = _now_ms()
                for v in names:
                    x, y = pos[v]
                    await bus.publish(keys.track_frame(0), _frame(seed_estimate(site, v, t, x, y)))
                    await asyncio.sleep(1.0 / n_vehicles)

        stop = asyncio.Event()
        mover = asyncio.create_task(move(stop))
        async with httpx.AsyncClient(base_url=url) as http:
            r = await http.post(
                "/api/v1/auth/token", data={"username": "operator", "password": "parkwise"}
            )
            r.raise_for_status()
            token = r.json()["access_token"]
            auth = {"Authorization": f"Bearer {token}"}
            deadline = time.monotonic() + 60
            while True:  # every vehicle live in the API, every spot known to parking
                seen = await http.get("/api/v1/vehicles", headers=auth)
                (counts,) = (await http.get("/api/v1/sites", headers=auth)).json()
                if len(seen.json()) >= n_vehicles and counts["unknown"] == 0:
                    break
                if time.monotonic() > deadline:
                    raise RuntimeError("the seeded vehicles and spots did not all arrive")
                await asyncio.sleep(0.3)
        console.print(f"[bold]HTTP[/]: {concurrency} clients for {duration_s:.0f} s ...")
        http_out = await _load(
            [
                "http",
                "--url",
                url,
                "--token",
                token,
                "--duration",
                str(duration_s),
                "--concurrency",
                str(concurrency),
                "--vehicles",
                ",".join(names),
            ]
        )
        stop.set()
        await mover
        console.print(f"[bold]WebSocket[/]: {ws_clients} clients ...")
        ws_out, published = await _fan_out(
            bus, site, keys, url, token, ws_clients, ws_rate_hz, duration_s
        )
    finally:
        await bus.close()
    pos_ms = http_out["latency_ms"]["position"]
    gui_ms = http_out["latency_ms"]["guidance"]
    delays = ws_out["delays_ms"]
    expected = published * ws_clients
    result = {
        "bench": "api",
        "http_clients": concurrency,
        "requests_per_s": round((len(pos_ms) + len(gui_ms)) / http_out["elapsed_s"], 1),
        "position_p50_ms": round(_pct(pos_ms, 50), 2),
        "position_p99_ms": round(_pct(pos_ms, 99), 2),
        "guidance_p50_ms": round(_pct(gui_ms, 50), 2),
        "guidance_p99_ms": round(_pct(gui_ms, 99), 2),
        "status": http_out["status"],
        "ws_clients": ws_clients,
        "ws_frames_published": published,
        "ws_delivered": len(delays),
        "ws_missing": expected - len(delays),
        "ws_dropped": ws_out["dropped"],
        "ws_delivery_p50_ms": round(_pct(delays, 50), 2),
        "ws_delivery_p99_ms": round(_pct(delays, 99), 2),
    }
    table = Table(title="parkwise bench api")
    for col in ("measure", "count", "p50 ms", "p99 ms"):
        table.add_column(col, justify="right" if col != "measure" else "left")
    table.add_row(
        "GET vehicle position",
        str(len(pos_ms)),
        f"{result['position_p50_ms']:.2f}",
        f"{result['position_p99_ms']:.2f}",
    )
    table.add_row(
        "POST guidance",
        str(len(gui_ms)),
        f"{result['guidance_p50_ms']:.2f}",
        f"{result['guidance_p99_ms']:.2f}",
    )
    table.add_row(
        f"WebSocket delivery x {ws_clients}",
        f"{len(delays)}/{expected}",
        f"{result['ws_delivery_p50_ms']:.2f}",
        f"{result['ws_delivery_p99_ms']:.2f}",
    )
    console.print(table)
    console.print(f"HTTP statuses: {http_out['status']}; requests/s {result['requests_per_s']}")
    return result


async def _load(args: list[str]) -> dict[str, Any]:
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "bench.api_load",
        *args,
        stdout=asyncio.subprocess.PIPE,
        env={**os.environ},
    )
    out, _ = await proc.communicate()
    if proc.returncode != 0:
        raise RuntimeError(f"load process failed with status {proc.returncode}")
    result: dict[str, Any] = orjson.loads(out.splitlines()[-1])
    return result


async def _fan_out(
    bus: Any,
    site: Site,
    keys: SiteKeys,
    url: str,
    token: str,
    clients: int,
    rate_hz: float,
    duration_s: float,
) -> tuple[dict[str, Any], int]:
    probe = "probe-0"
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "bench.api_load",
        "ws",
        "--url",
        url,
        "--token",
        token,
        "--clients",
        str(clients),
        "--duration",
        str(duration_s + 1.0),
        "--probe",
        probe,
        stdout=asyncio.subprocess.PIPE,
    )
    assert proc.stdout is not None
    first = await asyncio.wait_for(proc.stdout.readline(), 180)
    if not first or "ready" not in orjson.loads(first):
        raise RuntimeError("the WebSocket clients did not connect")
    x, y = site.sensors[0].x_m, site.sensors[0].y_m
    published = 0
    t_end = time.monotonic() + duration_s
    period = 1.0 / rate_hz
    next_at = time.monotonic()
    while time.monotonic() < t_end:
        await bus.publish(keys.track_frame(0), _frame(seed_estimate(site, probe, _now_ms(), x, y)))
        published += 1
        next_at += period
        await asyncio.sleep(max(0.0, next_at - time.monotonic()))
    out, _ = await proc.communicate()
    if proc.returncode != 0:
        raise RuntimeError(f"WebSocket load process failed with status {proc.returncode}")
    result: dict[str, Any] = orjson.loads(out.splitlines()[-1])
    return result, published
