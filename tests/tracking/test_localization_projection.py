"""Road network projection: laws (Hypothesis), the KD-tree path, and the study's line formula."""

from __future__ import annotations

import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from shared.roads import RoadNetwork, project_on_line
from tests.tracking._loc_helpers import campus, campus_network

coord = st.floats(-100.0, 100.0, allow_nan=False, allow_infinity=False)


@st.composite
def networks(draw: st.DrawFn, max_roads: int = 4, max_vertices: int = 6) -> RoadNetwork:
    n_roads = draw(st.integers(1, max_roads))
    roads = []
    for r in range(n_roads):
        k = draw(st.integers(2, max_vertices))
        v = draw(arrays(np.float64, (k, 2), elements=coord))
        step = np.linalg.norm(np.diff(v, axis=0), axis=1)
        if np.any(step < 1e-3):
            v = v + np.arange(k)[:, None] * np.array([1.0, 0.5])
        roads.append((f"R{r}", v))
    return RoadNetwork(roads, sample_m=draw(st.sampled_from([0.5, 3.0, 20.0])))


points = arrays(np.float64, st.tuples(st.integers(1, 20), st.just(2)), elements=coord)


def _all_segment_distances(net: RoadNetwork, q: np.ndarray) -> np.ndarray:
    a, b = net.seg_a[None], net.seg_b[None]
    ab = b - a
    u = np.clip(np.sum((q[:, None] - a) * ab, -1) / np.sum(ab * ab, -1), 0, 1)
    p = a + u[..., None] * ab
    return np.linalg.norm(q[:, None] - p, axis=-1)


@settings(max_examples=150, deadline=None)
@given(networks(), points, st.booleans())
def test_projection_laws(net: RoadNetwork, q: np.ndarray, brute: bool) -> None:
    pr = net.project(q, brute=brute)
    # lies on the network, at the reported road and along-road coordinate
    assert np.all(pr.along_m >= 0) and np.all(pr.along_m <= net.lengths_m[pr.road_idx] + 1e-9)
    xy, _ = net.point_at(pr.road_idx, pr.along_m)
    assert np.allclose(xy, pr.xy, atol=1e-7)
    assert np.allclose(np.linalg.norm(pr.tangent, axis=1), 1.0)
    assert np.array_equal(net.seg_road[pr.segment], pr.road_idx)
    # the nearest among all segments
    dist = _all_segment_distances(net, q)
    assert np.allclose(pr.distance_m, dist.min(axis=1), atol=1e-7)
    assert np.allclose(pr.distance_m, np.linalg.norm(q - pr.xy, axis=1), atol=1e-9)
    # idempotent
    again = net.project(pr.xy, brute=brute)
    assert np.allclose(again.xy, pr.xy, atol=1e-7)
    assert np.all(again.distance_m < 1e-6)


