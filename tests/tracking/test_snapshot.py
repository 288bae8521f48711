"""Tracker snapshots: a restored tracker goes on exactly as the original; bad ones refused."""

from __future__ import annotations

import dataclasses
import io
import os
from pathlib import Path

import numpy as np
import pytest

from bench.accuracy import FieldData, field_data
from services.tracking.snapshot import (
    SNAPSHOT_VERSION,
    SnapshotError,
    pack,
    peek,
    read_snapshot,
    snapshot_path,
    write_snapshot,
)
from services.tracking.tracker import Tracker, TrackerConfig
from shared.contracts import RssiReport, TrackEstimate
from shared.site import Site


@pytest.fixture(scope="module")
def drives(site: Site) -> FieldData:
    return field_data(site, 10.0, range(60, 66))


def _steps(site: Site, drives: FieldData) -> list[list[RssiReport]]:
    """Per step the reports of six vehicles; vehicle 0 falls silent for steps 15 to 23."""
    steps = drives.reports(site, prefix="v")
    return [
        [r for r in s if not (15 <= k < 24 and r.vehicle == "v-0")] for k, s in enumerate(steps)
    ]


def _run(tracker: Tracker, steps: list[list[RssiReport]]) -> list[TrackEstimate]:
    """Steps with a wall clock 250 ms ahead of the reports, ticking and coasting each step."""
    out: list[TrackEstimate] = []
    for step in steps:
        now = step[0].ts_ms + 250
        out += tracker.step(step, now)
        tracker.tick(now + 500)
        out += tracker.coast(now + 500)
    return out


def _assert_same(a: list[TrackEstimate], b: list[TrackEstimate]) -> None:
    assert len(a) == len(b) and len(a) > 0
    for x, y in zip(a, b, strict=True):
        assert (x.vehicle, x.ts_ms, x.status, x.road, x.fix_method) == (
            y.vehicle,
            y.ts_ms,
            y.status,
            y.road,
            y.fix_method,
        )
        got = [x.x_m, x.y_m, x.vx_mps, x.vy_mps, *np.ravel(x.cov_xy_m2)]
        want = [y.x_m, y.y_m, y.vx_mps, y.vy_mps, *np.ravel(y.cov_xy_m2)]
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
        assert x.model_probs.keys() == y.model_probs.keys()
        for m in x.model_probs:
            assert abs(x.model_probs[m] - y.model_probs[m]) <= 1e-9


@pytest.mark.parametrize(
    "cfg",
    [
        TrackerConfig(self_calibrate=False),
        TrackerConfig(positioning="ml", road="project", motion="imm", self_calibrate=False),
        TrackerConfig(positioning="ml", road="none", motion="imm", self_calibrate=False),
        TrackerConfig(positioning="wapm", road="project", motion="raw", self_calibrate=False),
    ],
    ids=lambda c: f"{c.positioning}+{c.road}+{c.motion}",
)
def test_restored_tracker_continues_exactly(
    site: Site, drives: FieldData, cfg: TrackerConfig
) -> None:
    steps = _steps(site, drives)
    original = Tracker(site, cfg)
    _run(original, steps[:20])  # vehicle 0 is coasting at the snapshot
    assert any(r.status == "coasting" for r in original.lifecycle.tracks.values())
    data = original.snapshot("shard-0-of-1", taken_ms=steps[19][0].ts_ms)
    restored = Tracker.restore(site, data, cfg, "shard-0-of-1")
    assert restored.lifecycle.tracks.keys() == original.lifecycle.tracks.keys()
    for v, rec in original.lifecycle.tracks.items():
        assert dataclasses.asdict(restored.lifecycle.tracks[v]) == dataclasses.asdict(rec)
    assert restored.counters == original.counters
    np.testing.assert_array_equal(restored.sensor_p0_dbm, original.sensor_p0_dbm)
    assert restored.channel == original.channel
    _assert_same(_run(restored, steps[20:]), _run(original, steps[20:]))
    assert restored.counters == original.counters


