"""``parkwise bench refit``: how long a tracking step waits for a self-calibration refit.

A city grid (2,000 spots), ``vehicles`` simulated vehicles reporting once a second, and a
tracker configured with a wrong channel (P0 3 dB high, gamma 0.3 low) that self-calibrates.
The reports go in as a live shard gets them, one tick (``tick_ms`` of report time) a step,
back to back (no pacing: the worst case for a refit that shares the CPU). For each refit
mode (``inline``: in the step; ``thread``; ``process``: a worker process) it prints the
median and worst step (wall clock, and the most CPU time of a step on the loop's thread,
which the machine's other load does not inflate), the worst step while a refit was under
way, the refits and their own time, and whether the channel came right.
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.table import Table

from services.tracking.calibration.worker import REFIT_MODES, RefitMode, make_refitter
from services.tracking.localization.road_constraint import warm_up
from services.tracking.tracker import Tracker, TrackerConfig
from shared.contracts import RssiReport
from shared.site import Site, load_site

__all__ = ["RefitRun", "city_site", "city_ticks", "run", "run_mode"]

TRUE_GAMMA = 2.7


def city_site(spots: int = 2000, seed: int = 7, where: Path | None = None) -> Site:
    """The generated city grid of ``bench e2e``."""
    from field.grid import generate_grid_for_spots, write_site

    folder = where or Path(tempfile.mkdtemp(prefix="parkwise-bench-refit-"))
    return load_site(write_site(generate_grid_for_spots(spots, seed=seed), folder / "grid.geojson"))


def city_ticks(
    site: Site, vehicles: int, duration_s: float, tick_ms: int = 20, seed: int = 3
) -> list[list[RssiReport]]:
    """The simulated reports (true channel), one batch per tick of report time."""
    from field.simulator.scenario import random_scenario, simulate

    scen = random_scenario(site, vehicles, duration_s, seed, stagger_s=1.0)
    ticks: list[list[RssiReport]] = []
    edge: int | None = None
    for _, kind, model in simulate(scen):
        if kind != "rssi":
            continue
        assert isinstance(model, RssiReport)
        if edge is None or model.ts_ms >= edge:
            edge = (model.ts_ms // tick_ms + 1) * tick_ms
            ticks.append([])
        ticks[-1].append(model)
    return ticks


def wrong_channel(site: Site) -> Site:
    """The site with its channel configured 3 dB / 0.3 off."""
    ch = site.channel
    return site.with_channel(ch.model_copy(update={"p0_dbm": ch.p0_dbm + 3.0, "gamma": 2.4}))


@dataclass(frozen=True)
class RefitRun:
    """One mode's figures (times in ms)."""

    mode: RefitMode
    steps: int
    median_step_ms: float
    worst_step_ms: float
    worst_step_pending_ms: float  # the worst step while a refit was under way (off the loop)
    worst_step_cpu_ms: float  # the most CPU time a step took on the loop's thread
    steps_pending: int
    refits: int
    applied: int
    failed: int
    longest_refit_ms: float  # a refit's own time
    gamma: float

    @property
    def corrected(self) -> bool:
        """Whether a fitted channel took over and put gamma right (within 0.15)."""
        return self.applied > 0 and abs(self.gamma - TRUE_GAMMA) < 0.15

    def row(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__} | {
            "corrected": self.corrected
        }


