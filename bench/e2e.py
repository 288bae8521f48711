"""``parkwise bench e2e``: the whole platform, thousands of vehicles at 1 Hz, report to screen.

Router, gateway, two tracking shards, parking and the API each run as their own process on
a generated city grid (2,000 spots). The bench process is the field: ``vehicles``
simulated vehicles (the simulator's trajectories and radio channel, computed before the
clock starts), each reporting once a second, spread evenly over the second, every report
stamped with the wall clock when its unit sends it; their reports go through ``stations``
roadside base stations (``field.frames.Relays``), each publishing what it collected in
``frame_ms`` as one station frame (``stations=0``: every report alone, from its vehicle's
own unit); and spot sensors changing state (a mean dwell of five minutes a spot). A
second process is an operator's WebSocket client on every vehicle's estimates: the latency
of a report is the time from its unit's send (a frame's wait included) to its position
arriving there.

Lost: reports published that never arrived as a position, less those the tracker accounted
for without an estimate (no position fix from the readings, a fix with no road under it for
a new track, a report older than its track);
the figures of each stage (gateway accepted, tracking measurements and estimates, frames
delivered) are printed so that a loss can be placed.
"""

from __future__ import annotations

import asyncio
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import orjson
from rich.console import Console
from rich.table import Table

from bench import cpu
from bench.api import _pct, bench_platform
from field.frames import Relays, StationFrames
from services.console import phase
from services.launcher import ServiceSpec
from services.runtime.bus import BusError, BusSettings
from services.runtime.bus.zenoh_bus import ZenohBus
from services.runtime.clock import wall_ms
from shared.keys import SiteKeys
from shared.site import Site, load_site

__all__ = ["run"]


