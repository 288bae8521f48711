"""Trajectory kinematics: constant speed and turn rate, continuity, the road polyline."""

from __future__ import annotations

import itertools
import math
from functools import cache
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from field.grid import generate_grid
from field.simulator.trajectory import (
    RoadGraph,
    RouteLeg,
    Trajectory,
    TrajectoryBuilder,
    drive_along_road,
    random_route,
    route_trajectory,
    urban_trajectory,
)
from shared.site import Site, load_site, parse_site

CAMPUS = Path(__file__).resolve().parents[2] / "deploy" / "sites" / "uab-campus.geojson"


@cache
def campus() -> Site:
    return load_site(CAMPUS)


@cache
def block() -> Site:
    return parse_site(generate_grid(1, 1, spots_per_block=8))


@cache
def city() -> Site:
    return parse_site(generate_grid(4, 3, spots_per_block=8))


def fine(tr: Trajectory, dt: float = 0.01) -> tuple[np.ndarray, object]:
    t = np.arange(tr.t_start_s, tr.t_end_s, dt)
    return t, tr.sample(t)


def assert_smooth(tr: Trajectory, dt: float = 0.01, accel: float = 2.0) -> None:
    """Position, heading and speed continuous: steps bounded by the rates."""
    t = np.arange(tr.t_start_s, tr.t_end_s, dt)
    s = tr.sample(t)
    step = np.hypot(np.diff(s.x_m), np.diff(s.y_m))
    assert np.all(step <= s.speed_mps.max() * dt + 1e-9)
    dh = np.abs(np.angle(np.exp(1j * np.diff(s.heading_rad))))
    assert np.all(dh <= np.abs(s.omega_radps).max() * dt + 1e-9)
    assert np.all(np.abs(np.diff(s.speed_mps)) <= accel * dt + 1e-9)