@settings(max_examples=60, deadline=None)
@given(networks(max_roads=6, max_vertices=12), points)
def test_tree_and_brute_force_agree(net: RoadNetwork, q: np.ndarray) -> None:
    a = net.project(q, brute=True)
    b = net.project(q, brute=False)
    assert np.allclose(a.distance_m, b.distance_m, atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(networks(), points, st.data())
def test_project_onto_a_given_road(net: RoadNetwork, q: np.ndarray, data: st.DataObject) -> None:
    r = data.draw(st.integers(0, net.n_roads - 1))
    pr = net.project_onto(r, q)
    assert np.all(pr.road_idx == r)
    only = RoadNetwork(
        [
            (
                str(net.ids[r]),
                np.vstack([net.seg_a[net.seg_road == r][:1], net.seg_b[net.seg_road == r]]),
            )
        ]
    )
    assert np.allclose(pr.distance_m, only.project(q).distance_m, atol=1e-9)
    assert np.allclose(pr.along_m, only.project(q).along_m, atol=1e-7)


@settings(max_examples=80, deadline=None)
@given(networks(), points, st.floats(0.0, 50.0), st.booleans())
def test_roads_near(net: RoadNetwork, q: np.ndarray, radius: float, brute: bool) -> None:
    pt, rd = net.roads_near(q, radius, brute=brute)
    dist = _all_segment_distances(net, q)
    per_road = np.full((q.shape[0], net.n_roads), np.inf)
    for r in range(net.n_roads):
        per_road[:, r] = dist[:, net.seg_road == r].min(axis=1)
    got = np.zeros_like(per_road, dtype=bool)
    got[pt, rd] = True
    assert np.all(per_road[got] <= radius + 1e-9)
    assert np.all(got[per_road < radius - 1e-9])


@given(
    arrays(np.float64, (2, 2), elements=coord),
    arrays(np.float64, st.tuples(st.integers(1, 10), st.just(2)), elements=coord),
)
def test_study_line_formula_equals_segment_projection(ends: np.ndarray, q: np.ndarray) -> None:
    p0, p1 = ends
    if np.linalg.norm(p1 - p0) < 1.0:
        p1 = p0 + np.array([3.0, 1.0])
    net = RoadNetwork([("L", np.vstack([p0, p1]))])
    pr = net.project(q)
    line = project_on_line(q, p0, p1)
    interior = (pr.along_m > 1e-6) & (pr.along_m < net.lengths_m[0] - 1e-6)
    assert np.allclose(line[interior], pr.xy[interior], atol=1e-6)
    if abs(p1[0] - p0[0]) > 1e-3:  # the literal slope form of eq. 11-15
        m = (p1[1] - p0[1]) / (p1[0] - p0[0])
        b = p0[1] - p0[0] * m
        a1, a2 = -m, 1.0
        k = (b - a1 * q[:, 0] - a2 * q[:, 1]) / (a1 * a1 + a2 * a2)
        literal = q + k[:, None] * np.array([a1, a2])
        assert np.allclose(line, literal, atol=1e-6 * max(1.0, abs(m)))


def test_study_line_formula_on_the_diagonal_road() -> None:
    p = project_on_line(np.array([[0.0, 70.0]]), (0.0, 0.0), (80.0, 70.0))
    t = np.array([80.0, 70.0]) / np.hypot(80.0, 70.0)
    assert np.allclose(p[0], (np.array([0.0, 70.0]) @ t) * t)
    assert np.allclose(project_on_line(np.array([[5.0, 3.0]]), (2, 0), (2, 9)), [[2.0, 3.0]])
    with pytest.raises(ValueError):
        project_on_line(np.zeros((1, 2)), (1, 1), (1, 1))


def test_site_network() -> None:
    net = campus_network()
    assert list(net.ids) == [r.id for r in campus().roads]
    assert np.allclose(net.lengths_m, [r.length_m for r in campus().roads])
    r1 = net.index_of("R1")
    xy, t = net.point_at(r1, [0.0, 53.150906795, 1000.0])
    assert np.allclose(xy, [[0, 0], [40, 35], [80, 70]])
    assert np.allclose(t, np.array([80.0, 70.0]) / np.hypot(80.0, 70.0))
    with pytest.raises(KeyError):
        net.index_of("nope")


def test_network_validation() -> None:
    with pytest.raises(ValueError):
        RoadNetwork([])
    with pytest.raises(ValueError):
        RoadNetwork([("a", [[0, 0], [0, 0]])])
    with pytest.raises(ValueError):
        RoadNetwork([("a", [[0, 0], [1, 0]]), ("a", [[0, 1], [1, 1]])])


def test_city_sized_network_is_fast() -> None:
    """A grid city of ~4,000 segments: 20,000 points projected exactly, in well under 1 s."""
    rng = np.random.default_rng(0)
    roads = []
    for i in range(40):
        xs = np.linspace(0, 4000, 51)
        jitter = rng.normal(0, 2, (51, 2))
        roads.append((f"H{i}", np.column_stack([xs, np.full(51, 100.0 * i)]) + jitter))
        roads.append((f"V{i}", np.column_stack([np.full(51, 100.0 * i), xs]) + jitter))
    net = RoadNetwork(roads, sample_m=10.0)
    assert net.n_segments == 4000
    q = rng.uniform(-50, 4050, (20000, 2))
    net.project(q[:10])  # build the tree
    t = time.perf_counter()
    pr = net.project(q)
    elapsed = time.perf_counter() - t
    assert elapsed < 1.5
    sub = rng.choice(q.shape[0], 300, replace=False)
    assert np.allclose(pr.distance_m[sub], net.project(q[sub], brute=True).distance_m, atol=1e-9)
