"""A live feed: simulated base stations and spot sensors publishing on the bus in real time.

Vehicles come from ``random_scenario``; their RSSI reports are published by each station
at the pace of the scenario (``speed`` x real time), stamped with the wall clock: what a
station has within ``frame_ms`` goes out as one station frame, a lone report on its own
(``field.frames.StationFrames``; ``frame_ms=0``: every report alone). In the simulator
each vehicle is its own station, reporting once a ``report_period_s``, so a window of
20 ms holds a frame only when the period is that short; with ``relays`` the vehicles'
reports go through that many roadside stations instead (``field.frames.Relays``), each
of which frames many vehicles' reports. Spot sensors publish an occupancy
report at start, then spots change state at random (a mean dwell per spot) with one report
per change, each sensor with its own ``seq``. Ground truth is published too, on
``.../sim/truth/<vehicle>``, for tests and the dashboard. The feed ends after
``duration_s`` (of scenario time).
"""

from __future__ import annotations

import dataclasses
import time
from collections import Counter

import numpy as np
import orjson

from field.frames import Relays, StationFrames
from field.simulator.scenario import random_scenario, simulate_payloads
from services.runtime.bus import Bus
from services.runtime.clock import wall_ms
from shared.keys import SiteKeys
from shared.site import Site

__all__ = ["feed"]


async def feed(
    site: Site,
    bus: Bus,
    *,
    vehicles: int = 5,
    duration_s: float = 3600.0,
    seed: int = 0,
    speed: float = 1.0,
    mean_dwell_s: float = 300.0,
    occupancy: bool = True,
    start_within_s: float = 5.0,
    frame_ms: float = 20.0,
    relays: int = 0,
) -> Counter[str]:
    """Publish until the scenario ends; returns what was sent, by kind."""
    if speed <= 0:
        raise ValueError("speed must be positive")
    keys = SiteKeys(site.id)
    start_ms = wall_ms()
    scen = dataclasses.replace(
        random_scenario(site, vehicles, duration_s, seed, stagger_s=start_within_s),
        start_ms=start_ms,
    )
    rng = np.random.default_rng([seed, 99])
    sensors = [s.id for s in site.sensors]
    occupied = {s: bool(rng.random() < 0.6) for s in sensors}
    seqs = dict.fromkeys(sensors, 0)
    sent: Counter[str] = Counter()
    frames = StationFrames(bus, keys, frame_ms)
    relay = Relays(relays).relay if relays else None
    loop_start = time.monotonic()

    async def occupancy_report(sensor: str, ts_ms: int) -> None:
        seqs[sensor] += 1
        msg = {
            "v": 1,
            "sensor": sensor,
            "seq": seqs[sensor],
            "ts_ms": ts_ms,
            "occupied": occupied[sensor],
            "battery_v": round(3.0 + 0.1 * rng.random(), 2),
        }
        await bus.publish(keys.occupancy_report(sensor), orjson.dumps(msg))
        sent["occupancy"] += 1

    # what is published before the gateway subscribes is lost: wait for it (up to 30 s)
    await bus.wait_for_subscribers(keys.rssi_report("feed"), timeout_s=30.0)
    if occupancy:
        await bus.wait_for_subscribers(keys.occupancy_report(sensors[0]), timeout_s=30.0)
        for s in sensors:
            await occupancy_report(s, start_ms)
    # spot changes as a Poisson process over all spots
    rate_per_s = len(sensors) / mean_dwell_s if occupancy else 0.0
    next_change = rng.exponential(1.0 / rate_per_s) if rate_per_s else float("inf")
    for t_ms, kind, payload in simulate_payloads(scen):
        t_s = t_ms / 1000.0
        while next_change <= t_s:  # spot changes due before this message, each on time
            await frames.sleep_until(loop_start + next_change / speed)
            sensor = sensors[int(rng.integers(len(sensors)))]
            occupied[sensor] = not occupied[sensor]
            await occupancy_report(sensor, start_ms + int(next_change * 1000 / speed))
            next_change += rng.exponential(1.0 / rate_per_s)
        await frames.sleep_until(loop_start + t_s / speed)
        if speed != 1.0:  # stamp on the wall clock when running faster or slower
            payload = {**payload, "ts_ms": start_ms + int(t_ms / speed)}
        if kind == "rssi":
            if relay is not None:
                payload = relay(payload)
            await frames.add(payload["station"], orjson.dumps(payload))
        elif kind == "truth":
            await bus.publish(keys.sim_truth(payload["vehicle"]), orjson.dumps(payload))
        sent[kind] += 1
    await frames.flush()
    sent["rssi_frames"] = frames.frames
    return sent