def polyline_distance(p: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Distance of points (N, 2) to a polyline (k, 2)."""
    a, b = poly[:-1][None], poly[1:][None]
    ab = b - a
    f = np.clip(((p[:, None] - a) * ab).sum(-1) / (ab * ab).sum(-1), 0.0, 1.0)
    return np.linalg.norm(p[:, None] - (a + f[..., None] * ab), axis=-1).min(axis=1)


def test_urban_trajectory_is_the_study_trajectory() -> None:
    tr = urban_trajectory(4)  # 100 m legs at 10 m/s, 90-degree turns at 10 deg/s
    assert tr.duration_s == pytest.approx(4 * 10 + 3 * 9)
    _, s = fine(tr)
    assert np.ptp(s.speed_mps) < 1e-12 and s.speed_mps[0] == pytest.approx(10.0)
    om = np.degrees(s.omega_radps)
    assert set(np.unique(np.round(np.abs(om), 9))) == {0.0, 10.0}
    r = 10.0 / math.radians(10.0)  # 57.3 m
    end = tr.sample(tr.t_end_s)
    # east 100, left turn, north 100, right turn, east 100, left turn, north 100
    assert float(end.x_m) == pytest.approx(200 + 3 * r, abs=1e-9)
    assert float(end.y_m) == pytest.approx(200 + 3 * r, abs=1e-9)
    assert float(end.heading_rad) == pytest.approx(math.pi / 2, abs=1e-12)
    assert_smooth(tr)


def test_urban_random_turns_follow_the_seed() -> None:
    a = urban_trajectory(6, turns="random", seed=3)
    b = urban_trajectory(6, turns="random", seed=3)
    assert [s.curvature_1pm for s in a.segments] == [s.curvature_1pm for s in b.segments]
    turns = {math.copysign(1, s.curvature_1pm) for s in a.segments if s.curvature_1pm}
    assert turns <= {-1.0, 1.0}


def test_builder_speed_change_and_stop() -> None:
    tr = (
        TrajectoryBuilder(speed_mps=10.0)
        .straight(length_m=50)
        .stop(5.0, decel_mps2=2.0)
        .change_speed(5.0, 1.0)
        .turn(-90, radius_m=20)
        .build()
    )
    s = tr.sample([5.0, 7.5, 12.0, 14.0, 18.0, 21.0])
    assert s.speed_mps.tolist() == pytest.approx([10.0, 5.0, 0.0, 0.0, 3.0, 5.0])
    assert float(tr.sample(13.0).x_m) == pytest.approx(50 + 25.0)  # braking distance v^2/2a
    assert float(tr.sample(tr.t_end_s).heading_rad) == pytest.approx(-math.pi / 2)
    assert float(tr.sample(tr.t_end_s).omega_radps) == pytest.approx(-5.0 / 20.0)


@pytest.mark.parametrize("kmh", [10.0, 20.0])
def test_drive_along_r1_at_constant_speed_on_the_road(kmh: float) -> None:
    site = campus()
    tr = drive_along_road(site, "R1", kmh / 3.6)
    r1 = site.road("R1")
    assert tr.duration_s == pytest.approx(r1.length_m / (kmh / 3.6))
    t, s = fine(tr, 0.05)
    assert np.ptp(s.speed_mps) < 1e-12 and s.speed_mps[0] == pytest.approx(kmh / 3.6)
    assert np.all(s.omega_radps == 0)
    assert polyline_distance(s.xy, r1.xy).max() < 1e-6
    assert np.all(np.diff(s.along_m) > 0)
    assert s.along_m == pytest.approx(kmh / 3.6 * (t - t[0]), abs=1e-9)
    assert {s.road(i) for i in range(len(t))} == {"R1"}
    back = drive_along_road(site, "R1", kmh / 3.6, reverse=True).sample(t)
    assert np.all(np.diff(back.along_m) < 0)


def test_campus_road_graph_is_one_road_with_two_dead_ends() -> None:
    g = RoadGraph.from_site(campus())
    assert len(g.node_xy) == 2 and g.n_components() == 1
    assert g.out_edges == (((0, True),), ((0, False),))


def test_one_block_is_a_loop() -> None:
    g = RoadGraph.from_site(block())
    assert len(g.node_xy) == 4 and g.n_components() == 1
    assert sorted(len(o) for o in g.out_edges) == [2, 2, 2, 2]


def test_dead_ends_turn_round_on_the_spot() -> None:
    site = campus()
    g = RoadGraph.from_site(site)
    legs = random_route(g, np.random.default_rng(0), 500.0)
    assert all(leg.road == 0 for leg in legs)
    assert all(a.forward != b.forward for a, b in itertools.pairwise(legs))
    tr = route_trajectory(g, legs, 20 / 3.6, turnaround_s=6.0)
    assert_smooth(tr)
    _, s = fine(tr, 0.02)
    assert polyline_distance(s.xy, site.road("R1").xy).max() < 1e-6  # never leaves R1
    spinning = np.abs(s.omega_radps) > 0
    assert s.speed_mps[spinning].max() == 0.0
    assert s.omega_radps[spinning] == pytest.approx(math.pi / 6.0)
    assert spinning.sum() * 0.02 == pytest.approx(6.0 * (len(legs) - 1), abs=0.1)


@pytest.mark.parametrize("seed", [1, 2, 3])
@pytest.mark.parametrize("where", ["campus", "block", "city"])
def test_random_route_is_smooth_and_on_the_roads(seed: int, where: str) -> None:
    site = {"campus": campus, "block": block, "city": city}[where]()
    g = RoadGraph.from_site(site)
    rng = np.random.default_rng(seed)
    legs = random_route(g, rng, 1500.0)
    for a, b in itertools.pairwise(legs):  # consecutive legs share a junction
        end = g.road_nodes[a.road, 1 if a.forward else 0]
        assert g.road_nodes[b.road, 0 if b.forward else 1] == end
        assert a.road != b.road or len(g.out_edges[end]) == 1  # back only from a dead end
    tr = route_trajectory(g, legs, 25 / 3.6, start_speed_mps=0.0, lat_accel_mps2=2.0)
    assert_smooth(tr, accel=2.0)
    t, s = fine(tr, 0.02)
    assert np.all(s.speed_mps * np.abs(s.omega_radps) <= 2.0 + 1e-9)  # lateral limit
    assert s.speed_mps.max() <= 25 / 3.6 + 1e-12
    straight = s.omega_radps == 0
    for rid in set(s.road_ids):
        on = straight & (s.road_index == s.road_ids.index(rid))
        if on.any():
            assert polyline_distance(s.xy[on], site.road(rid).xy).max() < 1e-6
    # along-road coordinate: consistent with the position on straights, monotone per stretch
    for i in np.flatnonzero(straight)[::25]:
        p = g.point_at(g.index(s.road(i) or ""), float(s.along_m[i]))
        assert np.hypot(*(p - s.xy[i])) < 1e-6
    # stretches on one road in one direction: split at road changes and turnarounds
    change = np.flatnonzero((np.diff(s.road_index) != 0) | (s.speed_mps[1:] == 0)) + 1
    for seg in np.split(np.arange(len(t)), change):
        d = np.diff(s.along_m[seg])
        assert np.all(d >= -1e-9) or np.all(d <= 1e-9)


def test_turn_rate_follows_speed_and_lateral_acceleration() -> None:
    g = RoadGraph.from_site(city())
    v, a_lat = 8.0, 2.0  # radius v^2 / a = 32 m fits the 100 m blocks
    legs = [
        RouteLeg(g.index("H001-000"), 0.0, g.length_m(g.index("H001-000"))),
        RouteLeg(g.index("V001-001"), 0.0, g.length_m(g.index("V001-001"))),
    ]
    tr = route_trajectory(g, legs, v, lat_accel_mps2=a_lat)
    _, s = fine(tr)
    assert np.ptp(s.speed_mps) < 1e-9  # no slowing: the fillet is at the cruise speed
    turning = s.omega_radps != 0
    assert s.omega_radps[turning] == pytest.approx(a_lat / v)
    fixed = route_trajectory(g, legs, v, corner_radius_m=20.0)
    _, s2 = fine(fixed)
    slow = s2.speed_mps[s2.omega_radps != 0]
    assert slow == pytest.approx(math.sqrt(a_lat * 20.0))  # slowed to keep v^2/R <= a_lat


def test_stops_dwell_at_zero_speed() -> None:
    site = campus()
    tr = drive_along_road(site, "R1", 5.0, stops=[(50.0, 8.0)])
    _, s = fine(tr, 0.05)
    stopped = s.speed_mps == 0
    assert np.sum(stopped) * 0.05 == pytest.approx(8.0, abs=0.1)
    assert s.along_m[stopped] == pytest.approx(50.0)
    assert_smooth(tr, accel=2.0)


@settings(max_examples=40, deadline=None)
@given(
    angles=st.lists(st.floats(-170, 170).filter(lambda a: abs(a) > 1), min_size=1, max_size=5),
    rate=st.floats(2.0, 30.0),
    speed=st.floats(1.0, 20.0),
)
def test_turns_add_up_and_samples_match_segment_ends(
    angles: list[float], rate: float, speed: float
) -> None:
    b = TrajectoryBuilder(speed_mps=speed)
    for a in angles:
        b.turn(a, rate_degps=rate).straight(duration_s=1.0)
    tr = b.build()
    end = tr.sample(tr.t_end_s)
    want = math.radians(sum(angles))
    assert math.cos(float(end.heading_rad) - want) == pytest.approx(1.0, abs=1e-9)
    for seg in tr.segments:
        x, y, _ = seg.end_pose()
        s = tr.sample(seg.t0_s + seg.duration_s)
        assert (float(s.x_m), float(s.y_m)) == pytest.approx((x, y), abs=1e-6)
    assert tr.length_m == pytest.approx(speed * tr.duration_s)
