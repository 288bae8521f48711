"""Guidance query latency on a generated city (``parkwise bench guidance``).

The city is ``generate_grid_for_spots(spots, seed)`` (50,000 spots: a 30 x 30 block grid,
1,740 two-way streets, 3,480 arcs). Every spot gets one occupancy report through the
``OccupancyBook`` (``occupied`` of them occupied, at random); the change events feed the
zone counter and the guidance engine, as in the service.

Each query is a vehicle of a pool of ``vehicles`` somewhere on the streets: a road drawn
in proportion to its length, a uniform position along it, 2 m of position noise across
and along, its heading along the road (either way) with 10 degrees of noise, and one
query in ten without a heading (a stopped vehicle). Simulated time advances
``interval_ms`` per query, so holds (5 min by default) build up and expire as they would;
before each query one occupied spot frees and one free spot fills (a report each, through
book, counter and engine: timed as the update latency). One query is one
``GuidanceEngine.guide`` call: road matching, the best spot, the route, the hold; it is
timed with ``time.perf_counter`` after the build (timed apart) and a short warm-up.
"""

from __future__ import annotations

import math
import resource
import time
from typing import Any

import numpy as np
from rich.console import Console
from rich.table import Table

from field.grid import generate_grid_for_spots
from services.console import phase
from services.parking.guidance import GuidanceConfig, GuidanceEngine, RoadGraph
from services.parking.occupancy import OccupancyBook
from services.parking.zones import ZoneCounter
from shared.contracts import OccupancyReport
from shared.site import parse_site

__all__ = ["TARGET_P99_MS", "run"]

TARGET_P99_MS = 2.0
T0_MS = 1_765_533_600_000


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q))


