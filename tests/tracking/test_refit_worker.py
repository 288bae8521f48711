"""Refits in a worker process: a city-size site's steps never wait for one, a dead worker
is replaced, and the live service stops its worker when it stops."""

from __future__ import annotations

import asyncio
import multiprocessing
import os
import signal
import time
from typing import Any

import pytest

from bench.accuracy import field_data
from bench.refit import city_site, city_ticks, run_mode
from services.runtime.bus import MemoryBus, MemoryNetwork
from services.tracking.calibration.worker import Refitter
from services.tracking.service import TrackingService
from services.tracking.settings import TrackingSettings
from services.tracking.tracker import Tracker, TrackerConfig
from shared.contracts import encode
from shared.frames import meas_frame
from shared.keys import SiteKeys
from shared.site import Site


def test_city_steps_never_wait_for_a_refit(tmp_path_factory: pytest.TempPathFactory) -> None:
    """2,000 sensors, 150 vehicles for 30 s, the channel configured 3 dB / 0.3 off.

    Inline, the step that refits takes the refit's time (seconds here, ``bench refit``);
    with a worker process no step waits for it: the longest refit took far longer than
    any step while refits were under way, and no step spent 50 ms of CPU. The wall-clock
    bound is generous (the machine is shared: a step also waits for other processes).
    """
    site = city_site(where=tmp_path_factory.mktemp("city"))
    ticks = city_ticks(site, 150, 30.0)
    run = run_mode(site, ticks, "process")
    print(run.row())
    assert run.corrected and run.applied >= 1 and run.failed == 0
    assert run.steps_pending >= 200  # refits were under way for hundreds of steps
    assert run.longest_refit_ms > 5.0 * run.worst_step_pending_ms
    assert run.worst_step_cpu_ms < 50.0
    assert run.worst_step_pending_ms < 150.0  # < 50 ms on a quiet machine


def _children() -> list[multiprocessing.process.BaseProcess]:
    return multiprocessing.active_children()


def test_a_dead_worker_is_replaced_and_the_refits_go_on(site: Site) -> None:
    ch = site.channel
    wrong = site.with_channel(ch.model_copy(update={"p0_dbm": ch.p0_dbm + 3.0, "gamma": 2.4}))
    refitter = Refitter("process")
    tracker = Tracker(wrong, TrackerConfig(calibrate_every=50), refitter=refitter)
    sched = tracker.calibration
    assert sched is not None and not refitter.started and _children() == []
    killed = False
    try:
        for i in range(14):
            d = field_data(site, 10.0, [7], vehicle=i)
            for step in d.reports(site, prefix=f"drive{i}", t0_ms=i * 100_000):
                tracker.step(step)
                if sched.pending is not None:
                    if not killed:  # the first worker dies under its first refit
                        (worker,) = _children()
                        assert worker.pid is not None
                        os.kill(worker.pid, signal.SIGKILL)
                        killed = True
                    sched.pending.future.exception(timeout=120)
        assert refitter.counters["refit_worker_crashes"] == 1
        assert refitter.counters["refit_workers_started"] == 2
        assert tracker.calibrated and abs(tracker.channel.gamma - 2.7) < 0.15
        assert len(_children()) == 1
    finally:
        refitter.close()
    deadline = time.monotonic() + 10
    while _children() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert _children() == [] and not refitter.started  # the worker stopped with close


def test_the_service_refits_in_a_worker_process_and_stops_it(site: Site) -> None:
    ch = site.channel
    wrong = site.with_channel(ch.model_copy(update={"p0_dbm": ch.p0_dbm + 3.0, "gamma": 2.4}))
    steps = [
        step
        for i in range(14)
        for step in field_data(site, 10.0, [7], vehicle=i).reports(
            site, prefix=f"drive{i}", t0_ms=i * 100_000
        )
    ]

    async def scenario() -> dict[str, Any]:
        net = MemoryNetwork()
        feeder = MemoryBus(net)
        keys = SiteKeys(wrong.id)
        svc = TrackingService(
            wrong,
            MemoryBus(net),
            TrackingSettings(tick_ms=20, settle_ms=0),  # refits in a process by default
            config=TrackerConfig(calibrate_every=50),
        )
        assert svc.refitter is not None and svc.refitter.mode == "process"
        task = asyncio.create_task(svc.run())
        await asyncio.sleep(0.2)
        # reports until a refit ended in the worker and a tick took it in (a refit's fit
        # is taken in by the next tick with reports)
        for step in steps:
            frame = meas_frame("gw", [encode(rep) for rep in step])
            await feeder.publish(keys.measurement_frame(0), frame)
            await asyncio.sleep(0.05)
            if svc.stats().get("calibration_refits", 0):
                break
        stats = svc.stats()
        assert len(_children()) == 1  # the worker
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        assert not svc.refitter.started and _children() == []  # stopped with the service
        return stats

    stats = asyncio.run(scenario())
    assert stats["refit_workers_started"] == 1 and stats["refits_done"] >= 1
    assert stats["calibration_refits"] >= 1 and stats.get("refit_worker_crashes", 0) == 0
