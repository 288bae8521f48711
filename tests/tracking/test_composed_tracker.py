"""Every pipeline the tracker offers, composed from its parts, under the same laws.

One test body over every Locator (positioning x road constraint) and every motion model,
through parametrized fixtures: estimates are finite, covariances symmetric positive
semi-definite, road fixes lie on their road, and a snapshot exported, imported and
continued gives the same estimates as never snapshotting (with self-calibration:
``test_snapshot.py``).
"""

from __future__ import annotations

from typing import get_args

import numpy as np
import pytest

from bench.accuracy import FieldData, field_data
from services.tracking.config import (
    Motion,
    Positioning,
    RoadMode,
    TrackerConfig,
    build_locator,
    build_motion,
)
from services.tracking.filters import IMMParams
from services.tracking.localization import ChannelParams, Locator
from services.tracking.motion import MotionModel
from services.tracking.tracker import Tracker
from shared.contracts import RssiReport, TrackEstimate
from shared.roads import RoadNetwork
from shared.site import Site

MOTIONS: list[tuple[Motion, IMMParams | None]] = [
    *((m, None) for m in get_args(Motion)),
    ("imm", IMMParams.with_turns([10.0])),
]


@pytest.fixture(scope="module")
def drives(site: Site) -> FieldData:
    return field_data(site, 10.0, range(80, 83))


@pytest.fixture(scope="module")
def steps(site: Site, drives: FieldData) -> list[list[RssiReport]]:
    """Three vehicles; vehicle 0 falls silent for steps 6 to 11 (it coasts)."""
    every = drives.reports(site, prefix="v")[:24]
    assert len(every) == 24
    return [[r for r in s if not (6 <= k < 12 and r.vehicle == "v-0")] for k, s in enumerate(every)]


@pytest.fixture(params=get_args(Positioning))
def positioning(request: pytest.FixtureRequest) -> Positioning:
    return request.param  # type: ignore[no-any-return]


@pytest.fixture(params=get_args(RoadMode))
def road(request: pytest.FixtureRequest) -> RoadMode:
    return request.param  # type: ignore[no-any-return]


@pytest.fixture(params=MOTIONS, ids=lambda m: m[0] + ("+turns" if m[1] else ""))
def motion(request: pytest.FixtureRequest) -> tuple[Motion, IMMParams | None]:
    return request.param  # type: ignore[no-any-return]


@pytest.fixture
def config(
    positioning: Positioning, road: RoadMode, motion: tuple[Motion, IMMParams | None]
) -> TrackerConfig:
    name, imm = motion
    if name == "kf1d" and road == "none":
        with pytest.raises(ValueError, match="tracks along a road"):
            TrackerConfig(positioning=positioning, road=road, motion=name)
        pytest.skip("a 1-D track along the road needs a road constraint")
    return TrackerConfig(
        positioning=positioning,
        road=road,
        motion=name,
        imm=imm or IMMParams(),
        self_calibrate=False,
    )


def _run(tracker: Tracker, steps: list[list[RssiReport]]) -> list[TrackEstimate]:
    """Steps with a wall clock 250 ms ahead of the reports, ticking and coasting each step."""
    out: list[TrackEstimate] = []
    for step in steps:
        now = step[0].ts_ms + 250
        out += tracker.step(step, now)
        tracker.tick(now + 1500)
        out += tracker.coast(now + 1500)
    return out


def _values(e: TrackEstimate) -> list[float]:
    return [e.x_m, e.y_m, e.vx_mps, e.vy_mps, *np.ravel(e.cov_xy_m2), *e.model_probs.values()]


def test_parts_are_the_protocols(site: Site, config: TrackerConfig) -> None:
    network = RoadNetwork.from_site(site)
    assert isinstance(build_locator(config, site.sensor_xy, network), Locator)
    assert isinstance(build_motion(config, network), MotionModel)


def test_fixes_are_finite_and_on_their_road(
    site: Site, drives: FieldData, positioning: Positioning, road: RoadMode
) -> None:
    config = TrackerConfig(positioning=positioning, road=road, motion="raw")
    network = RoadNetwork.from_site(site)
    locator = build_locator(config, site.sensor_xy, network)
    channel = ChannelParams.of(site.channel, np.array(site.sensor_p0_dbm, dtype=float))
    fx = locator.locate(drives.rssi[0, :30], channel)
    assert len(fx) == 30 and np.mean(fx.ok) > 0.9
    assert np.all(np.isfinite(fx.xy[fx.ok])) and np.all(np.isfinite(fx.cov[fx.ok]))
    cov = fx.cov[fx.ok]
    assert np.allclose(cov, cov.transpose(0, 2, 1))
    assert np.all(np.linalg.eigvalsh(cov) > 0.0)
    on = fx.road >= 0
    assert np.any(on) == (config.road != "none")
    if np.any(on):
        proj = network.project_onto(fx.road[on], fx.xy[on])
        assert np.all(np.hypot(*(proj.xy - fx.xy[on]).T) < 1e-6)
        assert np.all(fx.var_along[on] > 0.0)


def test_estimates_are_finite_with_psd_covariances(
    site: Site, steps: list[list[RssiReport]], config: TrackerConfig
) -> None:
    tracker = Tracker(site, config)
    out = _run(tracker, steps)
    assert len(out) >= sum(len(s) for s in steps) - 3  # a report may fail to start a track
    for e in out:
        assert np.all(np.isfinite(_values(e))), e
        assert e.fix_method == f"{config.positioning}+{config.road}+{config.motion}"
        c = np.array(e.cov_xy_m2)
        assert np.allclose(c, c.T, rtol=0.0, atol=1e-9 * max(1.0, np.trace(c)))
        assert np.min(np.linalg.eigvalsh(c)) >= -1e-9 * np.trace(c)
        if e.model_probs:
            assert sum(e.model_probs.values()) == pytest.approx(1.0, abs=1e-9)
    if config.motion != "raw":
        assert any(e.status == "coasting" for e in out)


def test_snapshot_export_import_continue_is_not_snapshotting(
    site: Site, steps: list[list[RssiReport]], config: TrackerConfig
) -> None:
    original = Tracker(site, config)
    _run(original, steps[:9])  # vehicle 0 is coasting at the snapshot
    restored = Tracker.restore(site, original.snapshot("shard-0-of-1"), config, "shard-0-of-1")
    fresh = Tracker(site, config)
    fresh.import_state(original.export_state())  # the same, without the bytes
    want = _run(original, steps[9:])
    for other in (restored, fresh):
        got = _run(other, steps[9:])
        assert [(e.vehicle, e.ts_ms, e.status, e.road) for e in got] == [
            (e.vehicle, e.ts_ms, e.status, e.road) for e in want
        ]
        for a, b in zip(got, want, strict=True):
            np.testing.assert_allclose(_values(a), _values(b), rtol=0.0, atol=1e-9)
        assert other.counters == original.counters
