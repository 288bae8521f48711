"""``parkwise bench localization``: microseconds per report of each locator, by batch size.

The site is a generated city grid (``generate_grid_for_spots(spots, seed=7)``, 2,000 spots
as in ``bench e2e``); the reports are the simulator's (``random_scenario`` and
``simulate_payloads``: vehicles driving the grid's roads, each report the strongest 32
readings of the sensors around the vehicle), decoded to ``RssiReport`` before the clock
starts. One timed call is what a tracking shard does with a tick's batch of ``b`` reports:
the pipeline's ``readings`` (reports to sparse ``Readings``) and the locator's ``locate``.
The pool of reports is cut into consecutive batches of ``b``; a repeat times batches until
``budget_s`` has passed (at least one), and the figure is the best repeat's time divided by
the reports it positioned. Every locator is warmed up on one batch first.

Locators: the tracker's default (``TrackerConfig()``: ML, then ML on the nearest roads)
and the other positionings and road modes of ``TrackerConfig``. The row ``readings`` is the
conversion alone.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from rich.console import Console
from rich.table import Table

from field.grid import generate_grid_for_spots
from services.console import phase
from services.tracking.config import TrackerConfig, build_locator
from services.tracking.localization.base import ChannelParams
from services.tracking.pipeline import TrackPipeline
from services.tracking.tracker import build_pipeline
from shared.contracts import RssiReport
from shared.roads import RoadNetwork
from shared.site import Site, parse_site

__all__ = ["LOCATORS", "reports_on_grid", "run"]

BATCHES = (1, 10, 50, 200)

# (row name, configuration): the default first
LOCATORS: tuple[tuple[str, TrackerConfig], ...] = (
    ("default ml+road-ml", TrackerConfig()),
    ("ml+project", TrackerConfig(road="project")),
    ("ml", TrackerConfig(road="none", motion="imm")),
    ("wapm+project", TrackerConfig(positioning="wapm", road="project")),
    ("wapm", TrackerConfig(positioning="wapm", road="none", motion="imm")),
    (
        "wapm-study k4",
        TrackerConfig(positioning="wapm-study", road="none", motion="imm", strongest_k=4),
    ),
    ("multilat", TrackerConfig(positioning="multilat", road="none", motion="imm")),
)


def reports_on_grid(site: Site, vehicles: int, duration_s: float, seed: int) -> list[RssiReport]:
    """The simulator's reports of ``vehicles`` driving ``site`` for ``duration_s``, those
    with at least one reading, in time order."""
    from field.simulator.scenario import random_scenario, simulate_payloads

    scen = random_scenario(site, vehicles, duration_s, seed, stagger_s=1.0)
    out = []
    for _, kind, payload in simulate_payloads(scen):
        if kind == "rssi" and payload["readings"]:
            out.append(RssiReport.model_validate(payload))
    return out


def _time_per_report(
    call: Callable[[Sequence[RssiReport]], object],
    pool: Sequence[RssiReport],
    batch: int,
    repeats: int,
    budget_s: float,
) -> float:
    """Best microseconds per report of ``call`` on consecutive batches of ``batch``."""
    chunks = [pool[lo : lo + batch] for lo in range(0, len(pool) - batch + 1, batch)]
    if not chunks:
        raise ValueError(f"a pool of {len(pool)} reports has no batch of {batch}")
    call(chunks[0])  # warm-up
    best = float("inf")
    for _ in range(repeats):
        done = 0
        t0 = time.perf_counter()
        elapsed = 0.0
        for c in chunks:
            call(c)
            done += len(c)
            elapsed = time.perf_counter() - t0
            if elapsed >= budget_s:
                break
        best = min(best, elapsed / done)
    return best * 1e6


def _locate_call(
    pipeline: TrackPipeline, site: Site, network: RoadNetwork, config: TrackerConfig | None
) -> Callable[[Sequence[RssiReport]], object]:
    """Readings and fixes of a batch (readings only when ``config`` is None)."""
    if config is None:
        return pipeline.readings
    locator = build_locator(config, site.sensor_xy, network)
    channel = pipeline.channel

    def call(batch: Sequence[RssiReport]) -> object:
        return locator.locate(pipeline.readings(batch), channel)

    return call


def run(
    spots: int = 2000,
    vehicles: int = 100,
    duration_s: float = 12.0,
    batches: Sequence[int] = BATCHES,
    *,
    repeats: int = 5,
    budget_s: float = 0.05,
    only_default: bool = False,
    seed: int = 0,
    console: Console | None = None,
) -> dict[str, Any]:
    """Microseconds per report of each locator at each batch size; ``us_per_report_batch<b>``
    of the default locator, and every row under ``locators``."""
    site = parse_site(generate_grid_for_spots(spots, seed=7))
    network = RoadNetwork.from_site(site)
    config = TrackerConfig()
    p0 = np.array(site.sensor_p0_dbm, dtype=float)
    pipeline = build_pipeline(site, network, config, ChannelParams.of(site.channel, p0))
    pool = reports_on_grid(site, vehicles, duration_s, seed)
    if len(pool) < max(batches):
        raise ValueError(f"{len(pool)} reports: fewer than a batch of {max(batches)}")
    per_report = np.array([len(r.readings) for r in pool])
    rows: list[tuple[str, TrackerConfig | None]] = [("readings", None)]
    rows += list(LOCATORS[:1] if only_default else LOCATORS)
    table: dict[str, dict[int, float]] = {}
    with phase("locators by batch size", total=len(rows) * len(batches)) as advance:
        for name, cfg in rows:
            call = _locate_call(pipeline, site, network, cfg)
            table[name] = {}
            for b in batches:
                table[name][b] = _time_per_report(call, pool, b, repeats, budget_s)
                advance()
    default = LOCATORS[0][0]
    out: dict[str, Any] = {
        "bench": "localization",
        "spots": spots,
        "reports": len(pool),
        "readings_per_report": round(float(per_report.mean()), 2),
    }
    for b in batches:
        out[f"us_per_report_batch{b}"] = round(table[default][b], 2)
    for b in batches:
        out[f"readings_us_per_report_batch{b}"] = round(table["readings"][b], 2)
    out["locators"] = {
        name: {f"batch{b}": round(v, 2) for b, v in by_b.items()} for name, by_b in table.items()
    }
    if console is not None:
        t = Table(
            title=(
                f"Localization, microseconds per report (readings + locate), {spots}-spot grid,"
                f" {per_report.mean():.1f} readings per report"
            )
        )
        t.add_column("locator")
        for b in batches:
            t.add_column(f"batch {b}", justify="right")
        for name, by_b in table.items():
            t.add_row(name, *(f"{by_b[b]:.1f}" for b in batches))
        console.print(t)
    return out
