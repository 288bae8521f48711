"""Zone counts: equal to a recount, DATEX-style status with hysteresis, and the trend."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.parking.occupancy import (
    ChangeCause,
    OccupancyBook,
    OccupancyConfig,
    SpotChange,
    SpotSpec,
    SpotState,
)
from services.parking.zones import (
    Trend,
    ZoneConfig,
    ZoneCounter,
    ZoneStatus,
    next_status,
    recount,
)
from shared.contracts import OccupancyReport
from shared.site import load_site

CAMPUS = Path(__file__).resolve().parents[2] / "deploy" / "sites" / "uab-campus.geojson"

ZONES = ["Z1", "Z2", "Z3"]
SPOTS = [SpotSpec(f"P{i}", ZONES[i % 3], f"S{i}") for i in range(12)]

op = st.one_of(
    st.tuples(st.just("report"), st.integers(0, 11), st.booleans(), st.integers(0, 4)),
    st.tuples(st.just("close"), st.integers(0, 11), st.just(False), st.integers(0, 4)),
    st.tuples(st.just("reopen"), st.integers(0, 11), st.just(False), st.integers(0, 4)),
    st.tuples(st.just("wait"), st.just(0), st.just(False), st.integers(0, 4)),
)


@settings(max_examples=150, deadline=None)
@given(ops=st.lists(op, max_size=60))
def test_incremental_counts_equal_a_recount(ops: list[tuple[str, int, bool, int]]) -> None:
    book = OccupancyBook(SPOTS, OccupancyConfig(silence_timeout_ms=50_000))
    counter = ZoneCounter.from_book(book, site_id="S")
    now, seq = 0, 0
    for kind, i, occupied, dt in ops:
        now += dt * 10_000
        spot = SPOTS[i]
        if kind == "report":
            seq += 1
            r = OccupancyReport(sensor=spot.sensor, seq=seq, ts_ms=now, occupied=occupied)
            changes = list(book.apply(r, now).changes)
        elif kind == "close":
            changes = book.close(spot.spot, now)
        elif kind == "reopen":
            changes = book.reopen(spot.spot, now)
        else:
            changes = book.expire(now)
        touched = counter.apply_many(changes)
        assert touched == list(dict.fromkeys(c.zone for c in changes))
        want = recount(book.spot_zones(), book.states())
        for zone, (total, free, occ, unknown, closed) in want.items():
            z = counter.counts(zone, now)
            assert (z.total, z.free, z.occupied, z.unknown, z.closed) == (
                total,
                free,
                occ,
                unknown,
                closed,
            )
            assert (z.free == 0) == (z.status == ZoneStatus.FULL)
        site = counter.site(now)
        assert site.zone == "S" and site.total == 12
        assert site.free == sum(v[1] for v in want.values())
        assert site.occupied == sum(v[2] for v in want.values())


def _change(old: SpotState, new: SpotState, ts: int, zone: str = "Z") -> SpotChange:
    return SpotChange("P", zone, old, new, ts, ChangeCause.REPORT)


def _counter(occupied: int, total: int = 20, **cfg: Any) -> ZoneCounter:
    spots = {f"P{i}": "Z" for i in range(total)}
    states = {f"P{i}": SpotState.OCCUPIED if i < occupied else SpotState.FREE for i in range(total)}
    return ZoneCounter(spots, states, ZoneConfig(**cfg))


def test_hysteresis_no_flapping_around_the_threshold() -> None:
    c = _counter(17)  # 85 %
    assert c.status("Z") == ZoneStatus.SPACES_AVAILABLE
    seen = []
    ts = 0
    for _ in range(5):  # 85 % <-> 90 %: enters almostFull once, stays
        ts += 1
        c.apply(_change(SpotState.FREE, SpotState.OCCUPIED, ts))
        seen.append(c.status("Z"))
        ts += 1
        c.apply(_change(SpotState.OCCUPIED, SpotState.FREE, ts))
        seen.append(c.status("Z"))
    assert seen == [ZoneStatus.ALMOST_FULL] * 10
    c.apply(_change(SpotState.OCCUPIED, SpotState.FREE, ts))  # 80 %
    assert c.status("Z") == ZoneStatus.SPACES_AVAILABLE
    c.apply(_change(SpotState.FREE, SpotState.OCCUPIED, ts))  # 85 %: not yet
    assert c.status("Z") == ZoneStatus.SPACES_AVAILABLE
    for _ in range(3):
        c.apply(_change(SpotState.FREE, SpotState.OCCUPIED, ts))
    assert c.counts("Z", ts).free == 0 and c.status("Z") == ZoneStatus.FULL
    c.apply(_change(SpotState.OCCUPIED, SpotState.FREE, ts))  # one free: 95 %
    assert c.status("Z") == ZoneStatus.ALMOST_FULL


def test_full_hysteresis_and_thresholds_from_config() -> None:
    c = _counter(20, full_leave_free=2)
    assert c.status("Z") == ZoneStatus.FULL
    c.apply(_change(SpotState.OCCUPIED, SpotState.FREE, 1))
    assert c.status("Z") == ZoneStatus.FULL  # one free is not enough to leave
    c.apply(_change(SpotState.OCCUPIED, SpotState.FREE, 2))
    assert c.status("Z") == ZoneStatus.ALMOST_FULL
    cfg = ZoneConfig(almost_full_enter=0.5, almost_full_leave=0.4)
    assert next_status(ZoneStatus.SPACES_AVAILABLE, 5, 5, cfg) == ZoneStatus.ALMOST_FULL
    assert next_status(ZoneStatus.ALMOST_FULL, 11, 9, cfg) == ZoneStatus.ALMOST_FULL
    assert next_status(ZoneStatus.ALMOST_FULL, 13, 7, cfg) == ZoneStatus.SPACES_AVAILABLE
    assert next_status(ZoneStatus.SPACES_AVAILABLE, 0, 0, cfg) == ZoneStatus.FULL
    with pytest.raises(ValueError):
        ZoneConfig(almost_full_enter=0.8, almost_full_leave=0.9)
    # unknown and closed spots are left out of the occupancy
    spots = {f"P{i}": "Z" for i in range(4)}
    states = dict(
        zip(
            spots,
            [SpotState.FREE, SpotState.OCCUPIED, SpotState.UNKNOWN, SpotState.CLOSED],
            strict=True,
        )
    )
    z = ZoneCounter(spots, states).counts("Z", 0)
    assert (z.free, z.occupied, z.unknown, z.closed, z.occupancy) == (1, 1, 1, 1, 0.5)


def test_trend_over_the_window() -> None:
    c = _counter(10, trend_window_ms=60_000, trend_fraction=0.1, trend_min_spots=2)
    assert c.counts("Z", 0).trend == Trend.STABLE
    c.apply(_change(SpotState.FREE, SpotState.OCCUPIED, 1_000))
    assert c.counts("Z", 1_000).trend == Trend.STABLE  # +1 < 2
    c.apply(_change(SpotState.FREE, SpotState.OCCUPIED, 2_000))
    assert c.counts("Z", 2_000).trend == Trend.INCREASING
    # a sensor outage is not traffic
    c.apply(_change(SpotState.OCCUPIED, SpotState.UNKNOWN, 3_000))
    c.apply(_change(SpotState.OCCUPIED, SpotState.UNKNOWN, 3_000))
    assert c.counts("Z", 3_000).trend == Trend.INCREASING
    # the window moves on: the arrivals age out
    assert c.counts("Z", 62_000).trend == Trend.STABLE
    for ts in (70_000, 71_000, 72_000):
        c.apply(_change(SpotState.OCCUPIED, SpotState.FREE, ts))
    assert c.counts("Z", 72_000).trend == Trend.DECREASING
    assert c.site(72_000).trend == Trend.DECREASING
    assert c.counts("Z", 200_000).trend == Trend.STABLE


def test_counter_from_site() -> None:
    site = load_site(CAMPUS)
    c = ZoneCounter.from_site(site)
    assert set(c.zone_ids) == {"Z1", "Z2"}
    assert c.site(0).zone == "uab-campus" and c.site(0).unknown == len(site.sensors)
    assert c.status("Z1") == ZoneStatus.FULL  # nothing known to be free
    assert set(c.all_counts(0)) == {"Z1", "Z2"}
