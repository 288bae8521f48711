"""The tracker end to end on simulated reports: accuracy, lifecycle, bad input."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import pytest

from bench.accuracy import FieldData, field_data, track_field
from services.tracking.tracker import Tracker, TrackerConfig
from shared.contracts import RssiReading, RssiReport
from shared.site import Site


@pytest.fixture(scope="module")
def drives(site: Site) -> FieldData:
    return field_data(site, 10.0, range(100, 124))


def _mean_error(xy: np.ndarray, truth: np.ndarray) -> float:
    e = np.hypot(*(xy - truth).reshape(-1, 2).T)
    return float(np.nanmean(e))


def test_default_pipeline_accuracy_against_truth(site: Site, drives: FieldData) -> None:
    best = _mean_error(track_field(site, TrackerConfig(), drives), drives.truth)
    raw_wapm = _mean_error(
        track_field(site, TrackerConfig(positioning="wapm", road="none", motion="raw"), drives),
        drives.truth,
    )
    study = _mean_error(
        track_field(
            site, TrackerConfig(positioning="wapm-study", road="none", motion="raw"), drives
        ),
        drives.truth,
    )
    # the reference study's field result was 2.64 m at 10 km/h
    assert best < 1.8, best
    assert best < 0.5 * raw_wapm < study


@pytest.mark.parametrize(
    "cfg",
    [
        TrackerConfig(positioning="ml", road="none", motion="cv"),
        TrackerConfig(positioning="ml", road="none", motion="ct"),
        TrackerConfig(positioning="ml", road="none", motion="imm"),
        TrackerConfig(positioning="ml", road="project", motion="imm"),
        TrackerConfig(positioning="wapm", road="project", motion="kf1d"),
        TrackerConfig(positioning="multilat", road="project", motion="raw"),
    ],
    ids=lambda c: f"{c.positioning}+{c.road}+{c.motion}",
)
def test_every_pipeline_tracks(site: Site, drives: FieldData, cfg: TrackerConfig) -> None:
    few = FieldData(
        drives.rssi[:4],
        drives.t_ms,
        drives.truth[:4],
        drives.p0_true[:4],
        drives.seeds[:4],
        drives.speed_kmh,
    )
    xy = track_field(site, cfg, few)
    assert np.mean(np.isfinite(xy[..., 0])) > 0.95
    assert _mean_error(xy, few.truth) < 6.0


def _report(vehicle: str, seq: int, ts_ms: int, readings: dict[str, float]) -> RssiReport:
    return RssiReport(
        station=f"obu-{vehicle}",
        vehicle=vehicle,
        seq=seq,
        ts_ms=ts_ms,
        readings=tuple(RssiReading(sensor=k, rssi_dbm=v) for k, v in readings.items()),
    )


def _readings(site: Site, drives: FieldData, run: int, k: int) -> dict[str, float]:
    row = drives.rssi[run, k]
    return {site.sensors[j].id: float(row[j]) for j in np.flatnonzero(np.isfinite(row))}


def test_lifecycle_statuses_and_out_of_order(site: Site, drives: FieldData) -> None:
    tr = Tracker(site)
    t0 = 1_765_533_600_000
    statuses = []
    for k in range(8):
        out = tr.step([_report("car-1", k, t0 + 1000 * k, _readings(site, drives, 0, k))])
        assert len(out) == 1
        statuses.append(out[0].status)
    assert statuses[0] == "tentative" and statuses[-1] == "confirmed"
    late = tr.step([_report("car-1", 99, t0 + 2500, _readings(site, drives, 0, 3))])
    assert late == [] and tr.counters["out_of_order"] == 1
    coasting, deleted = tr.tick(t0 + 7000 + 4000)
    assert coasting == ["car-1"] and deleted == []
    _, deleted = tr.tick(t0 + 7000 + 61_000)
    assert deleted == ["car-1"]
    assert "car-1" not in tr.lifecycle.tracks


def test_unknown_sensors_and_empty_reports_are_counted_not_fatal(
    site: Site, drives: FieldData
) -> None:
    tr = Tracker(site)
    t0 = 1_765_533_600_000
    good = _readings(site, drives, 0, 0)
    out = tr.step(
        [
            _report("car-1", 0, t0, {**good, "NOPE": -50.0}),
            _report("car-2", 0, t0, {}),
            _report("car-3", 0, t0, {"S01": -60.0}),
        ]
    )
    assert [e.vehicle for e in out] == ["car-1"]
    assert tr.counters["unknown_sensor_readings"] == 1
    # car-2 heard nothing (no fix); car-3 one sensor (no fix, or a fix with no road under it)
    assert tr.counters["no_fix"] >= 1
    assert tr.counters["no_fix"] + tr.counters["no_road_fix"] >= 2


def test_two_reports_of_one_vehicle_in_a_batch_are_applied_in_time_order(
    site: Site, drives: FieldData
) -> None:
    t0 = 1_765_533_600_000
    a = _report("car-1", 0, t0, _readings(site, drives, 0, 0))
    b = _report("car-1", 1, t0 + 1000, _readings(site, drives, 0, 1))
    together = Tracker(site).step([b, a])
    apart = Tracker(site)
    one = apart.step([a]) + apart.step([b])
    # one estimate per report, in the order the batch gave them
    assert [e.ts_ms for e in together] == [t0 + 1000, t0]
    assert sorted(e.model_dump_json() for e in together) == sorted(e.model_dump_json() for e in one)


def test_estimates_carry_wgs84_and_local_frame(site: Site, drives: FieldData) -> None:
    tr = Tracker(site)
    t0 = 1_765_533_600_000
    est = tr.step([_report("car-1", 0, t0, _readings(site, drives, 0, 5))])[0]
    lat, lon = site.frame.to_wgs84(est.x_m, est.y_m)
    assert est.lat == pytest.approx(float(lat)) and est.lon == pytest.approx(float(lon))
    assert est.road == "R1" and est.along_m is not None
    c = np.array(est.cov_xy_m2)
    assert np.allclose(c, c.T) and np.all(np.linalg.eigvalsh(c) > 0)


def test_self_calibration_corrects_a_wrong_channel(site: Site) -> None:
    """Configured P0 3 dB high and gamma 0.3 low; live reports put the channel right."""
    wrong = site.with_channel(
        site.channel.model_copy(update={"p0_dbm": site.channel.p0_dbm + 3.0, "gamma": 2.4})
    )
    drives = [field_data(site, 10.0, [7], vehicle=v) for v in range(14)]
    plain = Tracker(wrong, TrackerConfig(self_calibrate=False))
    calibrating = Tracker(wrong, TrackerConfig(self_calibrate=True, calibrate_every=50))
    errors: dict[str, list[float]] = {"plain": [], "calibrating": []}
    for i, d in enumerate(drives):
        for name, tracker in (("plain", plain), ("calibrating", calibrating)):
            steps = d.reports(site, prefix=f"drive{i}", t0_ms=i * 100_000)
            for k, step in enumerate(steps):
                for est in tracker.step(step):
                    if i >= 10:
                        errors[name].append(
                            float(np.hypot(est.x_m - d.truth[0, k, 0], est.y_m - d.truth[0, k, 1]))
                        )
    assert calibrating.calibrated and not plain.calibrated
    assert abs(calibrating.channel.gamma - 2.7) < 0.15
    assert np.mean(errors["calibrating"]) < 0.7 * np.mean(errors["plain"])


@pytest.mark.parametrize("motion", ["kf1d", "imm"])
def test_coasting_tracks_are_predicted_forward_then_resume(
    site: Site, drives: FieldData, motion: str
) -> None:
    cfg = TrackerConfig(motion=motion, self_calibrate=False)  # type: ignore[arg-type]
    tr = Tracker(site, cfg)
    t0 = 1_765_533_600_000
    last = None
    for k in range(12):
        out = tr.step([_report("car-1", k, t0 + 1000 * k, _readings(site, drives, 0, k))])
        last = out[0]
    assert last is not None and last.status == "confirmed" and last.speed_mps > 1.0
    assert tr.coast(t0 + 12_000) == []  # not silent long enough yet
    coasting, _ = tr.tick(t0 + 11_000 + 4_000)
    assert coasting == ["car-1"]
    ahead = tr.coast(t0 + 11_000 + 4_000)
    assert len(ahead) == 1 and ahead[0].status == "coasting" and ahead[0].ts_ms == t0 + 15_000
    moved = np.hypot(ahead[0].x_m - last.x_m, ahead[0].y_m - last.y_m)
    assert moved == pytest.approx(4.0 * last.speed_mps, rel=0.35)
    assert np.trace(np.array(ahead[0].cov_xy_m2)) > np.trace(np.array(last.cov_xy_m2))
    back = tr.step([_report("car-1", 99, t0 + 16_000, _readings(site, drives, 0, 16))])
    assert len(back) == 1 and back[0].status != "coasting"


def test_reports_stamped_behind_the_live_clock_are_not_taken_for_silence(
    site: Site, drives: FieldData
) -> None:
    """A live service ticks on its wall clock; the reports it gets may be stamped 25 s behind."""
    t0 = 1_765_533_600_000
    lag = 25_000
    ticked = Tracker(site, TrackerConfig(self_calibrate=False))
    plain = Tracker(site, TrackerConfig(self_calibrate=False))
    for k in range(12):
        rep = _report("car-1", k, t0 + 1000 * k, _readings(site, drives, 0, k))
        a = ticked.step([rep], now_ms=t0 + 1000 * k + lag + 40)
        b = plain.step([rep])
        coasting, deleted = ticked.tick(t0 + 1000 * k + lag + 500)
        assert coasting == [] and deleted == [] and ticked.coast(t0 + 1000 * k + lag + 500) == []
        assert (a[0].x_m, a[0].y_m) == (b[0].x_m, b[0].y_m)
    # silence is measured on the live clock: 4 s after the last arrival it is coasting, and
    # the prediction is stamped in the report clock
    coasting, _ = ticked.tick(t0 + 11_000 + lag + 40 + 4_000)
    assert coasting == ["car-1"]
    ahead = ticked.coast(t0 + 11_000 + lag + 40 + 4_000)
    assert len(ahead) == 1 and ahead[0].ts_ms == t0 + 15_000


def test_the_shadow_pipeline_follows_a_bounded_share_of_many_vehicles(site: Site) -> None:
    """40 vehicles at once, the shadow pipeline capped at 8: it follows about 8 of them
    from the first step, and their reports still put a wrong channel right."""
    wrong = site.with_channel(
        site.channel.model_copy(update={"p0_dbm": site.channel.p0_dbm + 3.0, "gamma": 2.4})
    )
    tracker = Tracker(wrong, TrackerConfig(calibrate_every=50))
    sched = tracker.calibration
    assert sched is not None
    sched.max_followed = 8
    followed: set[str] = set()
    batches: list[list[int]] = []  # the report times of each batch the shadow stepped on
    shadow_step = sched.shadow.step

    def recorded(reports: Sequence[RssiReport], now_ms: int | None = None) -> list[Any]:
        batches.append([r.ts_ms for r in reports])
        return shadow_step(reports, now_ms)

    sched.shadow.step = recorded  # type: ignore[method-assign]
    steps = 0
    for lap in range(3):
        d = field_data(site, 10.0, range(40 * lap, 40 * lap + 40), vehicle=lap)
        for step in d.reports(site, prefix=f"lap{lap}", t0_ms=lap * 100_000):
            tracker.step(step)
            steps += 1
            followed |= set(sched.shadow.lifecycle.tracks)
    assert len(tracker.lifecycle.tracks) >= 40
    # the hash picks a share 8 / 40 of each lap's vehicles (binomial: 8 +- 2.5 a lap)
    assert 3 * 2 <= len(followed) <= 3 * 16, sorted(followed)
    # ... and steps on them in batches, not on every step's few
    assert 0 < len(batches) < steps / 4
    assert all(
        len(b) >= sched.shadow_batch or b[-1] - b[0] >= sched.shadow_hold_ms for b in batches
    )
    assert tracker.calibrated and abs(tracker.channel.gamma - 2.7) < 0.15