def _schedule(
    site: Site, vehicles: int, duration_s: float, seed: int
) -> list[list[dict[str, Any]]]:
    """Per second of the run, every vehicle's RSSI report (payload objects, ts set at send)."""
    from field.simulator.scenario import random_scenario, simulate_payloads

    scen = random_scenario(site, vehicles, duration_s + 2.0, seed, stagger_s=1.0)
    per_s: list[list[dict[str, Any]]] = [[] for _ in range(int(duration_s) + 3)]
    for t_ms, kind, payload in simulate_payloads(scen):
        if kind == "rssi":
            per_s[min(int(t_ms // 1000), len(per_s) - 1)].append(payload)
    return [s for s in per_s if s][: int(duration_s)]


def run(
    vehicles: int = 5000,
    duration_s: float = 60.0,
    spots: int = 2000,
    shards: int = 2,
    seed: int = 0,
    console: Console | None = None,
    self_calibrate: bool = True,
    stages: bool = False,
    stations: int = 20,
    frame_ms: float = 20.0,
) -> dict[str, Any]:
    from field.grid import generate_grid_for_spots, write_site

    console = console or Console(stderr=True)
    tmp = Path(tempfile.mkdtemp(prefix="parkwise-bench-e2e-"))
    site_path = write_site(generate_grid_for_spots(spots, seed=7), tmp / "grid.geojson")
    site = load_site(site_path)
    console.print(f"simulating {vehicles} vehicles for {duration_s:.0f} s ...")
    t0 = time.perf_counter()
    schedule = _schedule(site, vehicles, duration_s, seed)
    console.print(f"  {sum(map(len, schedule))} reports in {time.perf_counter() - t0:.1f} s")
    field_side = [
        ServiceSpec("gateway", ("gateway", str(site_path), "--shards", str(shards))),
        *(
            ServiceSpec(
                f"tracking-{k}",
                (
                    "tracking",
                    str(site_path),
                    "--shard",
                    str(k),
                    "--shards",
                    str(shards),
                    "--self-calibrate" if self_calibrate else "--no-self-calibrate",
                ),
            )
            for k in range(shards)
        ),
    ]
    with bench_platform(tmp, site_path, field_side) as (endpoint, url):
        result = asyncio.run(
            _bench(site, endpoint, url, schedule, console, stages, stations, frame_ms)
        )
    return {
        **result,
        "vehicles": vehicles,
        "duration_s": len(schedule),
        "self_calibrate": self_calibrate,
        "shards": shards,
        "stations": stations,
        "frame_ms": frame_ms,
    }


async def _bench(
    site: Site,
    endpoint: str,
    url: str,
    schedule: list[list[dict[str, Any]]],
    console: Console,
    stages: bool,
    stations: int,
    frame_ms: float,
) -> dict[str, Any]:
    keys = SiteKeys(site.id)
    async with httpx.AsyncClient(base_url=url) as http:
        r = await http.post(
            "/api/v1/auth/token", data={"username": "operator", "password": "parkwise"}
        )
        r.raise_for_status()
        token = r.json()["access_token"]
    duration = len(schedule)
    sink = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "bench.api_load",
        "sink",
        "--url",
        url,
        "--token",
        token,
        "--duration",
        str(duration + 300),
        stdout=asyncio.subprocess.PIPE,
        stdin=asyncio.subprocess.PIPE,
        env={**os.environ},
    )
    assert sink.stdout is not None
    await asyncio.wait_for(sink.stdout.readline(), 60)
    bus = await ZenohBus.open(BusSettings(connect=[endpoint]))
    rng = np.random.default_rng(5)
    sensors = [s.id for s in site.sensors]
    occupied = {s: bool(rng.random() < 0.6) for s in sensors}
    seq = dict.fromkeys(sensors, 0)
    sent_rssi = sent_occ = 0
    late_s = 0.0
    stage_ms: dict[str, list[float]] = {"gateway out": [], "tracking out": []}
    watchers: list[asyncio.Task[None]] = []
    if stages:  # the delay to each stage's output too (costs this process some CPU)
        outputs = (
            ("gateway out", keys.measurements(), "reports"),
            ("tracking out", keys.track_frames(), "estimates"),
        )
        for name, expr, field in outputs:
            sub = bus.subscribe(expr, queue_size=1_000_000)

            async def watch(sub: Any = sub, name: str = name, field: str = field) -> None:
                async for sample in sub:
                    now = time.time_ns() / 1e6
                    for item in orjson.loads(sample.payload)[field]:  # a frame's items
                        stage_ms[name].append(now - item["ts_ms"])

            watchers.append(asyncio.create_task(watch()))
    try:
        assert await bus.wait_for_subscribers(keys.rssi_report("probe"), timeout_s=20)

        async def spot(sensor: str) -> None:
            nonlocal sent_occ
            seq[sensor] += 1
            msg = {
                "v": 1,
                "sensor": sensor,
                "seq": seq[sensor],
                "ts_ms": wall_ms(),
                "occupied": occupied[sensor],
                "battery_v": 3.0,
            }
            await bus.publish(keys.occupancy_report(sensor), orjson.dumps(msg))
            sent_occ += 1

        for s in sensors:
            await spot(s)
        await asyncio.sleep(2.0)
        console.print(f"feeding {len(schedule[0])} reports a second for {duration} s ...")
        frames = StationFrames(bus, keys, frame_ms if stations else 0.0)
        relay = Relays(stations).relay if stations else None
        cpu_before = cpu.snapshot()
        start = time.monotonic()
        changes_per_s = len(sensors) / 300.0
        with phase("feeding the platform, seconds", total=len(schedule)) as advance:
            for k, second in enumerate(schedule):
                n = len(second)
                for i, payload in enumerate(second):
                    at = start + k + i / n
                    delay = at - time.monotonic()
                    if delay > 0.001:  # (sub-millisecond waits: sent at once)
                        await frames.sleep_until(at)
                    elif delay < 0:
                        late_s = max(late_s, -delay)
                    payload["ts_ms"] = wall_ms()
                    if relay is not None:
                        payload = relay(payload)
                    await frames.add(payload["station"], orjson.dumps(payload))
                    sent_rssi += 1
                advance()
                for _ in range(rng.poisson(changes_per_s)):
                    sensor = sensors[int(rng.integers(len(sensors)))]
                    occupied[sensor] = not occupied[sensor]
                    await spot(sensor)
        await frames.flush()
        feed_s = time.monotonic() - start
        cpu_feed = cpu.diff(cpu_before, cpu.snapshot())
        # the tail: until every stage has caught up (or two minutes); a saturated platform
        # drains its queues late, and that lateness is in the latencies
        drained_at = time.monotonic() + 120.0
        gw: dict[str, Any] = {"accepted_rssi": 0, "refused": 0}
        tracking: list[dict[str, Any]] = []
        while time.monotonic() < drained_at:
            await asyncio.sleep(2.0)
            try:
                reply = await bus.query(keys.state("rejects"), timeout_s=10)
                gw = orjson.loads(reply[0].payload)[0]
                replies = await bus.query(keys.state("tracking") + "/**", timeout_s=10)
            except BusError:
                continue
            tracking = [orjson.loads(r.payload)[0] for r in replies if r.ok]
            handled = sum(int(x.get("measurements", 0)) for x in tracking)
            if gw["accepted_rssi"] + gw["refused"] >= sent_rssi and handled >= gw["accepted_rssi"]:
                await asyncio.sleep(2.0)  # the last estimates on their way to the client
                break
        drain_s = time.monotonic() - start - feed_s
    finally:
        for w in watchers:
            w.cancel()
        await bus.close()
    out, _ = await sink.communicate(b"")
    got = orjson.loads(out.splitlines()[-1])
    delays = got["delays_ms"]
    t = {
        k: sum(int(x.get(k, 0)) for x in tracking)
        for k in (
            "measurements", "estimates", "no_fix", "no_road_fix", "out_of_order", "reports",
            "dropped_queue_full", "refits_submitted", "refits_done", "refit_workers_started",
        )
    }  # fmt: skip
    unaccounted = sent_rssi - got["delivered"] - t["no_fix"] - t["no_road_fix"] - t["out_of_order"]
    result = {
        "bench": "e2e",
        "vehicles": 0,
        "reports": sent_rssi,
        "occupancy_reports": sent_occ,
        "station_frames": frames.frames,
        "reports_alone": frames.singles,
        "feed_s": round(feed_s, 2),
        "drain_s": round(drain_s, 2),
        "feeder_max_late_ms": round(late_s * 1000, 1),
        "gateway_accepted": gw["accepted_rssi"],
        "gateway_refused": gw["refused"],
        "tracking_measurements": t["measurements"],
        "tracking_estimates": t["estimates"],
        "no_fix": t["no_fix"],
        "no_road_fix": t["no_road_fix"],
        "out_of_order": t["out_of_order"],
        "tracking_dropped_queue_full": t["dropped_queue_full"],
        "refits_submitted": t["refits_submitted"],
        "refits_done": t["refits_done"],
        "refit_workers_started": t["refit_workers_started"],
        "delivered": got["delivered"],
        "ws_dropped": got["dropped"],
        "p50_ms": round(_pct(delays, 50), 1),
        "p99_ms": round(_pct(delays, 99), 1),
        "max_ms": round(max(delays), 1) if delays else None,
        "lost": max(unaccounted, 0),
    }
    table = Table(title="parkwise bench e2e")
    table.add_column("stage")
    table.add_column("messages", justify="right")
    table.add_row("reports published", str(sent_rssi))
    table.add_row("gateway accepted", str(gw["accepted_rssi"]))
    table.add_row("tracking measurements", str(t["measurements"]))
    table.add_row("  dropped at tracking, its queue full", str(t["dropped_queue_full"]))
    table.add_row("tracking estimates", str(t["estimates"]))
    table.add_row(
        "  no fix / no road under it / out of order",
        f"{t['no_fix']} / {t['no_road_fix']} / {t['out_of_order']}",
    )
    table.add_row("positions on the WebSocket", str(got["delivered"]))
    table.add_row("lost", str(result["lost"]))
    table.add_row(
        "refits submitted / done / workers started",
        f"{t['refits_submitted']} / {t['refits_done']} / {t['refit_workers_started']}",
    )
    console.print(table)
    for name, values in stage_ms.items():
        if values:
            result[f"{name.replace(' ', '_')}_p50_ms"] = round(_pct(values, 50), 1)
            result[f"{name.replace(' ', '_')}_p99_ms"] = round(_pct(values, 99), 1)
            console.print(
                f"report -> {name}: p50 {_pct(values, 50):.1f} ms, p99 {_pct(values, 99):.1f} ms"
            )
    console.print(
        f"report -> WebSocket latency: p50 {result['p50_ms']} ms, p99 {result['p99_ms']} ms, "
        f"max {result['max_ms']} ms; feeder at most {result['feeder_max_late_ms']} ms late"
    )
    result.update(_cpu_table(cpu_feed, sent_rssi, feed_s, console))
    return result


def _cpu_table(
    spent: dict[str, float], reports: int, feed_s: float, console: Console
) -> dict[str, Any]:
    """CPU per report of each process while the field was sending, and what it adds up to:
    the cores the whole path takes at this rate, and would take at one report per vehicle
    per second for 5,000 vehicles."""
    table = Table(title="CPU while feeding (this process is the field and the watcher)")
    table.add_column("process")
    table.add_column("CPU s", justify="right")
    table.add_column("us per report", justify="right")
    table.add_column("cores", justify="right")
    per_report = {k: 1e6 * v / max(reports, 1) for k, v in spent.items()}
    for name in sorted(spent, key=lambda k: -spent[k]):
        table.add_row(
            name, f"{spent[name]:.2f}", f"{per_report[name]:.0f}", f"{spent[name] / feed_s:.2f}"
        )
    total = sum(spent.values())
    platform = sum(v for k, v in spent.items() if k not in ("bench", "api_load sink"))
    table.add_row(
        "all", f"{total:.2f}", f"{1e6 * total / max(reports, 1):.0f}", f"{total / feed_s:.2f}"
    )
    console.print(table)
    platform_us = 1e6 * platform / max(reports, 1)
    console.print(
        f"the platform's processes: {platform_us:.0f} us of CPU per report, so "
        f"{platform_us * 5000 / 1e6:.1f} cores for 5,000 reports a second "
        f"({os.cpu_count()} on this machine)"
    )
    return {
        "cpu_us_per_report": {k: round(v) for k, v in per_report.items()},
        "cores_used": round(total / feed_s, 2),
        "platform_cpu_us_per_report": round(platform_us),
        "platform_cores_at_5000_per_s": round(platform_us * 5000 / 1e6, 2),
        "cores_here": os.cpu_count(),
    }
