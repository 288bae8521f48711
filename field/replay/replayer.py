"""The traffic replayer: a trace's records published on the field keys, paced, looped.

Each record goes where its device would publish it (``shared.keys``):

- ``rssi``: ``rssi_report(payload.station)``, as the vehicle's base station; or, when the
  station has more than one report within ``frame_ms``, one station frame of them on
  ``rssi_frame(station)`` (``field.frames.StationFrames``; ``frame_ms=0``: always alone);
- ``occupancy``: ``occupancy_report(payload.sensor)``, as the spot sensor;
- ``truth``: ``sim_truth(payload.vehicle)``, as the simulator publishes ground truth.

Timing, fresh ``ts_ms`` and per-source ``seq`` across loops follow ``schedule``. The
whole trace is read and validated once before anything is sent (a bad line refuses the
replay with its line number), then streamed from the file for every loop. Before the
first record the replayer waits, up to ``wait_s``, for a subscriber of each field kind
the trace holds (ground truth gets a short grace only when field data is there too):
Zenoh drops what is published before the subscriptions are known. It ends after
``loops`` rounds (``None``: until ``stop`` is set), and always returns a summary.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import orjson

from field.frames import StationFrames
from field.replay.schedule import (
    LoopPlan,
    Pacer,
    ReplayError,
    TraceScan,
    rewrite,
    seq_of,
    source_of,
)
from field.simulator.trace import TraceHeader, read_trace
from services.runtime.bus import Bus
from services.runtime.clock import wall_ms
from shared.keys import SiteKeys

__all__ = ["ReplayProgress", "ReplaySummary", "TracePlan", "plan_replay", "replay"]

TRUTH_GRACE_S = 0.5
YIELD_EVERY = 256
PROGRESS_EVERY = 64


@dataclass(frozen=True)
class TracePlan:
    """A validated trace, ready to replay."""

    path: Path
    header: TraceHeader
    scan: TraceScan


def plan_replay(path: str | Path) -> TracePlan:
    """Read and validate the whole trace once; ``TraceError`` names the first bad line."""
    reader = read_trace(path)
    with reader:
        scan = TraceScan.of(reader)
    if scan.records == 0:
        raise ReplayError(f"{path}: the trace has no records")
    return TracePlan(Path(path), reader.header, scan)


@dataclass(frozen=True)
class ReplayProgress:
    """Where a replay is: the loop (0-based) and records sent in it and in all."""

    loop: int
    sent_in_loop: int
    sent: int


@dataclass
class ReplaySummary:
    """What a replay did."""

    trace: str
    site: str
    speed: float
    records_per_loop: int
    sent: Counter[str] = field(default_factory=Counter)
    loops: int = 0
    duration_s: float = 0.0
    slips: int = 0
    stopped: bool = False
    no_subscriber: list[str] = field(default_factory=list)
    rssi_frames: int = 0

    def as_dict(self) -> dict[str, object]:
        """The summary as plain JSON data."""
        return {
            "replay": self.trace,
            "site": self.site,
            "speed": self.speed,
            "sent": {kind: self.sent.get(kind, 0) for kind in ("rssi", "occupancy", "truth")},
            "records": sum(self.sent.values()),
            "rssi_frames": self.rssi_frames,
            "loops": self.loops,
            "records_per_loop": self.records_per_loop,
            "duration_s": round(self.duration_s, 3),
            "slips": self.slips,
            "stopped": self.stopped,
            "no_subscriber": self.no_subscriber,
        }


async def _sleep_or_stop(stop: asyncio.Event, seconds: float) -> None:
    with contextlib.suppress(TimeoutError):
        await asyncio.wait_for(stop.wait(), seconds)


async def _wait_for_subscribers(
    bus: Bus, keys: dict[str, str], wait_s: float, summary: ReplaySummary, stop: asyncio.Event
) -> None:
    deadline = time.monotonic() + wait_s
    field_kinds = [k for k in ("rssi", "occupancy") if k in keys]
    for kind in [*field_kinds, *(["truth"] if "truth" in keys else [])]:
        budget = max(0.0, deadline - time.monotonic())
        if kind == "truth" and field_kinds:
            budget = min(budget, TRUTH_GRACE_S)
        waiting = asyncio.ensure_future(bus.wait_for_subscribers(keys[kind], timeout_s=budget))
        stopping = asyncio.ensure_future(stop.wait())
        await asyncio.wait({waiting, stopping}, return_when=asyncio.FIRST_COMPLETED)
        stopping.cancel()
        if not waiting.done():  # stopped while waiting: nothing will be sent
            waiting.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await waiting
            return
        if not waiting.result():
            summary.no_subscriber.append(kind)


async def replay(
    bus: Bus,
    plan: TracePlan,
    *,
    speed: float = 1.0,
    loops: int | None = 1,
    site: str | None = None,
    gap_ms: int = 1000,
    seq_from_clock: bool = False,
    wait_s: float = 5.0,
    max_lag_s: float = 1.0,
    stop: asyncio.Event | None = None,
    progress: Callable[[ReplayProgress], None] | None = None,
    frame_ms: float = 20.0,
) -> ReplaySummary:
    """Publish the trace ``loops`` times (None: until ``stop``); see the module doc."""
    if loops is not None and loops < 1:
        raise ValueError("loops must be >= 1 (or None: until stopped)")
    stop = stop or asyncio.Event()
    keys = SiteKeys(site or plan.header.site)
    scan = plan.scan
    summary = ReplaySummary(str(plan.path), keys.site, speed, scan.records)
    publish_key = {
        "rssi": keys.rssi_report,
        "occupancy": keys.occupancy_report,
        "truth": keys.sim_truth,
    }
    first_keys = {kind: publish_key[kind](src) for kind, src in scan.first_source.items()}
    await _wait_for_subscribers(bus, first_keys, wait_s, summary, stop)

    start_wall_ms = wall_ms()
    loop_plan: LoopPlan = scan.plan(gap_ms=gap_ms, seq_base=start_wall_ms if seq_from_clock else 0)
    t0 = time.monotonic()
    pacer = Pacer(speed, t0, start_wall_ms, max_lag_s=max_lag_s)
    sent_total = 0
    frames = StationFrames(bus, keys, frame_ms)

    async def pause(wait: float) -> None:
        """Sleep ``wait`` s (or until stopped); held reports go out when their window ends."""
        due = frames.due_s()
        wake = time.monotonic() + wait
        if due is not None and due <= wake:
            await _sleep_or_stop(stop, due - time.monotonic())
            await frames.flush()
        await _sleep_or_stop(stop, wake - time.monotonic())

    async def one_loop(loop: int) -> bool:
        """Send every record once; whether the loop ran to its end (not stopped)."""
        nonlocal sent_total
        sent_in_loop = 0
        with read_trace(plan.path) as reader:
            for t_ms, kind, payload in reader:
                wait, stamp = pacer.due(loop_plan.offset_ms(loop, t_ms), time.monotonic())
                if wait > 0:
                    await pause(wait)
                elif sent_total % YIELD_EVERY == 0:
                    await asyncio.sleep(0)  # running late: still let signals and progress in
                if stop.is_set():
                    return False
                source = source_of(kind, payload)
                seq = seq_of(payload)
                fresh_seq = None if seq is None else loop_plan.seq(loop, kind, source, seq)
                body = orjson.dumps(rewrite(payload, ts_ms=stamp, seq=fresh_seq))
                if kind == "rssi":
                    await frames.add(source, body)
                else:
                    await bus.publish(publish_key[kind](source), body)
                summary.sent[kind] += 1
                sent_total += 1
                sent_in_loop += 1
                if progress is not None and sent_in_loop % PROGRESS_EVERY == 0:
                    progress(ReplayProgress(loop, sent_in_loop, sent_total))
        if progress is not None:
            progress(ReplayProgress(loop, sent_in_loop, sent_total))
        return True

    try:
        while (loops is None or summary.loops < loops) and not stop.is_set():
            if not await one_loop(summary.loops):
                break
            summary.loops += 1
        await frames.flush()
    finally:
        summary.rssi_frames = frames.frames
        summary.stopped = stop.is_set()
        summary.slips = pacer.slips
        summary.duration_s = time.monotonic() - t0
    return summary