def run(
    spots: int = 50_000,
    queries: int = 20_000,
    seed: int = 2026,
    console: Console | None = None,
    *,
    occupied: float = 0.85,
    vehicles: int = 2_000,
    interval_ms: int = 50,
    warmup: int = 200,
    config: GuidanceConfig | None = None,
) -> dict[str, Any]:
    """Build the guidance engine for a generated city and time ``queries`` guidance queries."""
    console = console or Console()
    rng = np.random.default_rng(seed)
    cfg = config or GuidanceConfig()

    t = time.perf_counter()
    site = parse_site(generate_grid_for_spots(spots, seed))
    site_s = time.perf_counter() - t

    t = time.perf_counter()
    graph = RoadGraph.from_site(site, cfg)
    graph_s = time.perf_counter() - t
    t = time.perf_counter()
    engine = GuidanceEngine.from_site(site, cfg, graph=graph)
    engine_s = time.perf_counter() - t

    # initial occupancy through the book, as the service would see it
    t = time.perf_counter()
    book = OccupancyBook.from_site(site)
    counter = ZoneCounter.from_site(site)
    n = len(site.sensors)
    is_occ = rng.random(n) < occupied
    seq = [0] * n
    now = T0_MS
    for i, s in enumerate(site.sensors):
        rep = OccupancyReport(sensor=s.id, seq=0, ts_ms=now, occupied=bool(is_occ[i]))
        for c in book.apply(rep, now).changes:
            counter.apply(c)
            engine.apply(c)
    load_s = time.perf_counter() - t
    free_idx = [int(i) for i in np.flatnonzero(~is_occ)]
    occ_idx = [int(i) for i in np.flatnonzero(is_occ)]

    # random vehicles on the streets
    lengths = np.array([r.length_m for r in site.roads])
    total = warmup + queries
    road = rng.choice(len(site.roads), size=total, p=lengths / lengths.sum())
    frac = rng.random(total)
    back = rng.random(total) < 0.5
    noise = rng.normal(0.0, 2.0, (total, 2))
    h_noise = rng.normal(0.0, 10.0, total)
    no_heading = rng.random(total) < 0.1
    pos = np.empty((total, 2))
    heading: list[float | None] = []
    for q in range(total):
        r = site.roads[int(road[q])]
        seg = np.diff(r.xy, axis=0)
        cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(seg, axis=1))])
        s = frac[q] * cum[-1]
        j = min(int(np.searchsorted(cum, s, side="right")) - 1, len(seg) - 1)
        u = (s - cum[j]) / (cum[j + 1] - cum[j])
        pos[q] = r.xy[j] + u * seg[j] + noise[q]
        dx, dy = seg[j]
        if back[q] and not r.oneway:
            dx, dy = -dx, -dy
        h = math.degrees(math.atan2(dx, dy)) + h_noise[q]
        heading.append(None if no_heading[q] else h % 360.0)

    lat: list[float] = []
    upd: list[float] = []
    answered = 0
    dist: list[float] = []
    with phase("guidance queries", total=total) as advance:
        for q in range(total):
            advance()
            now += interval_ms
            # churn: one departure and one arrival, through book, counter and engine
            t = time.perf_counter()
            for pool, other, occ in ((occ_idx, free_idx, False), (free_idx, occ_idx, True)):
                if not pool:
                    continue
                k = int(rng.integers(len(pool)))
                i = pool[k]
                pool[k] = pool[-1]
                pool.pop()
                other.append(i)
                seq[i] += 1
                rep = OccupancyReport(
                    sensor=site.sensors[i].id, seq=seq[i], ts_ms=now, occupied=occ
                )
                for c in book.apply(rep, now).changes:
                    counter.apply(c)
                    engine.apply(c)
            upd.append(time.perf_counter() - t)
            vehicle = f"car-{q % vehicles}"
            x, y = float(pos[q, 0]), float(pos[q, 1])
            t = time.perf_counter()
            g = engine.guide(vehicle, x, y, heading[q], now)
            dt = time.perf_counter() - t
            if q < warmup:
                continue
            lat.append(dt)
            if g is not None:
                answered += 1
                dist.append(g.distance_m)
    upd = upd[warmup:]

    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    ms = [v * 1e3 for v in lat]
    result: dict[str, Any] = {
        "bench": "guidance",
        "spots": n,
        "p50_ms": round(_pct(ms, 50), 4),
        "p99_ms": round(_pct(ms, 99), 4),
        "p90_ms": round(_pct(ms, 90), 4),
        "max_ms": round(max(ms), 4),
        "mean_ms": round(float(np.mean(ms)), 4),
        "queries": len(ms),
        "answered": answered,
        "mean_distance_m": round(float(np.mean(dist)), 1) if dist else None,
        "holds_active": len(engine.holds()),
        "available_spots": engine.available_count(),
        "update_p99_us": round(_pct(upd, 99) * 1e6, 1),
        "roads": len(site.roads),
        "arcs": graph.n_arcs,
        "junctions": graph.n_nodes,
        "site_s": round(site_s, 3),
        "build_graph_s": round(graph_s, 3),
        "build_engine_s": round(engine_s, 3),
        "load_occupancy_s": round(load_s, 3),
        "apsp_mb": round(graph.nbytes / 1e6, 1),
        "peak_rss_mb": round(rss_mb, 1),
        "target_p99_ms": TARGET_P99_MS,
        "meets_target": _pct(ms, 99) <= TARGET_P99_MS,
    }

    table = Table(title=f"Guidance query latency, {n} spots, {len(ms)} queries")
    table.add_column("measure")
    table.add_column("value", justify="right")
    for label, key, unit in (
        ("p50", "p50_ms", "ms"),
        ("p90", "p90_ms", "ms"),
        ("p99", "p99_ms", "ms"),
        ("max", "max_ms", "ms"),
        ("mean", "mean_ms", "ms"),
        ("answered", "answered", ""),
        ("mean driving distance", "mean_distance_m", "m"),
        ("holds at the end", "holds_active", ""),
        ("available at the end", "available_spots", ""),
        ("occupancy update p99", "update_p99_us", "us"),
        ("roads / arcs / junctions", None, ""),
        ("site generation + parsing", "site_s", "s"),
        ("road graph build (all pairs)", "build_graph_s", "s"),
        ("engine build (spot attachment)", "build_engine_s", "s"),
        ("initial occupancy load", "load_occupancy_s", "s"),
        ("all-pairs matrices", "apsp_mb", "MB"),
        ("peak RSS", "peak_rss_mb", "MB"),
    ):
        if key is None:
            value = f"{len(site.roads)} / {graph.n_arcs} / {graph.n_nodes}"
        else:
            value = f"{result[key]} {unit}".strip()
        table.add_row(label, value)
    verdict = "[green]meets[/]" if result["meets_target"] else "[red]misses[/]"
    table.caption = f"target p99 <= {TARGET_P99_MS} ms: {verdict}"
    console.print(table)
    return result
