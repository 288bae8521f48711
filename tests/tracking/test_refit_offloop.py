"""Self-calibration refits off the tracking loop (a thread here; processes in
test_refit_worker.py): the same fits, adopted a step later, through snapshots and failures."""

from __future__ import annotations

import asyncio
import threading
import time
from typing import Any

import numpy as np
import pytest

from bench.accuracy import field_data
from services.runtime.bus import MemoryBus, MemoryNetwork
from services.tracking.calibration.online import OnlineChannelCalibrator
from services.tracking.calibration.scheduler import Refit
from services.tracking.calibration.worker import Refitter, make_refitter
from services.tracking.service import TrackingService
from services.tracking.settings import TrackingSettings
from services.tracking.tracker import Tracker, TrackerConfig
from shared.contracts import RssiReport, encode
from shared.frames import meas_frame
from shared.keys import SiteKeys
from shared.site import Site


@pytest.fixture(scope="module")
def wrong(site: Site) -> Site:
    """The campus with its channel configured 3 dB / 0.3 off."""
    ch = site.channel
    return site.with_channel(ch.model_copy(update={"p0_dbm": ch.p0_dbm + 3.0, "gamma": 2.4}))


@pytest.fixture(scope="module")
def steps(site: Site) -> list[list[RssiReport]]:
    """14 drives one after another, one report a step."""
    out: list[list[RssiReport]] = []
    for i in range(14):
        d = field_data(site, 10.0, [7], vehicle=i)
        out += d.reports(site, prefix=f"drive{i}", t0_ms=i * 100_000)
    return out


def _settle(tracker: Tracker) -> None:
    """Wait for a refit under way (so the next step adopts it: deterministic)."""
    sched = tracker.calibration
    if sched is not None and sched.pending is not None:
        sched.pending.future.exception(timeout=60)


def test_refits_off_the_loop_are_the_inline_ones_a_step_later(
    wrong: Site, steps: list[list[RssiReport]]
) -> None:
    cfg = TrackerConfig(calibrate_every=50)
    inline = Tracker(wrong, cfg)
    refitter = Refitter("thread")
    off = Tracker(wrong, cfg, refitter=refitter)
    fits_inline: list[Refit] = []
    fits_off: list[Refit] = []
    try:
        for step in steps:
            inline.step(step)
            off.step(step)
            for tracker, fits in ((inline, fits_inline), (off, fits_off)):
                r = tracker.last_refit
                if r is not None and (not fits or fits[-1] is not r):
                    fits.append(r)
            _settle(off)
    finally:
        refitter.close()
    assert inline.calibrated and off.calibrated
    assert abs(off.channel.gamma - 2.7) < 0.15
    assert refitter.counters["refits_done"] == off.counters["calibration_refits"] > 2
    assert off.counters["calibration_refits_failed"] == 0
    # the first refit sees the same reports either way (later ones drift: a fit taken
    # over a step later changes the schedule a little)
    a, b = fits_inline[0], fits_off[0]
    assert (a.fit is None) == (b.fit is None)
    if a.fit is not None and b.fit is not None:
        assert (a.fit.p0_dbm, a.fit.gamma) == (b.fit.p0_dbm, b.fit.gamma)
    assert all(r.took_s > 0 for r in fits_off)


def test_one_refit_at_a_time_and_the_schedule_counts_from_the_submission(
    wrong: Site, steps: list[list[RssiReport]]
) -> None:
    refitter = Refitter("thread")
    tracker = Tracker(wrong, TrackerConfig(calibrate_every=50), refitter=refitter)
    sched = tracker.calibration
    assert sched is not None
    cal = sched.calibrator
    gate = threading.Event()
    solve = OnlineChannelCalibrator.solve

    def slow(self: OnlineChannelCalibrator) -> object:
        while not gate.is_set():
            time.sleep(0.005)
        return solve(self)

    cal.solve = slow.__get__(cal)  # type: ignore[method-assign]
    try:
        k = 0
        while sched.pending is None:
            tracker.step(steps[k])
            k += 1
        first = sched.pending
        assert refitter.started and sched.since_refit == 0
        for step in steps[k : k + 200]:  # due again meanwhile: still the one refit
            tracker.step(step)
        assert sched.pending is first and refitter.counters["refits_submitted"] == 1
        assert tracker.counters["calibration_refits"] == 0
        gate.set()
        first.future.exception(timeout=60)
        tracker.step(steps[k + 200])
        assert tracker.counters["calibration_refits"] == 1
    finally:
        gate.set()
        refitter.close()