def test_restored_tracker_keeps_the_self_calibrated_channel(site: Site) -> None:
    cfg = TrackerConfig(calibrate_every=50, calibration_min_readings=300)
    steps = field_data(site, 10.0, range(60, 72)).reports(site, prefix="v")
    original = Tracker(site, cfg)
    _run(original, steps[:16])
    assert original.calibrated
    restored = Tracker.restore(site, original.snapshot(), cfg)
    assert restored.calibrated and restored.channel == original.channel
    np.testing.assert_array_equal(restored.sensor_p0_dbm, original.sensor_p0_dbm)
    sched, sched0 = restored.calibration, original.calibration
    assert sched is not None and sched0 is not None
    cal, cal0 = sched.calibrator, sched0.calibrator
    assert cal.converged == cal0.converged and cal.fit.gamma == cal0.fit.gamma
    assert cal.n_reports == 0 < cal0.n_reports  # stored readings are not in a snapshot
    assert sched.shadow.lifecycle.tracks.keys() == sched0.shadow.lifecycle.tracks.keys()
    # refits then restart from new reports: identical until the original refits
    refits = original.counters["calibration_refits"]
    compared = 0
    for step in steps[16:]:
        a, b = _run(original, [step]), _run(restored, [step])
        if original.counters["calibration_refits"] != refits:
            break
        _assert_same(b, a)
        compared += 1
    assert compared >= 3


def test_empty_tracker_round_trips(site: Site) -> None:
    cfg = TrackerConfig(self_calibrate=False)
    restored = Tracker.restore(site, Tracker(site, cfg).snapshot("s"), cfg, "s")
    assert restored.lifecycle.tracks == {}


def test_snapshot_of_another_site_scope_config_or_version_is_refused(
    site: Site, drives: FieldData
) -> None:
    cfg = TrackerConfig(self_calibrate=False)
    tracker = Tracker(site, cfg)
    _run(tracker, _steps(site, drives)[:5])
    data = tracker.snapshot("shard-1-of-2", taken_ms=123)
    assert peek(data)["taken_ms"] == 123 and peek(data)["tracks"] == 6
    other = dataclasses.replace(site, id="other-site")
    with pytest.raises(SnapshotError, match="site 'uab-campus', this tracker is site 'other"):
        Tracker.restore(other, data, cfg, "shard-1-of-2")
    with pytest.raises(SnapshotError, match=r"scope 'shard-1-of-2'.*scope 'shard-0-of-2'"):
        Tracker.restore(site, data, cfg, "shard-0-of-2")
    with pytest.raises(SnapshotError, match="motion 'kf1d', this tracker is motion 'imm'"):
        Tracker.restore(
            site, data, TrackerConfig(motion="imm", self_calibrate=False), "shard-1-of-2"
        )
    with pytest.raises(SnapshotError, match="config"):
        Tracker.restore(
            site, data, TrackerConfig(sigma_1d_mps2=2.0, self_calibrate=False), "shard-1-of-2"
        )
    with np.load(io.BytesIO(data)) as archive:
        members = {k: archive[k] for k in archive.files}
    future = pack({"site": site.id, "version": 99}, {})
    with pytest.raises(SnapshotError, match=f"version 99, this tracker reads {SNAPSHOT_VERSION}"):
        Tracker.restore(site, future, cfg)
    for garbage in [b"", b"not a snapshot", data[: len(data) // 2]]:
        with pytest.raises(SnapshotError):
            Tracker.restore(site, garbage, cfg, "shard-1-of-2")
    del members["tracks.track"]  # the lifecycle's records
    head = peek(data)
    broken = pack(
        {k: v for k, v in head.items() if k not in ("format", "version")},
        {k: v for k, v in members.items() if k != "header"},
    )
    with pytest.raises(SnapshotError, match="inconsistent snapshot"):
        Tracker.restore(site, broken, cfg, "shard-1-of-2")


def test_snapshot_file_is_replaced_atomically_and_ignored_when_too_old(tmp_path: Path) -> None:
    path = snapshot_path(tmp_path / "state", "uab-campus", "shard-0-of-1")
    assert read_snapshot(path, now_ms=10_000, max_age_ms=60_000) is None
    first = pack({"taken_ms": 1_000}, {"a": np.arange(3)})
    write_snapshot(path, first)
    second = pack({"taken_ms": 5_000}, {"a": np.arange(4)})
    write_snapshot(path, second)
    assert os.listdir(path.parent) == [path.name]  # no temporary file left behind
    assert read_snapshot(path, now_ms=10_000, max_age_ms=60_000) == second
    assert read_snapshot(path, now_ms=65_000, max_age_ms=60_000) is None
    path.write_bytes(b"junk")
    with pytest.raises(SnapshotError):
        read_snapshot(path, now_ms=10_000, max_age_ms=60_000)