def run_mode(
    site: Site, ticks: Sequence[Sequence[RssiReport]], mode: RefitMode, *, paced: bool = True
) -> RefitRun:
    """Track ``ticks`` with refits ``mode`` and time every step (the kernels loaded first,
    as the tracking service does before serving). ``paced``: off the loop, each tick is
    stepped no earlier than its time in the scenario, as a live shard steps them, so the
    refit worker has the scenario's time for its refits however fast the steps are."""
    warm_up()
    refitter = make_refitter(mode)
    tracker = Tracker(wrong_channel(site), TrackerConfig(), refitter=refitter)
    sched = tracker.calibration
    assert sched is not None
    steps: list[float] = []
    cpu: list[float] = []
    pending: list[float] = []
    longest = 0.0
    refits = 0
    start_ms = ticks[0][-1].ts_ms if ticks and ticks[0] else 0
    began = time.perf_counter()
    try:
        for batch in ticks:
            if paced and refitter is not None:
                wait = (batch[-1].ts_ms - start_ms) / 1000.0 - (time.perf_counter() - began)
                if wait > 0:
                    time.sleep(wait)
            under_way = sched.pending is not None
            t0, c0 = time.perf_counter(), time.thread_time()
            tracker.step(batch, batch[-1].ts_ms)
            dt = time.perf_counter() - t0
            steps.append(dt)
            cpu.append(time.thread_time() - c0)
            if under_way:
                pending.append(dt)
            if tracker.counters["calibration_refits"] > refits:
                refits = tracker.counters["calibration_refits"]
                assert tracker.last_refit is not None
                longest = max(longest, tracker.last_refit.took_s)
        # a refit still under way at the end: wait for it (not timed), so it counts
        while sched.pending is not None:
            time.sleep(0.05)
            if sched.pending.done():
                tracker.step(ticks[-1], ticks[-1][-1].ts_ms)
                if tracker.last_refit is not None:
                    longest = max(longest, tracker.last_refit.took_s)
    finally:
        if refitter is not None:
            refitter.close()
    c = tracker.counters
    return RefitRun(
        mode=mode,
        steps=len(steps),
        median_step_ms=1000.0 * float(np.median(steps)),
        worst_step_ms=1000.0 * max(steps),
        worst_step_pending_ms=1000.0 * max(pending, default=0.0),
        worst_step_cpu_ms=1000.0 * max(cpu),
        steps_pending=len(pending),
        refits=c["calibration_refits"],
        applied=c["calibrations_applied"],
        failed=c["calibration_refits_failed"],
        longest_refit_ms=1000.0 * longest,
        gamma=tracker.channel.gamma,
    )


def run(
    vehicles: int = 500,
    duration_s: float = 60.0,
    tick_ms: int = 20,
    modes: Sequence[RefitMode] = REFIT_MODES,
    console: Console | None = None,
) -> dict[str, Any]:
    """Every mode on the same reports; the figures as one dict (``bench refit``)."""
    console = console or Console(stderr=True)
    site = city_site()
    console.print(f"simulating {vehicles} vehicles for {duration_s:.0f} s on {site.id} ...")
    ticks = city_ticks(site, vehicles, duration_s, tick_ms)
    console.print(f"  {sum(map(len, ticks))} reports in {len(ticks)} ticks of {tick_ms} ms")
    runs = [run_mode(site, ticks, m) for m in modes]
    table = Table(title=f"tracking steps and refits, {len(site.sensors)} sensors")
    for col in (
        "refits",
        "median step ms",
        "worst step ms",
        "most CPU in a step ms",
        "worst, refit under way ms",
        "refits (taken over)",
        "longest refit ms",
        "gamma",
    ):
        table.add_column(col, justify="right")
    for r in runs:
        table.add_row(
            r.mode,
            f"{r.median_step_ms:.1f}",
            f"{r.worst_step_ms:.1f}",
            f"{r.worst_step_cpu_ms:.1f}",
            f"{r.worst_step_pending_ms:.1f}" if r.mode != "inline" else "-",
            f"{r.refits} ({r.applied})",
            f"{r.longest_refit_ms:.0f}",
            f"{r.gamma:.3f}",
        )
    console.print(table)
    out: dict[str, Any] = {
        "bench": "refit",
        "site": site.id,
        "sensors": len(site.sensors),
        "vehicles": vehicles,
        "reports": sum(map(len, ticks)),
        "tick_ms": tick_ms,
    }
    for r in runs:
        out[f"worst_step_ms_{r.mode}"] = round(r.worst_step_ms, 1)
        out[f"median_step_ms_{r.mode}"] = round(r.median_step_ms, 1)
        out[f"worst_step_cpu_ms_{r.mode}"] = round(r.worst_step_cpu_ms, 1)
        if r.mode != "inline":
            out[f"worst_step_pending_ms_{r.mode}"] = round(r.worst_step_pending_ms, 1)
        out[f"longest_refit_ms_{r.mode}"] = round(r.longest_refit_ms, 0)
        out[f"corrected_{r.mode}"] = r.corrected
    return out