def test_a_refit_that_ends_between_reports_is_taken_in_by_the_tick(
    wrong: Site, steps: list[list[RssiReport]]
) -> None:
    refitter = Refitter("thread")
    tracker = Tracker(wrong, TrackerConfig(calibrate_every=50), refitter=refitter)
    sched = tracker.calibration
    assert sched is not None
    try:
        k = 0
        while sched.pending is None:
            tracker.step(steps[k])
            k += 1
        _settle(tracker)
        assert tracker.counters["calibration_refits"] == 0  # no report since
        tracker.tick(steps[k - 1][0].ts_ms + 500)
        assert tracker.counters["calibration_refits"] == 1 and sched.pending is None
    finally:
        refitter.close()


def test_a_failed_refit_changes_nothing_and_the_next_one_runs(
    wrong: Site, steps: list[list[RssiReport]]
) -> None:
    refitter = Refitter("thread")
    tracker = Tracker(wrong, TrackerConfig(calibrate_every=50), refitter=refitter)
    sched = tracker.calibration
    assert sched is not None
    cal = sched.calibrator
    solve = OnlineChannelCalibrator.solve
    calls = 0

    def flaky(self: OnlineChannelCalibrator) -> object:
        nonlocal calls
        calls += 1
        if calls == 1:
            raise RuntimeError("boom")
        return solve(self)

    cal.solve = flaky.__get__(cal)  # type: ignore[method-assign]
    try:
        for step in steps:
            tracker.step(step)
            _settle(tracker)
    finally:
        refitter.close()
    c = tracker.counters
    assert c["calibration_refits_failed"] == 1 == refitter.counters["refits_failed"]
    assert c["calibration_refits"] > 2 and tracker.calibrated
    assert refitter.counters["refit_worker_crashes"] == 0  # a thread does not die of it


def test_a_pending_refit_is_dropped_by_a_restore(
    wrong: Site, steps: list[list[RssiReport]]
) -> None:
    cfg = TrackerConfig(calibrate_every=50)
    refitter = Refitter("thread")
    tracker = Tracker(wrong, cfg, refitter=refitter)
    sched = tracker.calibration
    assert sched is not None
    try:
        k = 0
        while sched.pending is None:
            tracker.step(steps[k])
            k += 1
        data = tracker.snapshot("s")  # with a refit under way: not in the snapshot
        restored = Tracker.restore(wrong, data, cfg, "s", refitter=refitter)
        again = restored.calibration
        assert again is not None and again.pending is None
        assert again.since_refit == sched.since_refit == 0
        # the tracker that took the snapshot drops its refit when it imports a state
        tracker.import_state(restored.export_state())
        assert sched.pending is None
        for step in steps[k:]:
            restored.step(step)
            _settle(restored)
        assert restored.calibrated and abs(restored.channel.gamma - 2.7) < 0.15
    finally:
        refitter.close()


def test_modes() -> None:
    assert make_refitter("inline") is None
    thread = make_refitter("thread")
    assert thread is not None and thread.mode == "thread" and not thread.started
    with pytest.raises(ValueError, match="thread or a process"):
        Refitter("inline")  # type: ignore[arg-type]
    assert TrackingSettings().refit == "process"
    assert TrackingSettings(refit="inline").refit == "inline"


def test_the_service_refits_off_its_loop_and_stops_the_worker(
    wrong: Site, steps: list[list[RssiReport]]
) -> None:
    async def scenario() -> dict[str, Any]:
        net = MemoryNetwork()
        feeder, svc_bus = MemoryBus(net), MemoryBus(net)
        keys = SiteKeys(wrong.id)
        svc = TrackingService(
            wrong,
            svc_bus,
            TrackingSettings(tick_ms=20, refit="thread", settle_ms=0),
            config=TrackerConfig(calibrate_every=50),
        )
        assert svc.refitter is not None and not svc.refitter.started
        task = asyncio.create_task(svc.run())
        await asyncio.sleep(0.2)
        for step in steps[:400]:
            frame = meas_frame("gw", [encode(rep) for rep in step])
            await feeder.publish(keys.measurement_frame(0), frame)
            await asyncio.sleep(0.002)
        for _ in range(500):  # until a refit ended and was adopted
            await asyncio.sleep(0.02)
            if svc.stats().get("calibration_refits", 0):
                break
        stats = svc.stats()
        assert svc.refitter.started
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        assert not svc.refitter.started  # stopped with the service
        return stats

    stats = asyncio.run(scenario())
    assert stats["refits_submitted"] >= 1 and stats["refit_workers_started"] == 1
    assert stats["calibration_refits"] >= 1


def test_inline_stays_deterministic(wrong: Site, steps: list[list[RssiReport]]) -> None:
    cfg = TrackerConfig(calibrate_every=50)
    a, b = Tracker(wrong, cfg), Tracker(wrong, cfg)
    for step in steps[:600]:
        ea, eb = a.step(step), b.step(step)
        assert [(e.x_m, e.y_m) for e in ea] == [(e.x_m, e.y_m) for e in eb]
    assert a.counters == b.counters and a.counters["calibration_refits"] > 0
    np.testing.assert_array_equal(a.sensor_p0_dbm, b.sensor_p0_dbm)
